"""The flight log: an MCAP file that Foxglove and every MCAP reader opens, written once per control period.

Writer: :class:`offboard.log.mcapfile.ChunkWriter` (the ``mcap`` package's records; one ``struct`` call per message;
chunks finished on demand, which is what bounds the loss on a crash), and each message a dict written as JSON by
orjson (:mod:`offboard.log.messages`). The live view (:mod:`offboard.log.live`, foxglove-sdk's WebSocket server)
is a second sink: ``FlightLog.live`` is handed every message as written, the same topic, time and JSON bytes.

Encoding: JSON messages, each channel with a JSON schema. Foxglove's well-known schemas (in their JSON
form) where one fits, so the 3-D panel shows the bodies without plugins:

===========  ======================  ==========================================================
topic        schema                  content
===========  ======================  ==========================================================
/tf          foxglove.FrameTransforms world -> vehicle, world -> load, world -> desired (ENU)
/scene       foxglove.SceneUpdate    the cable as a line between the bodies, spheres at the
                                     bodies and the desired point; the desired path (1 Hz)
/log         foxglove.Log            every event (mode, arming, failsafe, ...)
/state       slungload.State         z = (p, P, v, V) of the paper, ENU, and the wall clock
/desired     slungload.Desired       the jet (p_*, p_*', ..., p_*^(k)) the controller used; the load's
                                     error p - p_* and its norm (for plots)
/control     slungload.Control       force u (ENU, N) as computed; the setpoint as sent (NED)
/estimates   slungload.Estimates     d_T, D_T, d_tau, D_tau; d_true, D_true where known
/tension     slungload.Tension       true tension and slack (plant), predicted (5)/(83)
/lyapunov    slungload.Lyapunov      V_6 where computable
/link        slungload.Link          rx/tx counters, telemetry age, drops, loop period, failsafe
===========  ======================  ==========================================================

/state, /desired, /control, /estimates: every record; /tension, /lyapunov, /link: every record that
carries them; /tf and /scene: at ``viz_rate_hz`` of flight time (default 50 Hz).

Time: each message carries its flight time ``t`` (s; t = 0 at OFFBOARD) as a JSON number, which is what
`review` reads back (exactly: JSON floats round-trip). The MCAP log time is that flight time shifted to
the Unix epoch at the first record (so Foxglove replays at flight speed also for lockstep runs, which are
faster than real time); the publish time equals it (the wall clock is in /state's ``wall_s``).

Host faults: a write that fails (a full disk, ENOSPC; a file size limit) stops the file there, never the caller:
the error is kept (:attr:`FlightLog.error`, and ``on_error(reason)`` is called once), every later write is dropped,
and the records go on into the metrics, which are streamed (:meth:`FlightLog.metrics`, in constant memory). What
was written before stays readable as a truncated log (``review --recover``).

Crash safety: the file is written without a user-space buffer, and a chunk is finished when it holds
``chunk_period_s`` of flight time or of wall time (default 0.5 s), or ``chunk_size`` bytes of messages (64 KiB
uncompressed), whichever comes first, and always after a whole record; so a kill -9 loses only the open
chunk, and never half a control period. Every complete chunk is
then readable by a streaming reader, and :func:`recover` rewrites an indexed file from them.

Metadata records (written first, so a crash keeps them): ``mission`` (the mission table as JSON),
``versions`` (slungload: the installed distribution's version; python, numpy, casadi, pymavlink, mcap), ``git``
(the revision of the project's own checkout when it runs from one, else "unknown"),
``log`` (the layout of xi and this log's settings); and, when the app calls :meth:`FlightLog.write_metrics`,
``metrics`` (review never reads it).
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import time
import tomllib
from pathlib import Path
from types import TracebackType
from typing import Any, Callable

import numpy as np
from mcap.writer import IndexType
from numpy.typing import NDArray

from offboard import version
from offboard.log import messages, scene
from offboard.log.mcapfile import ChunkWriter
from offboard.log.messages import encode
from offboard.log.schema import CHANNELS, LEVELS, LOG_FORMAT_VERSION, XI_LAYOUT, LogError, LogSample
from offboard.metrics import StreamingMetrics

Array = NDArray[np.float64]
DEFAULT_CHUNK_SIZE = 64 * 1024
DEFAULT_CHUNK_PERIOD_S = 0.5
DEFAULT_VIZ_RATE_HZ = 50.0
PATH_PERIOD_S = 1.0
# No attachment index: this log has no attachments, and an empty group's summary offset is flagged by checkers.
INDEX_TYPES = IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA


class _DirectFile:
    """A write-only file with no user-space buffer: each write the MCAP writer makes (a whole chunk and its
    indexes) reaches the operating system at once, so a killed process loses only what is still in memory.

    Fails soft: the first write the system refuses (a full disk) is kept in ``error`` (and told to ``on_error``),
    and from then on nothing more is written; the writer above goes on as if it had been."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._position = 0
        self.error: str | None = None
        self.on_error: Callable[[str], None] | None = None

    def write(self, data: bytes | bytearray | memoryview) -> int:
        view = memoryview(data)
        if self.error is None:
            try:
                while view:
                    view = view[os.write(self._fd, view):]
            except OSError as exc:
                self.error = f"{exc.strerror or exc} (after {self._position + len(data) - len(view)} bytes)"
                if self.on_error is not None:
                    self.on_error(self.error)
        self._position += len(data)
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        """Nothing is buffered here."""

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        try:
            os.close(self._fd)
        except OSError as exc:  # a network file system may report a failed write only now
            if self.error is None:
                self.error = f"{exc.strerror or exc} (on close)"


