"""The ``slungload`` command.

Exit codes (docs/interface.md): 0 success, 2 bad input (one line on stderr naming the file, the key and why),
3 a flight aborted by a failsafe (log and metrics still written), 1 anything else (also Ctrl-C or SIGTERM in a
flight: HOLD is sent, the log says "interrupted"). A flight whose files would overwrite the mission, each other or
an existing file is refused before it starts (exit 2). Every error the project raises
derives from :class:`offboard.kernel.errors.SlungloadError` and carries its exit code; :func:`main` is the one
place that turns them into a line on stderr and that code.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
from collections.abc import Coroutine
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn, Sequence, TypeVar

from offboard import console, version
from offboard.kernel.errors import EXIT_BAD_INPUT, EXIT_ERROR, EXIT_FAILSAFE, EXIT_OK, BadInput, SlungloadError

if TYPE_CHECKING:  # each command imports what it uses, when it runs (start-up: see docs/interface.md)
    from offboard import preflight
    from offboard.kernel import mission as mission_mod

CONNECT_MISSION = "mission"  # fly --connect without a URL, or with this word: the mission's link.url
METRICS_STDOUT = "-"  # --metrics -: the metrics JSON on stdout, and nothing else there (the rest goes to stderr)
# The metrics JSON: the contract's keys and these, which say what run they describe.
METRICS_SCHEMA_VERSION = 1
MISSION_HELP = "mission file (TOML), or the name of a shipped one (slungload missions lists them)"


class _Parser(argparse.ArgumentParser):
    """argparse with its complaints on one line and exit 2."""

    def error(self, message: str) -> NoReturn:
        print(f"slungload: {message} (see slungload --help)", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def _add_mission_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one mission key, dotted (VALUE parsed as TOML, a bare word as a string)")


def load_checked(path: str | None, overrides: list[str],
                 strict: bool = False) -> tuple[mission_mod.Mission, preflight.Report]:
    """Load and preflight a mission; raise BadInput on an error (or a warning when strict), print warnings."""
    from offboard import preflight
    from offboard.kernel import mission as mission_mod

    m = mission_mod.load(path, overrides)
    winds = None
    if m.wind.model != "constant":  # sample the simulated world's time-varying winds
        from offboard.sim.world import wind_samples

        winds = wind_samples(m)
    report = preflight.check(m, winds)

    def where(key: str) -> str:  # a finding in a key that a --set gave names that --set
        return mission_mod.blame(m.source, key, overrides)

    if report.errors:
        first = report.errors[0]
        raise BadInput(f"{where(first.key)}: {first.key}: {first.reason}")
    if strict and report.warnings:
        first = report.warnings[0]
        raise BadInput(f"{where(first.key)}: {first.key}: {first.reason} (--strict)")
    for finding in report.warnings:
        print(f"warning: {where(finding.key)}: {finding.key}: {finding.reason}", file=sys.stderr)
    return m, report


def _format_figures(m: mission_mod.Mission, report: preflight.Report) -> list[str]:
    f, c = report.figures, m.controller
    rows = [
        ("inf_t ||g(t)|| (14)", f"{f['inf_gravity_m_s2']:.3f} m/s^2"),
        ("(6a) inf_t ||m p_*'' + m g e3 - w||", f"{f['inf_load_force_n']:.3f} N"),
        ("(16c) inf_t ||g(t)|| - d_bound", f"{f['margin_16c_m_s2']:.3f} m/s^2"),
        ("u_bar = kp sigma_p + kd sigma_d (Remark 7.2)", f"{f['u_bar_m_s2']:.3f} m/s^2"),
        ("epsilon = inf ||g|| - (u_bar + d_hat_bound) (36)", f"{f['epsilon_m_s2']:.3f} m/s^2"),
        ("beta < kd / (1 + kd^2 / (4 kp))", f"{c.beta:.3f} < {f['beta_bound']:.3f}"),
        ("true sup ||d|| (11) vs d_bound < d_hat_bound",
         f"{f['true_d_norm_m_s2']:.3f} vs {c.d_bound} < {c.d_hat_bound}"),
        ("true sup ||D|| (11) vs D_bound < D_hat_bound",
         f"{f['true_D_norm_m_s2']:.3f} vs {c.D_bound} < {c.D_hat_bound}"),
        ("initial state off the constraint (2)", f"{f['initial_constraint_error']:.2e}"),
    ]
    width = max(len(k) for k, _ in rows)
    return [f"  {k:<{width}}  {v}" for k, v in rows]


def cmd_check(args: argparse.Namespace) -> int:
    m, report = load_checked(args.mission, args.overrides, strict=args.strict)
    print(f"mission {m.name!r} ({m.source}): {m.trajectory.kind}, {m.sim.duration_s:g} s, "
          f"gain set {m.controller.gain_set!r}")
    print("\n".join(_format_figures(m, report)))
    print(f"OK: flyable ({len(report.warnings)} warning{'s' if len(report.warnings) != 1 else ''})")
    return EXIT_OK


def cmd_sim(args: argparse.Namespace) -> int:
    overrides = args.overrides + ([f"sim.duration_s={args.duration!r}"] if args.duration is not None else [])
    m, _ = load_checked(args.mission, overrides)
    if args.rate is not None and not 0 < args.rate <= MAX_RATE_HZ:
        raise BadInput(f"--rate: must be in (0, {MAX_RATE_HZ:g}] Hz, got {args.rate}")
    if args.log:
        refuse_overwriting_the_mission({"--log": Path(args.log)}, args.mission)
    from offboard.sim import command as simulation

    outcome = simulation.run(m, rate_hz=args.rate, log_path=args.log, quiet=args.quiet)
    emit_metrics(args, outcome.metrics, mission=m.name, exit_status=EXIT_FAILSAFE if outcome.failsafe else EXIT_OK)
    if not args.quiet:
        console.summary(outcome.metrics)
        if outcome.log_path:
            print(f"  log: {outcome.log_path}")
    if outcome.failsafe:
        print(f"aborted: {outcome.failsafe}", file=sys.stderr)
        return EXIT_FAILSAFE
    return EXIT_OK


def cmd_review(args: argparse.Namespace) -> int:
    from offboard import review
    from offboard.log.reader import recover
    from offboard.log.schema import LogError

    paths = [Path(args.log), *map(Path, args.more)]
    for path in paths:
        if not path.is_file():
            raise BadInput(f"{path}: no such log file")
    if len(paths) > 1 and (args.metrics or args.recover or not args.plots):
        raise BadInput("several logs are overlaid (a sweep): give --plots DIR, and no --metrics or --recover")
    try:
        if len(paths) > 1:
            for figure in review.review_overlay(paths, args.plots):
                print(f"  figure: {figure}")
            return EXIT_OK
        path = paths[0]
        if args.recover:
            found = recover(path, args.recover)
            state = "complete" if found.complete else "truncated: every complete chunk kept"
            print(f"recovered {len(found.messages)} messages from {path} ({state}) into {args.recover}")
            path = Path(args.recover)
        data = review.load(path)
        metrics = review.metrics_of(data)
        if args.plots:
            review.figures(data, args.plots)
    except LogError as exc:
        raise BadInput(str(exc)) from None
    # the flight's exit status as its log shows it: aborted by a failsafe (3) or not (0)
    flown = EXIT_FAILSAFE if metrics.get("failsafe") or data.failsafe else EXIT_OK
    emit_metrics(args, metrics, mission=data.name, exit_status=flown)
    console.summary(metrics)
    truncated = review.truncation_note(data)  # a log cut off (a crash, a full disk): the summary says where
    if truncated:
        print(truncated)
    if args.plots:
        print(f"  figures: {args.plots}")
    return EXIT_OK


def cmd_fly(args: argparse.Namespace) -> int:
    overrides = args.overrides + ([f"sim.duration_s={args.duration!r}"] if args.duration is not None else [])
    m, _ = load_checked(args.mission, overrides)
    if args.connect and (args.sitl or args.lockstep or args.realtime):
        raise BadInput("--connect flies a real autopilot: --sitl, --lockstep and --realtime do not apply")
    if args.load_connect and not args.connect:
        raise BadInput("--load-connect needs --connect")
    if args.gcs and args.connect:
        raise BadInput("--gcs is the SITL bridge's ground-station endpoint: it does not apply with --connect")
    if args.connect and args.connect.endswith(".toml"):
        raise BadInput(f"--connect {args.connect}: a URL, not a mission (give the mission before --connect)")
    from offboard.kernel.mavlink import signing

    signing.key_of(m)  # a bad key file is refused before anything starts
    from offboard.fly import app, sitl

    in_sitl = not args.connect
    log_path = Path(args.log) if args.log else default_log_path(m, sitl=in_sitl)
    check_log_paths(log_path, args.mission, None if args.metrics == METRICS_STDOUT else args.metrics, sitl=in_sitl)
    from offboard.log import live as live_view

    with live_view.serve(args.live) as live:  # --live: started before take-off, or exit 2
        if live is not None:
            print(f"live: Foxglove WebSocket at {live.url} (subprotocol {live_view.SUBPROTOCOL})", flush=True)
        publish = None if live is None else live.publish
        if args.connect:
            url = m.link.url if args.connect == CONNECT_MISSION else args.connect
            result = run_flight(app.fly(m, url, load_url=args.load_connect, log_path=log_path, quiet=args.quiet,
                                        live=publish))
        else:
            from offboard import review

            plotting = review.preload_plotting()  # the summary figure's imports, while this process waits
            result = run_flight(sitl.fly_in_sitl(m, args.mission, overrides, lockstep=not args.realtime,
                                                 log_path=log_path, quiet=args.quiet, live=publish, gcs=args.gcs))
            plotting.join()
    emit_metrics(args, result.metrics, mission=m.name, exit_status=result.exit_code)
    if not args.quiet:  # the numbers first, the figure after (the vehicle is disarmed: nothing waits on it)
        console.summary(result.metrics)
        print(f"  log: {log_path}" if log_path.exists() else "  log: none (nothing was heard)", flush=True)
    figure = summary_figure(log_path, result.metrics)
    if figure and not args.quiet:
        print(f"  summary: {figure}")
    if result.failsafe:
        print(f"{'aborted' if result.exit_code == EXIT_FAILSAFE else 'failed'}: {result.failsafe}", file=sys.stderr)
    return result.exit_code


SUMMARY_POINTS = 2000  # records the summary figure draws, evenly in flight time (its lines have ~1000 pixels)


def summary_figure(log_path: Path, metrics: dict[str, Any] | None = None) -> Path | None:
    """The one-page review figure beside a flight log (None when the log has no flight in it), from a decimated
    read of the log and the flight's ``metrics`` (default: a whole read, and the metrics recomputed)."""
    from offboard import review
    from offboard.log.schema import LogError

    try:
        if metrics is None:
            return review.summary(review.load(log_path), log_path.with_suffix(".png"))
        return review.summary(review.load(log_path, points=SUMMARY_POINTS), log_path.with_suffix(".png"),
                              metrics=metrics)
    except (LogError, ValueError, OSError):  # no flight in it, a log cut short by a full disk, no room for a PNG
        return None


