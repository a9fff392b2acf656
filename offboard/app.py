"""The offboard application: fly a mission over MAVLink on asyncio.

Sequence (each step with a timeout and a message naming what did not happen):
connect -> HEARTBEAT of the autopilot -> telemetry rates (SET_MESSAGE_INTERVAL) -> vehicle and load state ->
setpoint stream (the equilibrium input (7b) at t = 0, for the zero winds the estimates start from) -> arm ->
OFFBOARD -> track -> hold (SITL) or land (a real autopilot) -> disarm.

Time. t = 0 is the OFFBOARD acknowledgement: the autopilot's boot time of that moment, which the bridge
returns in the acknowledgement's result_param2, else the stamp of the first state received after the
acknowledgement. Every later t is the telemetry's own stamp minus that, so lockstep and real time run the
same code, and the wall clock only judges staleness.

The law runs once per state sample (a vehicle and a load state of the same stamp): u = u_cl(t, z, xi) of (82)
held until the next sample (zero-order hold: nothing is sent in between) and xi integrated over the sample
interval by the controller's step (the same discretisation as ``sim --rate``). Each setpoint carries the
stamp of the telemetry it answers (time_boot_ms), which is what lets a lockstep bridge advance.

Failsafes (exit 3, the law stopped, HOLD commanded, the log and metrics written):
- no fresh vehicle or load state for ``link.telemetry_timeout_s`` of wall time (in lockstep, where the wall
  clock is not the flight's, for max(telemetry_timeout_s, autopilot.lockstep_timeout_s));
- the state or an estimate outside the controller's domain;
- the autopilot leaving OFFBOARD, or disarming, by itself.
A telemetry gap (the ``telemetry_gaps`` metric) is two consecutive state samples whose stamps lie more than
``link.telemetry_timeout_s`` apart: a hole in the autopilot's own record of the flight, which the log shows
and `review` recomputes; staleness on the wall clock is the failsafe above.
A predicted cable tension (5) below ``link.tension_warn_n``, with the winds the estimates imply, is a
warning in the log and on the terminal, not a failsafe.
"""

from __future__ import annotations

import asyncio
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from offboard import console, link, preflight
from offboard import mission as mission_mod
from offboard.closed_loop import domain_reason
from offboard.control.controller import Controller
from offboard.flatness import equilibrium
from offboard.frames import enu_to_ned
from offboard.log import FAILSAFE_PREFIX, FlightLog, LinkHealth, LogError, LogSample
from offboard.metrics import MetricsError, compute_metrics
from offboard.model import Params, disturbances, tension
from offboard.trajectory import from_mission as trajectory_from_mission
from offboard.trajectory import path_points

