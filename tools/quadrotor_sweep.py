"""The quadrotor's inner-loop sweep: the paper's baseline behind PX4's chain at several speeds of the inner loop
(MC_ROLL_P = MC_PITCH_P, SIH_T_TAU), and the held-out variants, with and without compensation.

Each point is ``slungload sim MISSION --rate 250`` (the app's sampled loop on the bridge's emulated vehicle and
autopilot, equal to ``fly --lockstep`` to float32), run in-process; a run whose load error passes
``--diverged-m`` is stopped there and reported as diverged (the simulation has no failsafe). Columns:

* attitude, off: ``vehicle.output = "attitude"`` without compensation (u's attitude as it is);
* attitude, on: the same with compensation: the rates law (steps 7 to 9) through PX4's attitude P loop inverted
  (docs/inner_loop.md, section 10);
* rates, off: ``vehicle.output = "rates"``, step 7 alone (the rate loop and rotors taken as instantaneous);
* rates, on: steps 7 to 9 (docs/inner_loop.md, section 9).

Prints a markdown table (RMS error over the last 20 s, and in brackets the lowest true tension) and writes a
figure. A rates column stands for every MC_ROLL_P (the attitude loop is bypassed), so it is flown at 6.5 only;
the attitude columns go through PX4's attitude loop and are flown at every MC_ROLL_P.

    .venv/bin/python tools/quadrotor_sweep.py [--full] [--workers 2] [--figure docs/figures/quadrotor_sweep.png]
        [--json outcomes.json]; --replot outcomes.json redraws them
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

BASELINE = "missions/quadrotor/baseline.toml"
VARIANTS = ("missions/quadrotor/heavy_load.toml", "missions/quadrotor/fast_lemniscate.toml",
            "missions/quadrotor/hover_rates.toml", "missions/quadrotor/dryden.toml")
COLUMNS = {"attitude, off": ["vehicle.output=attitude", "controller.inner_loop_compensation=false"],
           "attitude, on": ["vehicle.output=attitude", "controller.inner_loop_compensation=true"],
           "rates, off": ["vehicle.output=rates", "controller.inner_loop_compensation=false"],
           "rates, on": ["vehicle.output=rates", "controller.inner_loop_compensation=true"]}
VARIANT_COLUMNS = ("attitude, on", "rates, off", "rates, on")
ATTITUDE_COLUMNS = ("attitude, off", "attitude, on")
# A rates setpoint bypasses PX4's attitude loop: MC_ROLL_P does not enter the rates columns (the bridge runs
# attitude_control only for an attitude setpoint), so they are flown at this value and stand for every MC_ROLL_P.
BYPASSED_ROLL_P = 6.5
ROLL_P = (2.0, 4.0, 6.5, 9.0, 12.0)
MOTOR_TAU_S = (0.02, 0.05, 0.1)
QUICK = ((2.0, 0.05), (6.5, 0.05), (12.0, 0.05), (6.5, 0.02), (6.5, 0.1))
RATE_HZ = 250.0
WINDOW_S = 20.0


@dataclass(frozen=True)
class Point:
    """One run: the row's label, the mission file, the column and the overrides."""

    row: str
    mission: str
    column: str
    overrides: tuple[str, ...]


@dataclass(frozen=True)
class Outcome:
    """What a run gave: the RMS error over the last 20 s (m), the lowest true tension (N), or the time it
    diverged (s), and the wall time (s)."""

    point: Point
    rms_m: float | None
    min_tension_n: float | None
    diverged_at_s: float | None
    wall_s: float


class Diverged(Exception):
    def __init__(self, t_s: float) -> None:
        super().__init__(f"diverged at {t_s:.1f} s")
        self.t_s = t_s


def run(point: Point, diverged_m: float) -> Outcome:
    """Simulate one point (sampled at 250 Hz on the emulated quadrotor)."""
    from offboard.kernel import mission
    from offboard.sim import closed_loop

    m = mission.load(point.mission, list(point.overrides))
    start = time.perf_counter()

    def watch(t_s: float, error_m: float) -> None:
        if not error_m < diverged_m:
            raise Diverged(t_s)

    try:
        result = closed_loop.simulate_sampled(m, RATE_HZ, progress=watch, progress_every_s=0.5)
    except Diverged as exc:
        return Outcome(point, None, None, exc.t_s, time.perf_counter() - start)
    except closed_loop.LoopAborted as exc:
        return Outcome(point, None, None, exc.t_s, time.perf_counter() - start)
    error = np.linalg.norm(result.z[:, 0:3] - result.desired_m, axis=1)
    window = result.t_s >= result.t_s[-1] - WINDOW_S
    return Outcome(point, float(np.sqrt(np.mean(error[window] ** 2))), float(np.min(result.tension_n)), None,
                   time.perf_counter() - start)


def _run(args: tuple[Point, float]) -> Outcome:
    return run(*args)


def points(full: bool) -> list[Point]:
    """The grid's points (the quick subset unless ``full``), then the variants'."""
    grid = [(p, t) for p in ROLL_P for t in MOTOR_TAU_S] if full else list(QUICK)
    out = []
    for roll_p, tau in grid:
        inner = (f"autopilot.mc_roll_p={roll_p}", f"autopilot.mc_pitch_p={roll_p}",
                 f"vehicle.motor_time_constant_s={tau}")
        out += [Point(grid_row(roll_p, tau), BASELINE, column, (*COLUMNS[column], *inner)) for column in COLUMNS
                if column in ATTITUDE_COLUMNS or roll_p == BYPASSED_ROLL_P]
    for path in VARIANTS:
        row = Path(path).stem.replace("_", " ")
        out += [Point(row, path, column, tuple(COLUMNS[column])) for column in VARIANT_COLUMNS]
    return out