MAX_RATE_HZ = 10000.0
LOG_DIRECTORY = Path("flights")
T = TypeVar("T")


def run_flight(flight: Coroutine[Any, Any, T]) -> T:
    """asyncio.run for a flight, with SIGTERM (systemd, docker stop) taken as Ctrl-C is: the flight's task is
    cancelled, the app sends HOLD and says why in the log, and the command ends "interrupted" (exit 1)."""
    import asyncio  # here: only a flight needs it (start-up of every other command)

    async def main() -> T:
        task, loop = asyncio.current_task(), asyncio.get_running_loop()
        assert task is not None, "main() runs as asyncio.run's task"
        try:
            loop.add_signal_handler(signal.SIGTERM, task.cancel, "SIGTERM")
        except (NotImplementedError, RuntimeError, ValueError):  # no signals here (not the main thread)
            pass
        try:
            return await flight
        finally:
            try:
                loop.remove_signal_handler(signal.SIGTERM)
            except (NotImplementedError, RuntimeError, ValueError):
                pass

    try:
        return asyncio.run(main())
    except asyncio.CancelledError:  # cancelled by SIGTERM (SIGINT makes asyncio.run raise KeyboardInterrupt)
        raise KeyboardInterrupt from None


def flight_files(log_path: Path, *, sitl: bool) -> dict[str, Path]:
    """Every file a flight writes, by what it is: the log, the raw stream beside it, the summary figure, and in
    the SITL the bridge's output."""
    files = {"the log": log_path, "its .tlog": log_path.with_suffix(".tlog"),
             "its summary figure": log_path.with_suffix(".png")}
    if sitl:
        files["the bridge's output"] = log_path.with_suffix(".sitl.txt")
    return files


