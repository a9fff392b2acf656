"""``slungload bench``: the figures that say how fast each part runs, measured side by side in one process.

Each figure is measured here, on this machine, now; nothing is remembered from elsewhere. Per-call figures are
the median and the 99th percentile over many calls after a warm-up; whole runs are wall times of one run
(``farm-bench`` gives medians over whole processes when a ratio between two builds matters).

- one control sample as the app runs it: ``ControlPeriod`` (domain check, the trajectory's jet, the law (82),
  the estimators' step) along the baseline's own closed loop;
- the law alone: u_cl of (82) and xi' through the compiled function's buffers;
- a plant step: the bridge's taut plant (4)-(5) over one telemetry period, holding a hover force;
- a bridge step: the emulated autopilot's work in lockstep, sans-IO: take the answering setpoint from its bytes
  as the bridge's server does, then step vehicle and plant and pack the telemetry;
- a log record: ``FlightLog.record`` of one control period;
- ``sim`` (continuous) and ``sim --rate 250`` of the mission, and lockstep ``fly --sitl`` of it as whole
  processes (real-time factor = flight seconds / wall seconds), with their peak memory;
- peak memory (MB) of this process (``getrusage``) and of the largest process the whole runs were (VmHWM read
  from /proc while they run: a child's ru_maxrss would start at this process's size);
- the comparison of docs/comparison.md (:mod:`offboard.sim.comparison`): four controllers on four scenarios, the
  contract's figures of each run and its RMS error over the paper's controller's, with the wall time it took;
- the machine's pace: a fixed piece of plain Python work, timed first and last, so that a table read later says
  whether its minute was a fast or a slow one (a shared machine's speed can swing by 2x from minute to minute).

``--parts-only`` measures the per-call figures and this process's peak memory alone.
"""

from __future__ import annotations

import itertools
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from offboard.control.compensation import inner_loop
from offboard.control.controller import Controller
from offboard.control.period import ControlPeriod
from offboard.kernel import mission as mission_mod
from offboard.kernel import trajectory
from offboard.kernel.mavlink import setpoints
from offboard.kernel.mavlink.codec import Codec
from offboard.log.schema import LinkHealth, LogSample
from offboard.log.writer import FlightLog
from offboard.sim import closed_loop, comparison
from sim_bridge import scenario
from sim_bridge.plant import Plant

WARM_UP_CALLS = 200


@dataclass(frozen=True)
class Figure:
    """One line of the table: what was measured, its value(s) and unit."""

    name: str
    median: float
    p99: float | None
    unit: str
    note: str = ""
    values: dict[str, float | None] | None = None  # a comparison row's cells (comparison.COLUMNS), else None


def time_calls(call: Callable[[], object], calls: int) -> np.ndarray:
    """Seconds taken by each of ``calls`` calls, after WARM_UP_CALLS unmeasured ones."""
    for _ in range(WARM_UP_CALLS):
        call()
    out = np.empty(calls)
    clock = time.perf_counter
    for k in range(calls):
        start = clock()
        call()
        out[k] = clock() - start
    return out


def _reference_work() -> float:
    """A fixed piece of plain Python (float arithmetic, a dict, a loop), nothing of this project's: its time
    follows the interpreter's speed on this machine now, and no change to the project moves it."""
    total, last = 0.0, {}
    for i in range(64):
        total += (i * 0.5) ** 0.5
        last[i & 7] = total
    return total + len(last)


def machine_pace(calls: int, when: str) -> Figure:
    """The time of :func:`_reference_work` now (``when``: at which point of the run)."""
    return per_call(f"the machine's pace: fixed Python work, {when}", time_calls(_reference_work, calls),
                    "compare runs by this row first")


def per_call(name: str, seconds: np.ndarray, note: str = "") -> Figure:
    us = seconds * 1e6
    return Figure(name, float(np.median(us)), float(np.percentile(us, 99)), "us", note)