def grid_row(roll_p: float, tau: float) -> str:
    return f"MC_ROLL_P {roll_p:g}, SIH_T_TAU {tau:g} s"


def cell(o: Outcome | None) -> str:
    if o is None:
        return "-"
    if o.rms_m is None:
        return f"diverged at {o.diverged_at_s:.1f} s"
    return f"{o.rms_m:.3g} m ({o.min_tension_n:.2f} N)"


def table(outcomes: list[Outcome]) -> str:
    """The markdown table: one row per inner loop or variant, one column per output and compensation."""
    rows: dict[str, dict[str, Outcome]] = {}
    for o in outcomes:
        rows.setdefault(o.point.row, {})[o.point.column] = o
    lines = ["| inner loop / variant | " + " | ".join(COLUMNS) + " |", "| --- |" + " --- |" * len(COLUMNS)]
    for row, cells in rows.items():
        texts = []
        for c in COLUMNS:
            o = cells.get(c)
            if o is None and c not in ATTITUDE_COLUMNS and row.startswith("MC_ROLL_P"):
                tau = row.split("SIH_T_TAU ")[1].split(" s")[0]
                same = rows.get(grid_row(BYPASSED_ROLL_P, float(tau)), {}).get(c)
                texts.append(f"{cell(same)} (as MC_ROLL_P {BYPASSED_ROLL_P:g})" if same else "-")
            else:
                texts.append(cell(o))
        lines.append(f"| {row} | " + " | ".join(texts) + " |")
    return "\n".join(lines)


def figure(outcomes: list[Outcome], path: Path) -> None:
    """RMS error against MC_ROLL_P (SIH_T_TAU 0.05 s) and against SIH_T_TAU (MC_ROLL_P 6.5), log scale; a
    diverged run is drawn at the top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = [o for o in outcomes if o.point.mission == BASELINE]
    top = 100.0
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, (fixed_key, fixed, free_key, label) in zip(axes, (
            ("vehicle.motor_time_constant_s", 0.05, "autopilot.mc_roll_p", "MC_ROLL_P = MC_PITCH_P (1/s)"),
            ("autopilot.mc_roll_p", 6.5, "vehicle.motor_time_constant_s", "SIH_T_TAU (s)"))):
        for column in COLUMNS:
            xs, ys, lost = [], [], []
            for o in grid:
                values = dict(item.split("=") for item in o.point.overrides if "=" in item)
                if o.point.column != column or not math.isclose(float(values[fixed_key]), fixed):
                    continue
                x = float(values[free_key])
                if o.rms_m is None:
                    lost.append(x)
                else:
                    xs.append(x)
                    ys.append(o.rms_m)
            if free_key == "autopilot.mc_roll_p" and column not in ATTITUDE_COLUMNS and xs:
                xs, ys = [min(ROLL_P), max(ROLL_P)], [ys[0], ys[0]]   # the attitude loop is bypassed
            order = np.argsort(xs)
            line, = ax.plot(np.array(xs)[order], np.array(ys)[order], "o-", label=column)
            if lost:  # one height per column, so that the crosses do not hide each other
                height = top * 1.6 ** list(COLUMNS).index(column)
                ax.plot(lost, [height] * len(lost), "x", color=line.get_color(), markersize=9)
        ax.set_xlabel(label)
        ax.set_yscale("log")
        ax.axhline(0.03, color="grey", linestyle=":", linewidth=1)
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("RMS error, last 20 s (m); x: diverged")
    axes[0].set_title("SIH_T_TAU = 0.05 s")
    axes[1].set_title("MC_ROLL_P = 6.5")
    axes[0].legend(fontsize=8)
    fig.suptitle("Quadrotor behind PX4's chain, the paper's baseline, sampled at 250 Hz, 60 s")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--full", action="store_true", help="the whole grid (15 inner loops), not the quick five")
    parser.add_argument("--workers", type=int, default=2, help="processes run at once")
    parser.add_argument("--diverged-m", type=float, default=30.0, help="stop a run whose load error passes this")
    parser.add_argument("--figure", type=Path, default=Path("docs/figures/quadrotor_sweep.png"))
    parser.add_argument("--only", default=None, help="run only the columns whose name contains this")
    parser.add_argument("--json", type=Path, default=None, help="also write the outcomes here")
    parser.add_argument("--replot", type=Path, default=None, help="table and figure of outcomes --json wrote")
    args = parser.parse_args()
    if args.replot is not None:
        outcomes = [Outcome(Point(**{**o["point"], "overrides": tuple(o["point"]["overrides"])}),
                            *(o[k] for k in ("rms_m", "min_tension_n", "diverged_at_s", "wall_s")))
                    for o in json.loads(args.replot.read_text())]
        order = [(p.row, p.column) for p in points(True)]
        outcomes.sort(key=lambda o: order.index((o.point.row, o.point.column)))
        print(table(outcomes))
        figure(outcomes, args.figure)
        return
    todo = [p for p in points(args.full) if args.only is None or args.only in p.column]
    first = sorted(todo, key=lambda p: ("rates, on", "rates, off", "attitude, off", "attitude, on").index(p.column))
    with multiprocessing.get_context("fork").Pool(args.workers) as pool:
        outcomes = []
        for o in pool.imap_unordered(_run, [(p, args.diverged_m) for p in first]):
            print(f"  {o.point.row} | {o.point.column}: {cell(o)} [{o.wall_s:.0f} s]", flush=True)
            outcomes.append(o)
    outcomes.sort(key=lambda o: todo.index(o.point))
    if args.json is not None:
        args.json.write_text(json.dumps([dataclasses.asdict(o) for o in outcomes], indent=1))
    print(table(outcomes))
    figure(outcomes, args.figure)
    print(f"figure: {args.figure}")


if __name__ == "__main__":
    main()