def _taken(path: Path) -> bool:
    return path.exists() or path.is_symlink()


def refuse_overwriting_the_mission(files: dict[str, Path], mission_path: str | None) -> None:
    """BadInput if one of files is the mission file itself."""
    if mission_path is None:
        return
    mission = Path(mission_path)
    for what, path in files.items():
        same = path.resolve() == mission.resolve() or (
            _taken(path) and mission.exists() and os.path.samefile(path, mission))
        if same:
            raise BadInput(f"{path}: {what} would overwrite the mission file {mission_path}")


def check_log_paths(log_path: Path, mission_path: str | None, metrics_path: str | None, *, sitl: bool) -> None:
    """Refuse (exit 2, before anything starts) a flight whose files would overwrite the mission, each other (a log
    named .tlog or .png is its own companion), or a file that exists (the metrics excepted: they are rewritten)."""
    files = flight_files(log_path, sitl=sitl)
    if metrics_path:
        files["the metrics (--metrics)"] = Path(metrics_path)
    refuse_overwriting_the_mission(files, mission_path)
    seen: dict[Path, str] = {}
    for what, path in files.items():
        resolved = path.resolve()
        if resolved in seen:
            raise BadInput(f"--log {log_path}: {what} would be {path}, which is also {seen[resolved]}")
        seen[resolved] = what
        if what != "the metrics (--metrics)" and _taken(path):
            raise BadInput(f"--log {log_path}: {what} {path} exists; it is not overwritten (give another --log)")