def control_sample(m: mission_mod.Mission, calls: int) -> list[Figure]:
    """The control period along the mission's own sampled closed loop, and the law alone."""
    loop = closed_loop.simulate_sampled(m, 250.0, duration_s=calls / 250.0)
    ctrl = Controller.from_mission(m)
    traj = trajectory.from_mission(m.trajectory)
    period = ControlPeriod(ctrl, traj, inner_loop=inner_loop(m, ctrl.gains, ctrl.compiled))
    samples = itertools.cycle(list(zip(loop.t_s.tolist(), loop.z)))  # the harness's own cost kept small

    def one() -> None:
        t, z = next(samples)
        period(t, z, 1 / 250.0)

    jet = traj.jet(1.7, 4)
    z, xi = loop.z[len(loop.z) // 2], loop.xi[len(loop.xi) // 2]
    law = per_call("the law alone (82), compiled, buffers", time_calls(lambda: ctrl.evaluate_into(z, xi, jet), calls),
                   "compiled" if ctrl.compiled else "interpreted (no C compiler)")
    return [per_call("one control sample (ControlPeriod)", time_calls(one, calls)), law]


def plant_step(m: mission_mod.Mission, calls: int) -> Figure:
    """One taut step of the bridge's plant holding the hover force."""
    plant = Plant(scenario.plant_params(m))
    z0 = mission_mod.initial_state(m, trajectory.from_mission(m.trajectory))
    plant.reset(z0[0:3], z0[3:6], z0[6:9], z0[9:12])
    dt = 1.0 / m.autopilot.telemetry_hz
    hover = np.array([0.0, 0.0, (m.vehicle.mass_kg + m.load.mass_kg) * 9.81])
    wind_load, wind_vehicle = np.array(m.wind.load_force_n), np.array(m.wind.vehicle_force_n)
    return per_call(f"a plant step ({1e3 * dt:g} ms, taut)",
                    time_calls(lambda: plant.step(dt, hover - wind_load - wind_vehicle, wind_load, wind_vehicle),
                               calls))


def bridge_step(m: mission_mod.Mission, calls: int) -> Figure:
    """The emulated autopilot in lockstep flight: handle the answer's bytes, then tick (physics + telemetry)."""
    ap = scenario.autopilot(m)
    peer, parser = Codec(m.link.system_id, m.link.component_id), Codec(255, 0)
    output, target = setpoints.output_mode(m), (m.autopilot.system_id, m.autopilot.component_id)
    hover = np.array([0.0, 0.0, (m.vehicle.mass_kg + m.load.mass_kg) * 9.81]) \
        - np.array(m.wind.load_force_n) - np.array(m.wind.vehicle_force_n)

    def answer() -> bytes:
        msg, _ = output.setpoint(hover, ap.telemetry_stamp_ms, target)
        return peer.frame(msg)

    def handle(data: bytes) -> None:
        ap.handle_datagram(parser, data)

    for _ in range(5):
        handle(answer())
        ap.tick()
    handle(peer.frame(mavlink.MAVLink_command_long_message(*target, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                                            0, 0, 0, 0, 0, 0)))
    handle(peer.frame(mavlink.MAVLink_command_long_message(*target, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0,
                                                            0, 0, 0)))
    while not ap.flying:
        handle(answer())
        ap.tick()
    seconds = np.empty(calls)
    for k in range(calls):  # the peer's work (building the answer) is outside the clock
        data = answer()
        start = time.perf_counter()
        handle(data)
        ap.tick()
        seconds[k] = time.perf_counter() - start
    return per_call("a bridge step (handle the answer, tick)", seconds[min(WARM_UP_CALLS, calls // 2):])


def log_record(calls: int) -> Figure:
    """FlightLog.record of a hovering sample with every optional channel filled; the file's size per second."""
    rng = np.random.default_rng(0)
    jet = np.zeros((6, 3))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        with FlightLog.open(path, {"name": "bench"}, desired_path_m=np.zeros((200, 3))) as log:
            k = iter(range(10**9))

            def record() -> None:
                i = next(k)
                z = np.concatenate([[0.0, 0.0, 1.0], [0.0, 0.0, 2.1], 0.01 * rng.standard_normal(6)])
                log.record(LogSample(t=i / 250.0, z=z, p_star=jet, u_enu=np.array([0.0, 0.0, 14.7]),
                                     xi=rng.standard_normal(12), setpoint_ned=rng.standard_normal(3),
                                     d_true=np.ones(3), D_true=np.ones(3), tension_true=3.9, tension_predicted=3.9,
                                     v6=1e-3, link=LinkHealth(rx=2 * i, tx=i, setpoints_sent=i, telemetry_gaps=0,
                                                              telemetry_age_s=0.004, loop_period_s=0.004)))
            seconds = time_calls(record, calls)
        kb_per_s = path.stat().st_size / ((calls + WARM_UP_CALLS) / 250.0) / 1e3
    return per_call("a log record (FlightLog.record)", seconds, f"{kb_per_s:.0f} kB per second of flight at 250 Hz")


# How often a whole run's memory is read while it runs, s. Its peak is read from /proc, not from getrusage: on
# Linux a child's ru_maxrss starts at the size of the process that spawned it (this one, with CasADi and the
# comparison loaded), which would hide a smaller child's own peak.
MEMORY_POLL_S = 0.02


def _peak_mb(pid: int) -> float:
    """VmHWM (MB) of the process pid and of its descendants now, the largest; 0 for a process already gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        own = next(float(line.split()[1]) / 1024 for line in status.splitlines() if line.startswith("VmHWM:"))
        children = [int(c) for task in Path(f"/proc/{pid}/task").iterdir()
                    for c in (task / "children").read_text().split()]
    except (OSError, StopIteration, ValueError):
        return 0.0
    return max([own] + [_peak_mb(child) for child in children])


def whole_run(name: str, argv: list[str], flight_s: float) -> tuple[Figure, float]:
    """A ``slungload`` command as its own process: wall time and real-time factor, those of the run inside it (its
    metrics' wall_s and realtime_factor: ``simulate()`` for ``sim``, t = 0 to the last record for ``fly``; without
    the start-up, the pre-stream and the figure), and the peak memory (MB) of the largest process it was (for
    ``fly``: the app or the bridge)."""
    with tempfile.TemporaryDirectory() as tmp, open(Path(tmp) / "stderr", "w+") as err:
        start = time.perf_counter()
        child = subprocess.Popen([sys.executable, "-m", "offboard.cli", *argv, "--quiet", "--log", "b.mcap",
                                  "--metrics", "b.json"], cwd=tmp, stdout=subprocess.DEVNULL, stderr=err)
        peak_mb = 0.0
        while child.poll() is None:
            peak_mb = max(peak_mb, _peak_mb(child.pid))
            time.sleep(MEMORY_POLL_S)
        wall = time.perf_counter() - start
        err.seek(0)
        last = err.read().strip().splitlines()[-1:]
        if child.returncode != 0:
            return Figure(name, float("nan"), None, "s", f"failed (exit {child.returncode}): {' '.join(last)}"), peak_mb
        run = json.loads((Path(tmp) / "b.json").read_text())
    note = (f"{flight_s / wall:.1f}x real time (the run {run['wall_s']:.2f} s, {run['realtime_factor']:.1f}x); "
            f"peak memory {peak_mb:.0f} MB")
    return Figure(name, wall, None, "s", note), peak_mb


def peak_memory(children_mb: list[float] | None) -> list[Figure]:
    """Peak resident memory (MB) of this process (getrusage) and, given the whole runs' peaks, of the largest
    process they were (read from /proc while they ran)."""
    figures = [Figure("peak memory, this process", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      None, "MB")]
    if children_mb is not None:
        figures.append(Figure("peak memory, child processes (the largest)", max(children_mb), None, "MB"))
    return figures


def comparison_figures() -> list[Figure]:
    """The comparison's rows (median: the RMS error, m) and the wall time of all its runs."""
    start = time.perf_counter()
    rows = comparison.compare()
    wall = time.perf_counter() - start
    figures = [Figure(r.label, float(r.run.metrics["rms_error_last_m"]), None, "m", "comparison",  # type: ignore
                      r.cells()) for r in rows]
    return figures + [Figure(f"comparison, {len(rows)} runs at {comparison.RATE_HZ:g} Hz", wall, None, "s")]


def run(mission: str, overrides: list[str], calls: int = 20000, whole: bool = True) -> list[Figure]:
    """Every figure of the table, for the mission file ``mission`` with ``overrides`` (``--set`` items); without
    ``whole`` only the per-call figures and this process's peak memory."""
    m = mission_mod.load(mission, overrides)
    figures = [machine_pace(calls, "first"), *control_sample(m, calls)]
    figures += [plant_step(m, calls), bridge_step(m, calls), log_record(min(calls, 15000))]
    if not whole:
        return figures + [machine_pace(calls, "last"), *peak_memory(None)]
    flight_s, sets = m.sim.duration_s, [item for o in overrides for item in ("--set", o)]
    runs = [whole_run(f"sim, {flight_s:g} s (continuous)", ["sim", mission, *sets], flight_s),
            whole_run(f"sim --rate 250, {flight_s:g} s", ["sim", mission, "--rate", "250", *sets], flight_s),
            whole_run(f"fly --sitl --lockstep, {flight_s:g} s", ["fly", mission, "--sitl", "--lockstep", *sets],
                      flight_s)]
    figures += [figure for figure, _ in runs] + comparison_figures()
    return figures + [machine_pace(calls, "last"), *peak_memory([peak for _, peak in runs])]


def machine() -> str:
    """One line on where the figures were measured."""
    return f"{platform.processor() or platform.machine()}, {platform.python_implementation()} " \
           f"{platform.python_version()}, {platform.system()} {platform.release()}"


def table(figures: list[Figure]) -> str:
    """The figures as a markdown table, the comparison's rows (if any) as a second one."""
    rows = ["| figure | median | p99 | unit | note |", "| --- | ---: | ---: | --- | --- |"]
    for f in figures:
        if f.values is None:
            p99 = "" if f.p99 is None else f"{f.p99:.2f}"
            rows.append(f"| {f.name} | {f.median:.2f} | {p99} | {f.unit} | {f.note} |")
    compared = [(f.name, f.values) for f in figures if f.values is not None]
    return "\n".join(rows) + (f"\n\n{comparison.markdown(compared)}" if compared else "")


def write_json(figures: list[Figure], path: str) -> None:
    """The figures as JSON (``-``: standard output)."""
    text = json.dumps({"machine": machine(), "figures": [asdict(f) for f in figures]}, indent=2)
    if path == "-":
        print(text)
    else:
        Path(path).write_text(text + "\n")