__all__ = ["FlightLog", "LogError", "encode", "git_revision", "project_checkout"]


def _floats(value: Array | None) -> list[float] | None:
    return None if value is None else np.asarray(value, dtype=float).ravel().tolist()


def _versions() -> dict[str, str]:
    from importlib import metadata as importlib_metadata

    versions = {"slungload": version(), "python": platform.python_version()}
    for name in ("numpy", "casadi", "pymavlink", "mcap"):
        try:
            versions[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            versions[name] = "unknown"
    return versions


def project_checkout() -> Path | None:
    """The project's own checkout this package runs from: the directory holding the ``offboard`` package when it
    is a git work tree's top (``.git``) with this project's pyproject.toml; None for an installed copy (a wheel in
    site-packages, which may well lie inside some other repository)."""
    source = Path(__file__).resolve().parents[2]
    try:
        project = tomllib.loads((source / "pyproject.toml").read_text(encoding="utf-8")).get("project", {})
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    return source if (source / ".git").exists() and project.get("name") == "slungload" else None


def git_revision() -> str:
    """The git revision of the project's own checkout this package runs from (suffix '-dirty' with local
    changes), or "unknown" when it runs from an installed copy (:func:`project_checkout`)."""
    source = project_checkout()
    if source is None:
        return "unknown"
    try:
        rev = subprocess.run(["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{rev}-dirty" if dirty else rev or "unknown"


class FlightLog:
    """An MCAP flight log being written. Use as a context manager::

        with FlightLog.open("flight.mcap", mission_table) as log:
            log.event(0.0, "info", "OFFBOARD")
            log.record(LogSample(...))          # once per control period
        metrics = log.metrics()                 # streamed: equal to review's of the file

    Closing (also on an exception or Ctrl-C) finishes the open chunk and writes the summary and index.
    """

    def __init__(self, path: Path, mission_table: dict[str, Any], *, output: str, desired_path_m: Array | None,
                 chunk_size: int, chunk_period_s: float, viz_rate_hz: float | None,
                 expected_records: int | None = None) -> None:
        self.path = path
        self._file = _DirectFile(path)
        # Chunks are finished here, after whole records, so that a crash never leaves half a control period behind.
        self._writer = ChunkWriter(self._file, library=f"slungload {version()}")
        self._chunk_size = chunk_size
        self._channels = {topic: self._register(topic, schema) for topic, schema in CHANNELS.items()}
        self._sequence = dict.fromkeys(CHANNELS, 0)
        self._output = output
        self._path = None if desired_path_m is None else np.asarray(desired_path_m, dtype=float).tolist()
        self._chunk_period_s = chunk_period_s
        self._viz_period_s = 0.0 if not viz_rate_hz else 1.0 / viz_rate_hz
        self._wall0 = time.perf_counter()
        self._base_ns: int | None = None
        self._chunk_t0: float | None = None
        self._chunk_wall0 = self._wall0
        self._next_viz = -math.inf
        self._next_path = -math.inf
        self._last_t = 0.0
        self._records = 0
        self._last_wall = 0.0
        self._final: tuple[list[float], list[float] | None, list[float] | None] | None = None  # xi, d, D
        self._metrics = StreamingMetrics(expected_records)
        self._closed = False
        # A second sink (offboard.log.live): live(topic, log_time_ns, json_bytes) for every message written.
        self.live: Callable[[str, int, bytes], None] | None = None
        self._write_metadata(mission_table)

    @classmethod
    def open(cls, path: str | Path, mission_table: dict[str, Any], *, output: str | None = None,
             desired_path_m: Array | None = None, chunk_size: int = DEFAULT_CHUNK_SIZE,
             chunk_period_s: float = DEFAULT_CHUNK_PERIOD_S,
             viz_rate_hz: float | None = DEFAULT_VIZ_RATE_HZ, expected_records: int | None = None) -> "FlightLog":
        """Create the log file (its parent directory too) and write the metadata.

        Parameters
        ----------
        path : the .mcap file to create (overwritten if it exists).
        mission_table : the mission as a table (TOML parsed, overrides applied), stored as JSON metadata.
        output : the vehicle's output mode written on /control (default: the table's vehicle.output).
        desired_path_m : (K, 3) points of the desired path, ENU, m, drawn on /scene (none: not drawn).
        chunk_size : finish a chunk above this many uncompressed bytes.
        chunk_period_s : finish a chunk once it spans this much flight or wall time, s.
        viz_rate_hz : rate of /tf and /scene in flight time (None: every record).
        expected_records : the records the flight plans (duration x rate), which sizes the metrics' p99 in constant
            memory (:class:`offboard.metrics.StreamingMetrics`; None: every loop period kept).
        """
        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            _DirectFile(path).close()  # can the file be made at all? (a write that fails later fails soft)
        except OSError as exc:
            raise LogError(f"{path}: cannot write the log: {exc.strerror or exc}") from None
        if output is None:
            vehicle = mission_table.get("vehicle", {})
            output = str(vehicle.get("output", "thrust_body")) if isinstance(vehicle, dict) else "thrust_body"
        return cls(path, mission_table, output=output, desired_path_m=desired_path_m, chunk_size=chunk_size,
                   chunk_period_s=chunk_period_s, viz_rate_hz=viz_rate_hz, expected_records=expected_records)

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _register(self, topic: str, schema: dict[str, Any]) -> int:
        schema_id = self._writer.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
        return self._writer.register_channel(topic, "json", schema_id)

    def _write_metadata(self, mission_table: dict[str, Any]) -> None:
        self._writer.add_metadata("mission", {"json": json.dumps(mission_table, sort_keys=True, default=str)})
        self._writer.add_metadata("versions", _versions())
        self._writer.add_metadata("git", {"revision": git_revision()})
        self._writer.add_metadata("log", {"format_version": LOG_FORMAT_VERSION, "xi_layout": XI_LAYOUT,
                                          "output": self._output, "time": "t: flight time, s; log_time: t + epoch"})

    @property
    def error(self) -> str | None:
        """Why the file stopped being written (a full disk), or None: the records since are in memory only."""
        return self._file.error

    @property
    def on_error(self) -> Callable[[str], None] | None:
        """Called once with the reason when the file stops being written (at once if it already has)."""
        return self._file.on_error

    @on_error.setter
    def on_error(self, callback: Callable[[str], None] | None) -> None:
        self._file.on_error = callback
        if callback is not None and self._file.error is not None:
            callback(self._file.error)

    @property
    def wall_s(self) -> float:
        """Wall-clock seconds stamped on the last record (the metrics' wall_s for a logged flight)."""
        return self._last_wall

    def _ns(self, t: float) -> int:
        if self._base_ns is None:
            self._base_ns = time.time_ns() - round(t * 1e9)
        return max(0, self._base_ns + round(t * 1e9))

    def _put(self, topic: str, log_ns: int, message: dict[str, Any]) -> None:
        data = encode(message)
        sequence = self._sequence[topic] = self._sequence[topic] + 1
        self._writer.add_message(self._channels[topic], log_ns, data, sequence)
        if self.live is not None:
            self.live(topic, log_ns, data)

    def record(self, sample: LogSample) -> None:
        """Write one control period: /state, /desired, /control, /estimates, and what the sample carries; and add
        it to the flight's metrics."""
        if self._closed:
            raise LogError(f"{self.path}: the log is closed")
        t = float(sample.t)
        if self._records and t <= self._last_t:
            raise LogError(f"record times must increase: {t} after {self._last_t}")
        ns = self._ns(t)
        wall = time.perf_counter() - self._wall0 if sample.wall_s is None else float(sample.wall_s)
        z = np.asarray(sample.z, dtype=float).tolist()
        jet = np.asarray(sample.p_star, dtype=float).reshape(-1, 3).tolist()
        xi = np.asarray(sample.xi, dtype=float).tolist()
        p_star = jet[0]
        error = [a - b for a, b in zip(z[0:3], p_star)]
        d_true, D_true = _floats(sample.d_true), _floats(sample.D_true)  # noqa: N806 - the paper's D
        tension = None if sample.tension_true is None else float(sample.tension_true)
        predicted = None if sample.tension_predicted is None else float(sample.tension_predicted)
        slack = None if sample.slack_true is None else bool(sample.slack_true)
        put = self._put
        put("/state", ns, messages.state(t, wall, z))
        put("/desired", ns, messages.desired(t, p_star, jet, error, math.hypot(*error)))
        put("/control", ns, messages.control(t, _floats(sample.u_enu), self._output, _floats(sample.setpoint_ned),
                                             _floats(sample.thrust_body_frd)))
        put("/estimates", ns, messages.estimates(t, xi, d_true, D_true))
        if tension is not None or slack is not None or predicted is not None:
            put("/tension", ns, messages.tension(t, tension, slack, predicted))
        if sample.v6 is not None:
            put("/lyapunov", ns, messages.lyapunov(t, float(sample.v6)))
        link = None
        h = sample.link
        if h is not None:
            period = None if h.loop_period_s is None else float(h.loop_period_s)
            age = None if h.telemetry_age_s is None else float(h.telemetry_age_s)
            put("/link", ns, messages.link(t, int(h.rx), int(h.tx), int(h.setpoints_sent), age, int(h.drops),
                                           int(h.telemetry_gaps), period, h.failsafe))
            link = {"setpoints_sent": int(h.setpoints_sent), "telemetry_gaps": int(h.telemetry_gaps),
                    "loop_period_s": period, "failsafe": h.failsafe}
        self._metrics.add(t, z[0:3], p_star, tension_n=tension, slack=slack, link=link)
        self._records += 1
        self._last_wall, self._final = wall, (xi, d_true, D_true)
        if t >= self._next_viz - 1e-9:  # a grid of flight time (rounding would otherwise skip records)
            self._next_viz = max(self._next_viz, t) + self._viz_period_s
            self._record_scene(t, ns, z, p_star)
        self._last_t = t
        self._maybe_finish_chunk(t)

    def _record_scene(self, t: float, ns: int, z: list[float], p_star: list[float]) -> None:
        """/tf and /scene of the bodies and the desired point; the desired path once per PATH_PERIOD_S."""
        stamp = scene.stamp(ns)
        self._put("/tf", ns, scene.frame_transforms(stamp, z, p_star))
        self._put("/scene", ns, scene.bodies(stamp, z, p_star))
        if self._path is not None and t >= self._next_path - 1e-9:
            self._next_path = max(self._next_path, t) + PATH_PERIOD_S
            self._put("/scene", ns, scene.desired_path(stamp, self._path))

    def _maybe_finish_chunk(self, t: float) -> None:
        if self._chunk_t0 is None:
            self._chunk_t0 = t
        now = time.perf_counter()
        if (t - self._chunk_t0 >= self._chunk_period_s or now - self._chunk_wall0 >= self._chunk_period_s
                or self._writer.open_bytes >= self._chunk_size):
            self._writer.finish_chunk()
            self._chunk_t0, self._chunk_wall0 = None, now

    def event(self, t: float | None, level: str | int, text: str) -> None:
        """Write a foxglove.Log message on /log at flight time t (None: the last record's time).

        level: "debug", "info", "warning", "error", "fatal" (or Foxglove's number 0..5)."""
        if self._closed:
            raise LogError(f"{self.path}: the log is closed")
        number = level if isinstance(level, int) else LEVELS.get(str(level).lower())
        if number is None or not 0 <= number <= 5:
            raise LogError(f"unknown log level {level!r}; use one of {', '.join(LEVELS)}")
        ns = self._ns(self._last_t if t is None else float(t))
        self._put("/log", ns, {"timestamp": scene.stamp(ns), "level": number, "message": str(text),
                               "name": "slungload", "file": "", "line": 0})

    def write_metrics(self, metrics: dict[str, Any]) -> None:
        """Store the flight's metrics as a metadata record named "metrics" (review recomputes, never reads it)."""
        self._writer.add_metadata("metrics", {"json": json.dumps(metrics, sort_keys=True)})

    def metrics(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """The contract's metrics of everything recorded so far (streamed, in constant memory: see
        :class:`offboard.metrics.StreamingMetrics`), which is what review recomputes from the file; wall_s is the
        last record's. Raises MetricsError when no record has t >= 0."""
        xi, d_true, D_true = self._final or ([math.nan] * 12, None, None)
        return self._metrics.metrics(wall_s=self._last_wall, estimates_final=np.array(xi, dtype=float),
                                     d_true=None if d_true is None else np.array(d_true),
                                     D_true=None if D_true is None else np.array(D_true), extra=extra)

    def close(self) -> None:
        """Finish the open chunk, write the summary and index, close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()