def default_log_path(m: mission_mod.Mission, *, sitl: bool = True) -> Path:
    """flights/<UTC time>-<mission name>.mcap in the working directory (-2, -3, ... when that is taken); never
    outside flights/ (the mission's name is a plain file name, :func:`offboard.kernel.mission.plain_name`)."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    for k in range(1, 1000):
        path = LOG_DIRECTORY / f"{stamp}-{m.name}{'' if k == 1 else f'-{k}'}.mcap"
        if path.resolve().parent != LOG_DIRECTORY.resolve():
            raise BadInput(f"{m.source}: name: {m.name!r} would put the log outside {LOG_DIRECTORY}/")
        if not any(_taken(p) for p in flight_files(path, sitl=sitl).values()):
            return path
    raise BadInput(f"{LOG_DIRECTORY}/: no free log name for {stamp}-{m.name}")


def emit_metrics(args: argparse.Namespace, metrics: dict[str, Any], *, mission: str, exit_status: int) -> None:
    """--metrics: the run's metrics with the keys that say which run they describe (schema_version, mission,
    exit_status), into the file, or onto stdout for ``-``."""
    if args.metrics is None:
        return
    record = {**metrics, "schema_version": METRICS_SCHEMA_VERSION, "mission": mission, "exit_status": exit_status}
    if args.metrics == METRICS_STDOUT:
        args.stdout.write(json.dumps(record, indent=2, sort_keys=True) + "\n")
        args.stdout.flush()
    else:
        write_metrics_soft(args.metrics, record)


def cmd_missions(args: argparse.Namespace) -> int:
    from offboard.kernel import mission as mission_mod

    names = list(mission_mod.shipped())
    width = max(map(len, names))
    for name in names:
        print(f"{name:<{width}}  {mission_mod.description(name)}")
    return EXIT_OK


def write_metrics_soft(path: str | None, metrics: dict[str, Any]) -> None:
    """--metrics after a run: a file that cannot be written (a full disk) is a warning; the run's code stands."""
    try:
        console.write_metrics(path, metrics)
    except OSError as exc:
        print(f"warning: --metrics {path}: cannot write: {exc.strerror or exc}", file=sys.stderr)