PRESTREAM_S = 0.5
LAND_TIMEOUT_S = 120.0
STATE_MESSAGES = (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
LOAD_MESSAGES = (mavlink.MAVLINK_MSG_ID_ODOMETRY, mavlink.MAVLINK_MSG_ID_WINCH_STATUS)
PX4_OFFBOARD = (link.PX4_MAIN_OFFBOARD, 0)


class FlightError(RuntimeError):
    """A step of the flight failed; ``exit_code`` 1 before take-off (nothing flew), 3 for an in-flight failsafe."""

    def __init__(self, reason: str, exit_code: int) -> None:
        super().__init__(reason)
        self.reason, self.exit_code = reason, exit_code


@dataclass(frozen=True)
class FlightResult:
    """What a flight produced: the contract's metrics, the failsafe reason (None: none), the exit code."""

    metrics: dict[str, Any]
    failsafe: str | None
    exit_code: int
    log_path: Path


@dataclass
class _Sample:
    """The latest state of one body: ENU position and velocity, its stamp (ms) and the wall time it arrived."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    stamp_ms: int
    wall_s: float


@dataclass
class _Telemetry:
    vehicle: _Sample | None = None
    load: _Sample | None = None
    tension_n: float | None = None
    armed: bool = False
    mode: tuple[int, int] | None = None
    last_fresh_wall_s: float = field(default_factory=time.monotonic)


def ground_truth(m: mission_mod.Mission) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(d_true, D_true) of (11) for a SITL flight of constant winds (the bridge flies the same mission)."""
    if m.wind.model != "constant":
        return None, None
    return disturbances(preflight.plant_params(m), m.wind.load_force_n, m.wind.vehicle_force_n)


class Flight:
    """One mission flown over a link (and optionally a second link for the load's state)."""

    def __init__(self, m: mission_mod.Mission, vehicle_link: link.Link, load_link: link.Link | None,
                 log: FlightLog, *, lockstep: bool, sitl: bool, quiet: bool = False) -> None:
        self.m, self.link, self.load_link, self.log = m, vehicle_link, load_link, log
        self.lockstep, self.sitl = lockstep, sitl
        self.traj = trajectory_from_mission(m.trajectory)
        self.ctrl = Controller.from_mission(m)
        self.belief: Params = preflight.controller_params(m)
        self.decoder = link.Decoder(m.link.target_system, m.link.target_component, m.link.load_system,
                                    m.link.load_component)
        self.d_true, self.D_true = ground_truth(m) if sitl else (None, None)
        self.tm = _Telemetry()
        self.xi = np.zeros(12)
        self.t0_ms: int | None = None
        self.offboard_acked = False
        self.last_stamp_ms = -1
        self.dt_s = 1.0 / m.link.rate_hz
        self.u_prestream = equilibrium(self.traj, self.belief, np.zeros(3), np.zeros(3), 0.0)[1]
        self.setpoints_sent = 0
        self.gaps = 0
        self.failsafe: str | None = None
        self.finished: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.progress = console.Progress(m.sim.duration_s, quiet)
        self._last_loop_wall: float | None = None
        self._tension_warned = False
        staleness = m.link.telemetry_timeout_s
        self.stale_after_s = max(staleness, m.autopilot.lockstep_timeout_s) if lockstep else staleness

    # ---- telemetry --------------------------------------------------------------------------------------------
    def on_message(self, msg: mavlink.MAVLink_message) -> None:
        """Every message of either link: state, cable, heartbeat and status events."""
        event = self.decoder.decode(msg)
        now = time.monotonic()
        if isinstance(event, link.Odometry):
            sample = _Sample(event.state.position_m, event.state.velocity_m_s, event.time_boot_ms, now)
            if event.body == "vehicle":
                self.tm.vehicle = sample
            else:
                self.tm.load = sample
            self._maybe_control(now)
        elif isinstance(event, link.Cable):
            self.tm.tension_n = event.tension_n
        elif isinstance(event, link.Heartbeat) and (event.system, event.component) == (
                self.m.link.target_system, self.m.link.target_component):
            self._on_heartbeat(event)
        elif isinstance(event, link.StatusText):
            self.log.event(self.now_t(), "warning" if event.severity <= mavlink.MAV_SEVERITY_WARNING else "info",
                           f"autopilot: {event.text}")

    def _on_heartbeat(self, hb: link.Heartbeat) -> None:
        if hb.armed != self.tm.armed:
            self.log.event(self.now_t(), "info", "armed" if hb.armed else "disarmed")
        if hb.px4_mode != self.tm.mode:
            self.log.event(self.now_t(), "info", f"mode {px4_mode_name(hb.px4_mode)}")
        self.tm.armed, self.tm.mode = hb.armed, hb.px4_mode
        flying = self.t0_ms is not None and not self.finished.done()
        if flying and (hb.px4_mode != PX4_OFFBOARD or not hb.armed):
            self.abort(f"the autopilot left OFFBOARD (now {px4_mode_name(hb.px4_mode)}, "
                       f"{'armed' if hb.armed else 'disarmed'})")

    def now_t(self) -> float | None:
        """Flight time of the latest vehicle state (None before t = 0), for events."""
        if self.t0_ms is None or self.tm.vehicle is None:
            return None
        return max(0.0, (self.tm.vehicle.stamp_ms - self.t0_ms) * 1e-3)

    # ---- the control loop --------------------------------------------------------------------------------------
    def _maybe_control(self, now: float) -> None:
        v, ld = self.tm.vehicle, self.tm.load
        if v is None or ld is None or v.stamp_ms <= self.last_stamp_ms:
            return
        if self.load_link is None and ld.stamp_ms < v.stamp_ms:
            return  # one link, one clock: wait for the load's state of this stamp
        if self.last_stamp_ms >= 0:
            interval = (v.stamp_ms - self.last_stamp_ms) * 1e-3
            if interval > self.m.link.telemetry_timeout_s:
                self.gaps += 1
            self.dt_s = interval
        self.last_stamp_ms = v.stamp_ms
        self.tm.last_fresh_wall_s = now
        if self.finished.done():
            return
        if self.offboard_acked and self.t0_ms is None:
            self.t0_ms = v.stamp_ms
        if self.t0_ms is None or v.stamp_ms < self.t0_ms:
            self._send_force(self.u_prestream, v.stamp_ms)
            return
        self._control(v, ld, now)

    def _control(self, v: _Sample, ld: _Sample, now: float) -> None:
        t = (v.stamp_ms - self.t0_ms) * 1e-3
        z = np.concatenate([ld.position_m, v.position_m, ld.velocity_m_s, v.velocity_m_s])
        reason = domain_reason(self.ctrl, np.concatenate([z, self.xi]))
        if reason is not None:
            self.abort(f"t = {t:.3f} s: {reason}")
            return
        jet = self.traj.jet(t, 4)
        xi = self.xi
        u, self.xi = self.ctrl.step(z, xi, jet, self.dt_s)
        sent = self._send_force(u, v.stamp_ms)
        period = None if self._last_loop_wall is None else now - self._last_loop_wall
        self._last_loop_wall = now
        predicted = self._predicted_tension(z, u, xi)
        self.log.record(LogSample(
            t=t, z=z, p_star=jet, u_enu=u, xi=xi, setpoint_ned=sent[0], thrust_body_frd=sent[1],
            d_true=self.d_true, D_true=self.D_true,
            tension_true=self.tm.tension_n if self.sitl else None,
            slack_true=(self.tm.tension_n <= 0) if self.sitl and self.tm.tension_n is not None else None,
            tension_predicted=predicted,
            v6=None if self.d_true is None else self.ctrl.lyapunov(z, xi, jet, self.d_true, self.D_true),
            link=LinkHealth(rx=self.link.stats.rx, tx=self.link.stats.tx, setpoints_sent=self.setpoints_sent,
                            telemetry_gaps=self.gaps, drops=self.link.stats.drops,
                            telemetry_age_s=now - v.wall_s, loop_period_s=period, failsafe=None)))
        error = float(np.linalg.norm(z[0:3] - jet[0]))
        self.progress.update(t, error, tension=self.tm.tension_n if self.sitl else predicted,
                             rx=float(self.link.stats.rx))
        if t >= self.m.sim.duration_s - 1e-9:
            self.finish()

    def _predicted_tension(self, z: np.ndarray, u: np.ndarray, xi: np.ndarray) -> float:
        """(5) with the controller's belief and the winds its estimates d_T, D_T stand for (inverting (11))."""
        M, m = self.belief.M, self.belief.m
        w_hat = m * xi[0:3]
        W_hat = M * ((M + m) / M * xi[3:6] + xi[0:3])
        predicted = float(tension(self.belief, z, u, w_hat, W_hat))
        if predicted < self.m.link.tension_warn_n and not self._tension_warned:
            self._tension_warned = True
            self.log.event(self.now_t(), "warning", f"predicted cable tension {predicted:.3f} N below "
                                                     f"link.tension_warn_n = {self.m.link.tension_warn_n} N")
        return predicted

    def _send_force(self, u: np.ndarray, stamp_ms: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Send the force as the mission's output mode; returns (what went on the wire in NED, thrust_body)."""
        m = self.m
        msg = link.setpoint(m.vehicle.output, u, m.vehicle, m.autopilot.accel_mass_kg, stamp_ms,
                            m.link.target_system, m.link.target_component)
        self.link.send(msg)
        self.setpoints_sent += 1
        if m.vehicle.output == "thrust_body":
            return enu_to_ned(u), np.asarray(msg.thrust_body, dtype=float)
        return np.array([msg.afx, msg.afy, msg.afz]), None

    def abort(self, reason: str) -> None:
        """A failsafe: stop the law (nothing more is sent) and let the flight's coroutine command HOLD."""
        if self.failsafe is None and not self.finished.done():
            self.failsafe = reason
            self.log.event(self.now_t(), "error", FAILSAFE_PREFIX + reason)
            self.finished.set_result(None)

    def finish(self) -> None:
        if not self.finished.done():
            self.finished.set_result(None)

    async def watchdog(self) -> None:
        """Judge staleness on the wall clock while flying: no fresh state for too long is a failsafe."""
        while not self.finished.done():
            await asyncio.sleep(min(0.02, self.stale_after_s / 4))
            if self.t0_ms is not None and time.monotonic() - self.tm.last_fresh_wall_s > self.stale_after_s:
                self.abort(f"no fresh vehicle or load state for {self.stale_after_s:g} s")

    # ---- the sequence ------------------------------------------------------------------------------------------
    async def command(self, what: str, command: int, *params: float) -> link.CommandAck:
        m = self.m
        try:
            ack = await self.link.command_long(m.link.target_system, m.link.target_component, command, *params)
        except link.CommandTimeout:
            raise FlightError(f"{what}: no COMMAND_ACK from the autopilot", 1) from None
        self.log.event(self.now_t(), "info" if ack.accepted else "error",
                       f"{what}: {result_name(ack.result)}")
        return ack

    async def run(self) -> None:
        """Fly the whole sequence; raises FlightError for a step that failed."""
        m = self.m
        await self._wait(lambda: self.tm.mode is not None, m.link.connect_timeout_s,
                         f"no HEARTBEAT from system {m.link.target_system} component {m.link.target_component}")
        await self._request_rates()
        await self._wait(lambda: self.tm.vehicle is not None and self.tm.load is not None, m.link.connect_timeout_s,
                         f"no vehicle and load state (load: system {m.link.load_system} component "
                         f"{m.link.load_component})")
        await asyncio.sleep(PRESTREAM_S)  # the setpoint stream (>= 2 Hz) must flow before arming and OFFBOARD
        ack = await self.command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if not ack.accepted:
            raise FlightError(f"arming refused ({result_name(ack.result)})", 1)
        ack = await self.command("OFFBOARD", mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                 link.PX4_MAIN_OFFBOARD, 0)
        if not ack.accepted:
            await self.command("disarm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            raise FlightError(f"OFFBOARD refused ({result_name(ack.result)})", 1)
        if ack.result_param2 > 0:
            self.t0_ms = ack.result_param2
        self.offboard_acked = True
        self.log.event(0.0, "info", "OFFBOARD acknowledged: t = 0")
        watchdog = asyncio.create_task(self.watchdog())
        try:
            await self.finished
        finally:
            watchdog.cancel()
            self.progress.done()
        await self._end()

    async def _end(self) -> None:
        """Hand the vehicle back: HOLD; in the SITL then disarm; on a real autopilot LAND and disarm when down.
        A step that fails here is logged and reported, but does not hide why the flight ended."""
        try:
            await self._hand_back()
        except FlightError as exc:
            self.log.event(self.now_t(), "error", exc.reason)
            print(f"warning: {exc.reason}", file=sys.stderr)

    async def _hand_back(self) -> None:
        hold = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, link.PX4_MAIN_AUTO, link.PX4_SUB_AUTO_LOITER)
        if self.sitl or self.failsafe:
            await self.command("HOLD", mavlink.MAV_CMD_DO_SET_MODE, *hold)
        if not self.sitl:
            if self.failsafe:
                return  # a real vehicle in trouble holds; the pilot takes over
            land = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, link.PX4_MAIN_AUTO, link.PX4_SUB_AUTO_LAND)
            await self.command("LAND", mavlink.MAV_CMD_DO_SET_MODE, *land)
            await self._wait(lambda: not self.tm.armed, LAND_TIMEOUT_S, "the vehicle did not land and disarm")
            return
        await self.command("disarm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, link.FORCE_DISARM_MAGIC)

    def send_hold(self) -> None:
        """HOLD, once and without waiting for the acknowledgement (on the way out)."""
        self.link.send(mavlink.MAVLink_command_long_message(
            self.m.link.target_system, self.m.link.target_component, mavlink.MAV_CMD_DO_SET_MODE, 0,
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, link.PX4_MAIN_AUTO, link.PX4_SUB_AUTO_LOITER, 0, 0, 0, 0))

    async def _request_rates(self) -> None:
        m = self.m
        interval_us = 1e6 / m.link.rate_hz
        targets = [(m.link.target_component, msg_id) for msg_id in STATE_MESSAGES]
        targets += [(m.link.load_component, msg_id) for msg_id in LOAD_MESSAGES]
        for component, msg_id in targets:
            system = m.link.load_system if component == m.link.load_component else m.link.target_system
            channel = self.load_link if (self.load_link and component == m.link.load_component) else self.link
            try:
                ack = await channel.command_long(system, component, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id,
                                                 interval_us)
                if not ack.accepted:
                    self.log.event(None, "warning", f"message {msg_id} at {m.link.rate_hz:g} Hz: "
                                                    f"{result_name(ack.result)}")
            except link.CommandTimeout:
                self.log.event(None, "warning", f"no answer to SET_MESSAGE_INTERVAL of message {msg_id}")

    async def _wait(self, ready: Any, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not ready():
            if time.monotonic() > deadline:
                raise FlightError(f"{what} within {timeout_s:g} s", 1)
            await asyncio.sleep(0.01)

    async def heartbeat(self) -> None:
        """The companion computer's HEARTBEAT at 1 Hz on every link."""
        while True:
            for channel in filter(None, (self.link, self.load_link)):
                channel.send(link.heartbeat_onboard())
            await asyncio.sleep(1.0)


def px4_mode_name(mode: tuple[int, int] | None) -> str:
    names = {PX4_OFFBOARD: "OFFBOARD", (link.PX4_MAIN_AUTO, link.PX4_SUB_AUTO_LOITER): "HOLD",
             (link.PX4_MAIN_AUTO, link.PX4_SUB_AUTO_LAND): "LAND"}
    return "unknown" if mode is None else names.get(mode, f"{mode[0]}/{mode[1]}")


def result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name.removeprefix("MAV_RESULT_").lower() if entry else str(result)


async def fly(m: mission_mod.Mission, url: str, *, load_url: str | None = None, log_path: Path,
              lockstep: bool = False, sitl: bool = False, quiet: bool = False,
              opened: link.Link | None = None) -> FlightResult:
    """Fly a validated mission against the autopilot at url; always writes the log and the metrics, and the
    raw MAVLink stream beside the log as a .tlog."""
    vehicle_link = opened or await link.Link.open(url, m.link.system_id, m.link.component_id)
    load_link = await link.Link.open(load_url, m.link.system_id, m.link.component_id) if load_url else None
    path = path_points(trajectory_from_mission(m.trajectory), m.sim.duration_s)
    log = FlightLog.open(log_path, m.table, output=m.vehicle.output, desired_path_m=path)
    tlog = link.Tlog(log_path.with_suffix(".tlog"))
    for channel in filter(None, (vehicle_link, load_link)):
        channel.recorder = tlog.write
    exit_code, failsafe = 0, None
    try:
        flight = Flight(m, vehicle_link, load_link, log, lockstep=lockstep, sitl=sitl, quiet=quiet)
        unsubscribe = [c.subscribe(flight.on_message) for c in filter(None, (vehicle_link, load_link))]
        beat = asyncio.create_task(flight.heartbeat())
        try:
            await flight.run()
            failsafe = flight.failsafe
            exit_code = 3 if failsafe else 0
        except asyncio.CancelledError:  # Ctrl-C: the log is closed below; ask the vehicle to hold
            log.event(flight.now_t(), "error", "interrupted: HOLD sent")
            flight.send_hold()
            raise
        except FlightError as exc:
            failsafe, exit_code = exc.reason, exc.exit_code
            log.event(flight.now_t(), "error", exc.reason)
        finally:
            beat.cancel()
            for undo in unsubscribe:
                undo()
        metrics = _metrics(log, failsafe)
        log.write_metrics(metrics)
    finally:
        log.close()
        tlog.close()
        for channel in filter(None, (vehicle_link, load_link)):
            channel.close()
    return FlightResult(metrics, failsafe, exit_code, log_path)


def _metrics(log: FlightLog, failsafe: str | None) -> dict[str, Any]:
    try:
        metrics = compute_metrics(log.flight_samples(), wall_s=log.wall_s)
    except (LogError, MetricsError):  # no record at t >= 0: nothing flew
        metrics = {"duration_s": 0.0}
    metrics["failsafe"] = metrics.get("failsafe") or failsafe
    for key in ("setpoints_sent", "setpoint_rate_hz", "loop_period_p99_ms", "telemetry_gaps"):
        metrics.setdefault(key, None)
    return metrics