def cmd_sitl(args: argparse.Namespace) -> int:
    from offboard.kernel.mavlink import signing

    m, _ = load_checked(args.mission, args.overrides)
    signing.key_of(m)
    from offboard.fly import sitl

    return sitl.serve_alone(args.mission, args.overrides, args.listen, args.connect, args.lockstep, args.gcs)


def cmd_bench(args: argparse.Namespace) -> int:
    from offboard.sim import bench

    if args.calls < 1000:
        raise BadInput(f"--calls {args.calls}: at least 1000 calls make a p99")
    figures = bench.run(args.mission, args.overrides, calls=args.calls, whole=not args.parts_only)
    if args.json != "-":
        print(f"machine: {bench.machine()}\n\n{bench.table(figures)}")
    if args.json:
        bench.write_json(figures, args.json)
    failed = [f"{f.name}: {f.note}" for f in figures if math.isnan(f.median)]  # a whole run that failed
    if failed:
        print("error: " + "; ".join(failed), file=sys.stderr)
        return EXIT_ERROR
    return EXIT_OK


def cmd_keygen(args: argparse.Namespace) -> int:
    from offboard.kernel.mavlink import signing

    signing.write_key(args.file)
    print(f"wrote a new MAVLink 2 signing key to {args.file} (mode 0600); set security.signing_key_file to it on "
          "both sides")
    return EXIT_OK


def _add_run_options(p: argparse.ArgumentParser) -> None:
    _add_mission_options(p)
    p.add_argument("--duration", type=float, metavar="SECONDS", help="override sim.duration_s")
    p.add_argument("--metrics", metavar="OUT.json", help="write the contract's metrics as JSON (-: on stdout, "
                   "and nothing else there)")
    p.add_argument("--log", metavar="OUT.mcap", help="write the flight log (MCAP)")
    p.add_argument("--quiet", action="store_true", help="no progress display")


class _Version(argparse.Action):
    """``--version``: the version looked up only when asked for."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: object,
                 option_string: str | None = None) -> NoReturn:
        print(f"slungload {version()}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="slungload", description="Offboard control of a slung load under unknown wind, "
                     "after the paper's dynamic backstepping law.")
    parser.add_argument("--version", action=_Version, nargs=0, help="print the installed version and exit")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    p = sub.add_parser("missions", help="list the shipped missions (by name, for any command) with what each flies")
    p.set_defaults(run=cmd_missions)
    p = sub.add_parser("check", help="validate a mission without flying; print the figures the law depends on")
    p.add_argument("mission", help=MISSION_HELP)
    p.add_argument("--strict", action="store_true", help="treat warnings (broken assumptions) as errors")
    _add_mission_options(p)
    p.set_defaults(run=cmd_check)
    p = sub.add_parser("sim", help="offline closed loop: the controller and the simulated plant, no network")
    p.add_argument("mission", help=MISSION_HELP)
    _add_run_options(p)
    p.add_argument("--rate", type=float, metavar="HZ", help="sample the law with a zero-order hold at this rate, "
                   "as the app does (default: the continuous-time law)")
    p.set_defaults(run=cmd_sim)
    p = sub.add_parser("fly", help="fly a mission over MAVLink: in the SITL bridge (default) or --connect URL")
    p.add_argument("mission", nargs="?", help=MISSION_HELP + "; none: the embedded default in the SITL")
    _add_run_options(p)
    where = p.add_mutually_exclusive_group()
    where.add_argument("--sitl", action="store_true", help="start the SITL bridge on loopback (the default)")
    where.add_argument("--connect", metavar="URL", nargs="?", const=CONNECT_MISSION,
                       help="an external autopilot: udpin:HOST:PORT (udp:), udpout:HOST:PORT, tcp:HOST:PORT, "
                       "tcpin:HOST:PORT or DEVICE:BAUD; no URL (or "
                       "the word mission): the mission's link.url")
    p.add_argument("--load-connect", metavar="URL", help="the load's state from a second link")
    p.add_argument("--gcs", metavar="URL", help="SITL: the bridge serves a ground station here too, e.g. "
                   "udpin:127.0.0.1:14550 (MAVProxy --master=udpout:...) or udpout:127.0.0.1:14550 (QGroundControl)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true", help="SITL physics steps with the app (the default)")
    clock.add_argument("--realtime", action="store_true", help="SITL physics on the wall clock")
    p.add_argument("--live", metavar="PORT", nargs="?", const="8765",
                   help="serve the flight live to Foxglove (WebSocket, foxglove.sdk.v1) on PORT (default 8765; "
                   "0: a free one; HOST:PORT to bind other than 127.0.0.1)")
    p.set_defaults(run=cmd_fly)
    p = sub.add_parser("sitl", help="the SITL bridge alone, for other clients (a ground station, an SDK)")
    p.add_argument("mission", nargs="?", help=MISSION_HELP + "; none: the embedded default")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--listen", metavar="URL", help="wait for the peer: udpin:HOST:PORT (udp:) or tcpin:HOST:PORT")
    where.add_argument("--connect", metavar="URL", help="go to the peer (as PX4's SITL to port 14540): "
                       "udpout:HOST:PORT or tcp:HOST:PORT")
    p.add_argument("--gcs", metavar="URL", help="a ground station's endpoint too, e.g. udpin:127.0.0.1:14550")
    p.add_argument("--lockstep", action="store_true", help="step when the answering setpoint arrives")
    _add_mission_options(p)
    p.set_defaults(run=cmd_sitl)
    p = sub.add_parser("bench", help="measure each part (control sample, law, plant, bridge, log) and whole runs")
    p.add_argument("mission", nargs="?", default="paper/baseline", metavar="MISSION",
                   help="mission file or shipped name (default: paper/baseline)")
    p.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                   help="override a mission key")
    p.add_argument("--calls", type=int, default=20000, metavar="N", help="calls per per-call figure")
    p.add_argument("--parts-only", action="store_true", help="skip the whole-process runs (sim, fly)")
    p.add_argument("--json", metavar="OUT", help="also write the figures as JSON (-: on stdout, alone)")
    p.set_defaults(run=cmd_bench)
    p = sub.add_parser("keygen", help="write a new MAVLink 2 signing key (mode 0600) for security.signing_key_file")
    p.add_argument("file", metavar="FILE", help="where to write it; an existing file is never overwritten")
    p.set_defaults(run=cmd_keygen)
    p = sub.add_parser("review", help="recompute the metrics from a flight log and draw the review figures")
    p.add_argument("log", metavar="LOG.mcap", help="flight log written by sim or fly")
    p.add_argument("more", nargs="*", metavar="LOG2.mcap", help="more logs: overlay them all (a sweep)")
    p.add_argument("--plots", metavar="DIR", help="write the PNG figures into this directory")
    p.add_argument("--metrics", metavar="OUT.json", help="write the recomputed metrics as JSON (-: on stdout, and "
                   "nothing else there)")
    p.add_argument("--recover", metavar="FIXED.mcap", help="first rewrite a truncated log (after a crash) as an "
                   "indexed file, then review that")
    p.set_defaults(run=cmd_review)
    from offboard.campaign import command as campaign

    campaign.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``slungload`` console script."""
    args = build_parser().parse_args(argv)
    args.stdout = sys.stdout  # --metrics - writes here; everything else that would go there goes to stderr
    quiet_stdout = getattr(args, "metrics", None) == METRICS_STDOUT
    try:
        with contextlib.redirect_stdout(sys.stderr if quiet_stdout else sys.stdout):
            return int(args.run(args))
    except SlungloadError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_ERROR
    except BrokenPipeError:  # the reader of stdout went away (`slungload missions | head`): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nor fail again flushing at exit
        return EXIT_ERROR
    except Exception as exc:  # a defect: one line for the user, the traceback on request
        if os.environ.get("SLUNGLOAD_DEBUG"):
            raise
        print(f"error: internal: {type(exc).__name__}: {exc} (set SLUNGLOAD_DEBUG=1 for the traceback)",
              file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
