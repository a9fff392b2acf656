"""The offboard application: fly a mission over MAVLink on asyncio.

Sequence (each step with a timeout and a message naming what did not happen):
connect -> HEARTBEAT of the autopilot -> telemetry rates (SET_MESSAGE_INTERVAL) -> vehicle and load state ->
setpoint stream (the equilibrium input (7b) at t = 0, for the zero winds the estimates start from) -> arm ->
OFFBOARD -> track -> hold (SITL) or land (a real autopilot) -> disarm.

Time. t = 0 is the OFFBOARD acknowledgement: the autopilot's boot time of that moment, which the bridge
returns in the acknowledgement's result_param2, else the stamp of the first state received after the
acknowledgement. Every later t is the telemetry's own stamp minus that, so lockstep and real time run the
same code, and the wall clock only judges staleness.

The law runs once per state sample (a vehicle and a load state of the same stamp), as one period of
:class:`offboard.control.period.ControlPeriod` (the code ``sim --rate`` runs): u = u_cl(t, z, xi) of (82) held
until the next sample (zero-order hold: nothing is sent in between) and xi integrated over the sample interval
(at t = 0 the nominal period 1/link.rate_hz). Each setpoint carries the stamp of the telemetry it answers
(time_boot_ms), which is what lets a lockstep bridge advance.

A sample that comes again (a lockstep bridge re-sends its telemetry when the answer was lost) is answered again
with the setpoint sent for it; the law does not run twice. Only the autopilot (``link.target_*``) and the load
(``link.load_*``) are listened to: messages from any other system or component are counted and ignored.

Before t = 0 every sample is answered with the equilibrium input (7b). The OFFBOARD acknowledgement is taken
as it arrives, in order with the telemetry (not when the coroutine that sent the command resumes): the bridge
sends it before the telemetry of t = 0, so the sample of t = 0 is always the law's and two lockstep flights of
a mission are identical.

Failsafes (exit 3, the law stopped, HOLD commanded, the log and metrics written):
- no fresh vehicle or load state for ``link.telemetry_timeout_s`` of wall time (in lockstep, where the wall
  clock is not the flight's, for max(telemetry_timeout_s, 3 autopilot.lockstep_timeout_s): well above the
  bridge's run-on, see :func:`offboard.fly.sitl.lockstep_stale_s`);
- the state or an estimate outside the controller's domain;
- the autopilot leaving OFFBOARD, or disarming, by itself;
- a setpoint the guard refuses (not finite, beyond the vehicle's limits): it is never sent;
- implausible telemetry (a quaternion that is no rotation, a jump beyond what the vehicle can do in one sample,
  a stamp far ahead or repeated with other content, |P - p| off the cable length); a state older than the latest
  of its body is dropped instead;
- leaving the envelope in flight: the load's error, the vehicle's speed, the time slack
(all three: :mod:`offboard.fly.guard`). Before arming, a failsafe ends the flight there (exit 3, nothing armed).
Host faults: a log or tlog that cannot be written (a full disk) stops, the flight goes on (before arming: no
flight, exit 1); the reasons are on the terminal, in :attr:`FlightResult.host_faults` and, while it writes, in
the log. Ctrl-C and SIGTERM (see ``offboard.cli.run_flight``) send HOLD and log "interrupted".
A telemetry gap (the ``telemetry_gaps`` metric) is two consecutive state samples of the flight (t >= 0) whose
stamps lie more than ``link.telemetry_timeout_s`` apart: a hole in the autopilot's own record of the flight,
which the log shows and `review` recomputes; staleness on the wall clock is the failsafe above.
A predicted cable tension (5) below ``link.tension_warn_n``, with the winds the estimates imply, is a
warning in the log and on the terminal, not a failsafe.
"""

from __future__ import annotations

import asyncio
import enum
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from offboard import console
from offboard.control.compensation import inner_loop
from offboard.control.controller import Controller
from offboard.control.flatness import equilibrium
from offboard.control.period import ControlPeriod, OutOfDomain, Period
from offboard.fly import guard, link
from offboard.kernel import mission as mission_mod
from offboard.kernel.errors import EXIT_ERROR, EXIT_FAILSAFE, SlungloadError
from offboard.kernel.mavlink import px4, signing, telemetry
from offboard.kernel.mavlink.codec import FAST_TYPES, Fields
from offboard.kernel.mavlink.telemetry import Vector
from offboard.kernel.mavlink.setpoints import Demand, OutputMode, Sent, as_demand, output_mode
from offboard.kernel.model import Params, disturbances, estimated_tension
from offboard.kernel.trajectory import from_mission as trajectory_from_mission
from offboard.kernel.trajectory import path_points
from offboard.log.schema import FAILSAFE_PREFIX, LinkHealth, LogError, LogSample
from offboard.log.writer import FlightLog
from offboard.metrics import MetricsError

PRESTREAM_S = 0.5  # s of the autopilot's clock that the setpoint stream flows before arming
LAND_TIMEOUT_S = 120.0
STATE_MESSAGES = (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION)
LOAD_MESSAGES = (mavlink.MAVLINK_MSG_ID_ODOMETRY, mavlink.MAVLINK_MSG_ID_WINCH_STATUS)
HOLD_PARAMS = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *px4.MODE_HOLD)
# What the terminal shows when the autopilot accepts a step (Flight.command's names); OFFBOARD's is t = 0.
PHASES = {"arm": "armed", "OFFBOARD": "OFFBOARD: t = 0", "HOLD": "HOLD", "LAND": "LAND", "disarm": "disarmed"}
LAND_PARAMS = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *px4.MODE_LAND)


class FlightError(SlungloadError):
    """A step of the flight failed; ``exit_code`` 1 before take-off (nothing flew), 3 for an in-flight failsafe."""

    def __init__(self, reason: str, exit_code: int) -> None:
        super().__init__(reason)
        self.reason, self.exit_code = reason, exit_code


class HandBack(enum.Enum):
    """How a flight gives the vehicle back: HOLD then disarm (the SITL), or LAND and wait for the disarm (a real
    autopilot; after a failsafe a real vehicle only holds, and the pilot takes over)."""

    HOLD_AND_DISARM = "hold_and_disarm"
    LAND = "land"


@dataclass(frozen=True)
class GroundTruth:
    """What is known of the simulated world during a SITL flight: the true disturbances (d, D) of (11) where the
    winds are constant (else None), and the true cable tension, which the bridge reports in WINCH_STATUS."""

    d: np.ndarray | None
    D: np.ndarray | None

    @classmethod
    def of_sitl(cls, m: mission_mod.Mission) -> GroundTruth:
        """The truth of the bridge flying mission m."""
        if m.wind.model != "constant":
            return cls(None, None)
        d, D = disturbances(mission_mod.plant_params(m), m.wind.load_force_n, m.wind.vehicle_force_n)
        return cls(d, D)


@dataclass(frozen=True)
class FlightResult:
    """What a flight produced: the contract's metrics, the failsafe reason (None: none), the exit code."""

    metrics: dict[str, Any]
    failsafe: str | None
    exit_code: int
    log_path: Path
    host_faults: tuple[str, ...] = ()   # log files that stopped in flight (a full disk), and why


@dataclass(slots=True)
class _Sample:
    """The latest state of one body: ENU position and velocity (floats), its stamp (ms) and the wall time it
    arrived."""

    position: Vector
    velocity: Vector
    stamp_ms: int
    wall_s: float


@dataclass
class _Telemetry:
    vehicle: _Sample | None = None
    load: _Sample | None = None
    tension_n: float | None = None
    tension_stamp_ms: int | None = None
    armed: bool = False
    mode: tuple[int, int] | None = None
    last_fresh_wall_s: float = field(default_factory=time.monotonic)
    attitude: tuple[float, ...] | None = None   # the vehicle's latest attitude (FRD -> NED), for step 7 (inner loop)
    rates: Vector | None = None                 # its body rates (FRD, rad/s), for the rates output's law


class Flight:
    """One mission flown over a link (and optionally a second link for the load's state).

    ``stale_after_s``: wall time without a fresh state before the failsafe (default ``link.telemetry_timeout_s``);
    ``truth``: what is known of the simulated world (None on a real vehicle); ``hand_back``: how the flight ends.
    """

    def __init__(self, m: mission_mod.Mission, vehicle_link: link.Link, load_link: link.Link | None,
                 log: FlightLog, *, hand_back: HandBack, truth: GroundTruth | None = None,
                 stale_after_s: float | None = None, quiet: bool = False) -> None:
        self.m, self.link, self.load_link, self.log = m, vehicle_link, load_link, log
        self.hand_back, self.truth = hand_back, truth
        self.traj = trajectory_from_mission(m.trajectory)
        self.ctrl = Controller.from_mission(m)
        if truth is not None and truth.d is not None:
            self.ctrl.prepare_lyapunov()  # V_6 is logged every period: built before the flight, not at t = 0
        self.control = ControlPeriod(self.ctrl, self.traj,
                                     inner_loop=inner_loop(m, self.ctrl.gains, self.ctrl.compiled))
        self.output: OutputMode = output_mode(m)
        self.belief: Params = mission_mod.belief_params(m)
        self.decoder = telemetry.Decoder(m.link.target_system, m.link.target_component, m.link.load_system,
                                         m.link.load_component)
        self.tm = _Telemetry()
        self.t0_ms: int | None = None
        self.offboard_requested = False          # OFFBOARD commanded, not yet acknowledged
        self.started = False                     # OFFBOARD acknowledged
        self.last_stamp_ms = -1
        self.last_flight_stamp_ms: int | None = None
        self.prestream_from_ms: int | None = None  # the stamp of the first sample the stream answered
        self.dt_s = 1.0 / m.link.rate_hz
        self.u_prestream = equilibrium(self.traj, self.belief, np.zeros(3), np.zeros(3), 0.0)[1]
        self.setpoints_sent = 0
        self.gaps = 0
        self.failsafe: str | None = None
        self.finished: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.progress = console.Progress(m.sim.duration_s, quiet)
        self._last_loop_wall: float | None = None
        self._tension_warned = False
        self.stale_after_s = m.link.telemetry_timeout_s if stale_after_s is None else stale_after_s
        self.guard = guard.SetpointGuard(m, self.output)
        self.plausible = guard.TelemetryCheck(m.link, m.load.cable_length_m, self.stale_after_s)
        self.envelope = guard.Envelope(m.link)
        self.host_faults: list[str] = []         # the log or the tlog stopped (a full disk): the flight goes on
        # The sources obeyed and the body of each (the vehicle's ids win, as telemetry.Decoder.body_of judges).
        self.bodies = {(m.link.load_system, m.link.load_component): "load",
                       (m.link.target_system, m.link.target_component): "vehicle"}
        self.foreign = 0                         # messages from other systems or components: ignored
        self.heard = 0                           # messages received at all, from anyone
        self.last_setpoint: mavlink.MAVLink_message | Fields | None = None
        self.repeats = 0                         # setpoints sent again for a sample the autopilot sent again
        # The telemetry of every step, handed over by the link as the payloads' values (link.Link.subscribe).
        self.telemetry: dict[int, link.FieldsCallback] = {
            mavlink.MAVLINK_MSG_ID_ODOMETRY: self._on_odometry,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._on_local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._on_attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_WINCH_STATUS: self._on_winch_status,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._on_unused,
            mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: self._on_unused}

    # ---- telemetry --------------------------------------------------------------------------------------------
    def on_message(self, msg: mavlink.MAVLink_message) -> None:
        """Every message of either link: state, cable, heartbeat and status events, from the autopilot and the load
        only (``link.target_*``, ``link.load_*``); anything else is counted and ignored. The state and cable
        messages go to :attr:`telemetry` (the link hands those over as values, without a message object)."""
        if (handler := self.telemetry.get(msg.get_msgId())) is not None:
            handler(FAST_TYPES[msg.get_msgId()].fields_of(msg), msg.get_srcSystem(), msg.get_srcComponent())
            return
        self.heard += 1
        if (msg.get_srcSystem(), msg.get_srcComponent()) not in self.bodies:
            self.foreign += 1
            return
        event = self.decoder.decode(msg)
        if isinstance(event, telemetry.Heartbeat) and (event.system, event.component) == (
                self.m.link.target_system, self.m.link.target_component):
            self._on_heartbeat(event)
        elif isinstance(event, telemetry.CommandAck) and self._is_offboard_ack(event):
            self.on_offboard_ack(event.result_param2 if event.result_param2 > 0 else None)
        elif isinstance(event, telemetry.StatusText):
            self.log.event(self.now_t(), "warning" if event.severity <= mavlink.MAV_SEVERITY_WARNING else "info",
                           f"autopilot: {event.text}")

    def _body(self, system: int, component: int) -> str | None:
        """The body a message comes from, counted as heard; None (counted as foreign) for any other sender."""
        self.heard += 1
        body = self.bodies.get((system, component))
        if body is None:
            self.foreign += 1
        return body

    def _on_odometry(self, values: tuple[Any, ...], system: int, component: int) -> None:
        if (body := self._body(system, component)) is not None:
            self._on_state_values(body, telemetry.odometry_values(body, values))

    def _on_local_position(self, values: tuple[Any, ...], system: int, component: int) -> None:
        if self._body(system, component) == "vehicle":
            self._on_state_values("vehicle", telemetry.local_position_values(values))

    def _on_attitude_quaternion(self, values: tuple[Any, ...], system: int, component: int) -> None:
        if self._body(system, component) == "vehicle" and (fault := telemetry.attitude_quaternion_fault(values)):
            self.abort(f"implausible telemetry: {fault}")

    def _on_winch_status(self, values: tuple[Any, ...], system: int, component: int) -> None:
        if self._body(system, component) is not None:
            time_s, _, tension_n = telemetry.winch_values(values)
            self.tm.tension_n, self.tm.tension_stamp_ms = tension_n, round(time_s * 1e3)

    def _on_unused(self, values: tuple[Any, ...], system: int, component: int) -> None:
        self._body(system, component)

    def _on_state_values(self, body: str, state: telemetry.StateValues | str) -> None:
        """A body's state (or why it is none): judged (:class:`offboard.fly.guard.TelemetryCheck`), kept, and the
        sample answered once both bodies have one of the same stamp."""
        now = time.monotonic()
        if isinstance(state, str):
            self.abort(f"implausible telemetry: {state}")
            return
        stamp_ms, P, V, q, rates = state
        verdict = self.plausible.admit(body, stamp_ms, P, V)
        if verdict is guard.Verdict.OLD:
            return  # reordered on the way: the newer state is already in
        if isinstance(verdict, str):
            self.abort(f"implausible telemetry: {verdict}")
            return
        if body == "load" and stamp_ms == self.last_stamp_ms and self.load_link is None:
            self._answer_again()
        sample = _Sample(P, V, stamp_ms, now)
        if body == "vehicle":
            self.tm.vehicle = sample
            if q is not None:
                self.tm.attitude, self.tm.rates = q, rates
        else:
            self.tm.load = sample
        self._on_state(now)

    def _on_heartbeat(self, hb: telemetry.Heartbeat) -> None:
        if self.tm.mode is None:
            self.progress.phase(f"HEARTBEAT of system {hb.system} component {hb.component}: "
                                f"{'armed' if hb.armed else 'disarmed'}, mode {px4.mode_name(hb.px4_mode)}")
        if hb.armed != self.tm.armed:
            self.log.event(self.now_t(), "info", "armed" if hb.armed else "disarmed")
        if hb.px4_mode != self.tm.mode:
            self.log.event(self.now_t(), "info", f"mode {px4.mode_name(hb.px4_mode)}")
        self.tm.armed, self.tm.mode = hb.armed, hb.px4_mode
        flying = self.t0_ms is not None and not self.finished.done()
        if flying and (hb.px4_mode != px4.MODE_OFFBOARD or not hb.armed):
            self.abort(f"the autopilot left OFFBOARD (now {px4.mode_name(hb.px4_mode)}, "
                       f"{'armed' if hb.armed else 'disarmed'})")

    def _is_offboard_ack(self, ack: telemetry.CommandAck) -> bool:
        return (self.offboard_requested and ack.accepted and ack.command == mavlink.MAV_CMD_DO_SET_MODE
                and (ack.system, ack.component) == (self.m.link.target_system, self.m.link.target_component))

    def now_t(self) -> float | None:
        """Flight time of the latest vehicle state (None before t = 0), for events."""
        if self.t0_ms is None or self.tm.vehicle is None:
            return None
        return max(0.0, (self.tm.vehicle.stamp_ms - self.t0_ms) * 1e-3)

    # ---- the control loop --------------------------------------------------------------------------------------
    def _on_state(self, now: float) -> None:
        """A new vehicle or load state: answer the sample once both bodies have one of the same stamp."""
        v, ld = self.tm.vehicle, self.tm.load
        if v is None or ld is None or v.stamp_ms <= self.last_stamp_ms:
            return
        if self.load_link is None and ld.stamp_ms < v.stamp_ms:
            return  # one link, one clock: wait for the load's state of this stamp
        self.last_stamp_ms = v.stamp_ms
        self.tm.last_fresh_wall_s = now
        if not self.finished.done():
            self._answer(v, ld, now)

    def _answer(self, v: _Sample, ld: _Sample, now: float) -> None:
        """The setpoint for the paired sample: the equilibrium input before t = 0, the law from t = 0 on."""
        if self.started and self.t0_ms is None:
            self.t0_ms = v.stamp_ms
        if self.t0_ms is None or v.stamp_ms < self.t0_ms:
            if self.prestream_from_ms is None:
                self.prestream_from_ms = v.stamp_ms
            self._send_force(self.u_prestream, v.stamp_ms)
            return
        if self.last_flight_stamp_ms is not None:
            interval = (v.stamp_ms - self.last_flight_stamp_ms) * 1e-3
            if interval > self.m.link.telemetry_timeout_s:
                self.gaps += 1
            self.dt_s = interval
        self.last_flight_stamp_ms = v.stamp_ms
        self._control(v, ld, now)

    def _control(self, v: _Sample, ld: _Sample, now: float) -> None:
        """One period of the law and its setpoint sent; what only the log and the terminal need comes after the
        send (the autopilot waits for the setpoint, not for them)."""
        assert self.t0_ms is not None, "the law runs from t = 0 on (see _answer)"
        t = (v.stamp_ms - self.t0_ms) * 1e-3
        p, P = ld.position, v.position
        z = np.array((*p, *P, *ld.velocity, *v.velocity))
        if cable := self.plausible.cable(P, p):
            self.abort(f"implausible telemetry: t = {t:.3f} s: {cable}")
            return
        inner = self.control.inner_loop is not None
        try:
            period = self.control(t, z, self.dt_s, attitude=_array(self.tm.attitude) if inner else None,
                                  rates=_array(self.tm.rates) if inner else None)
        except OutOfDomain as exc:
            self.abort(str(exc))
            return
        measured = self._measured_tension(ld.stamp_ms)  # WINCH_STATUS comes from the load, on the load's clock
        # (5) with the force delivered: the envelope's slack where no tension is measured, else after the send
        predicted = self._predicted_tension(z, period.delivered, period.xi) if measured is None else None
        error = math.dist(p, period.jet[0].tolist())
        tension = measured if measured is not None else predicted
        assert tension is not None, "measured, or else predicted"
        left = self.envelope.left(self.dt_s, error, math.hypot(*v.velocity), tension, measured is not None)
        sent = None if left else self._send_force(period.demand, v.stamp_ms)  # None: not sent (the flight holds)
        if predicted is None:
            predicted = self._predicted_tension(z, period.delivered, period.xi)
        self._record(t, z, period, sent, predicted, v, now)
        if left:
            self.abort(f"out of the envelope: t = {t:.3f} s: {left}")
        if sent is None:
            return
        true_tension = self.tm.tension_n if self.truth is not None else None
        self.progress.update(t, error, tension=predicted if true_tension is None else true_tension,
                             rx=float(self.link.stats.rx))
        if t >= self.m.sim.duration_s - 1e-9:
            self.finish()

    def _record(self, t: float, z: np.ndarray, period: Period, sent: Sent | None, predicted: float, v: _Sample,
                now: float) -> None:
        """The period's log record (and V_6 of (80) where the true disturbances are known)."""
        loop_period = None if self._last_loop_wall is None else now - self._last_loop_wall
        self._last_loop_wall = now
        truth = self.truth
        true_tension = self.tm.tension_n if truth is not None else None
        d_true: np.ndarray | None = None
        D_true: np.ndarray | None = None
        v6: float | None = None
        if truth is not None and truth.d is not None:  # constant winds: the disturbances are known
            assert truth.D is not None, "GroundTruth knows d and D together (see GroundTruth.of_sitl)"
            d_true, D_true = truth.d, truth.D
            v6 = self.ctrl.lyapunov(z, period.xi, period.jet, truth.d, truth.D)
        self.log.record(LogSample(
            t=t, z=z, p_star=period.jet, u_enu=period.u, xi=period.xi,
            setpoint_ned=None if sent is None else sent.setpoint_ned,
            thrust_body_frd=None if sent is None else sent.thrust_body_frd, d_true=d_true, D_true=D_true,
            tension_true=true_tension,
            slack_true=None if true_tension is None else true_tension <= 0, tension_predicted=predicted, v6=v6,
            link=LinkHealth(rx=self.link.stats.rx, tx=self.link.stats.tx, setpoints_sent=self.setpoints_sent,
                            telemetry_gaps=self.gaps, drops=self.link.stats.drops,
                            telemetry_age_s=now - v.wall_s, loop_period_s=loop_period, failsafe=None)))

    def _measured_tension(self, stamp_ms: int) -> float | None:
        """The cable tension of WINCH_STATUS if one came within the staleness limit of stamp_ms, else None."""
        tm = self.tm
        if tm.tension_n is None or tm.tension_stamp_ms is None:
            return None
        return tm.tension_n if abs(stamp_ms - tm.tension_stamp_ms) <= 1e3 * self.stale_after_s else None

    def _predicted_tension(self, z: np.ndarray, u: np.ndarray, xi: np.ndarray) -> float:
        """(5) with the controller's belief and the winds its estimates d_T, D_T stand for (inverting (11))."""
        # NaN for a force the guard refuses; lists: the same floats, without numpy's scalars
        predicted = estimated_tension(self.belief, z.tolist(), u.tolist(), xi[0:3].tolist(), xi[3:6].tolist())
        if predicted < self.m.link.tension_warn_n and not self._tension_warned:
            self._tension_warned = True
            self.log.event(self.now_t(), "warning", f"predicted cable tension {predicted:.3f} N below "
                                                     f"link.tension_warn_n = {self.m.link.tension_warn_n} N")
        return predicted

    def _send_force(self, u: np.ndarray | Demand, stamp_ms: int) -> Sent | None:
        """Send the force in the mission's output mode; returns what went on the wire. A setpoint the guard refuses
        (not finite, beyond the vehicle's limits: :class:`offboard.fly.guard.SetpointGuard`) is never sent: the
        flight aborts with the reason, and None is returned."""
        demand = as_demand(u)  # a bare force is held and commanded as it is
        built = self.guard.setpoint(demand, stamp_ms, (self.m.link.target_system, self.m.link.target_component))
        if isinstance(built, str):
            self.abort(f"setpoint refused{'' if self.now_t() is None else f' at t = {self.now_t():.3f} s'}: {built}")
            return None
        msg, sent = built
        self.link.send(msg)
        self.last_setpoint = msg
        self.setpoints_sent += 1
        return sent

    def _answer_again(self) -> None:
        """The sample answered last came again (a lockstep bridge re-sends it when the answer was lost): the same
        setpoint again, without running the law twice."""
        if self.last_setpoint is not None and not self.finished.done():
            self.link.send(self.last_setpoint)
            self.repeats += 1

    def on_offboard_ack(self, t0_ms: int | None) -> None:
        """OFFBOARD acknowledged: t = 0 is t0_ms (the bridge's result_param2), else the next sample's stamp."""
        self.offboard_requested, self.started, self.t0_ms = False, True, t0_ms

    def abort(self, reason: str) -> None:
        """A failsafe: stop the law (nothing more is sent) and let the flight's coroutine command HOLD."""
        if self.failsafe is None and not self.finished.done():
            self.failsafe = reason
            self.log.event(self.now_t(), "error", FAILSAFE_PREFIX + reason)
            self.progress.phase(f"failsafe: {reason}")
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
    async def command(self, what: str, command: int, *params: float) -> telemetry.CommandAck:
        m = self.m
        try:
            ack = await self.link.command_long(m.link.target_system, m.link.target_component, command, *params)
        except link.CommandTimeout:
            raise FlightError(f"{what}: no COMMAND_ACK from the autopilot", EXIT_ERROR) from None
        self.log.event(self.now_t(), "info" if ack.accepted else "error", f"{what}: {px4.result_name(ack.result)}")
        if ack.accepted and what in PHASES:
            self.progress.phase(PHASES[what])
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
        self.progress.phase("state received: vehicle and load")
        # The setpoint stream (>= 2 Hz) must flow before arming and OFFBOARD, timed on the autopilot's stamps (an
        # autopilot that steps on each answer, as an in-process one may, need not wait for the wall clock).
        await self._wait(self._prestreamed, m.link.connect_timeout_s, f"{PRESTREAM_S:g} s of the setpoint stream")
        self._clear_for_take_off()
        ack = await self.command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if not ack.accepted:
            raise FlightError(f"arming refused ({px4.result_name(ack.result)})", EXIT_ERROR)
        if self.failsafe:  # armed, but a check failed meanwhile: hand the vehicle back without OFFBOARD
            await self._end()
            return
        self.offboard_requested = True
        ack = await self.command("OFFBOARD", mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                 *px4.MODE_OFFBOARD)
        if not ack.accepted:
            self.offboard_requested = False
            await self.command("disarm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            raise FlightError(f"OFFBOARD refused ({px4.result_name(ack.result)})", EXIT_ERROR)
        self.log.event(0.0, "info", "OFFBOARD acknowledged: t = 0")
        watchdog = asyncio.create_task(self.watchdog())
        try:
            await self.finished
        finally:
            watchdog.cancel()
            self.progress.done()
        await self._end()

    def _clear_for_take_off(self) -> None:
        """Before arming: a failsafe already (an implausible state, a refused setpoint) ends the flight here (exit 3,
        nothing armed), and so does a log that cannot be written (exit 1)."""
        if self.failsafe:
            raise FlightError(self.failsafe, EXIT_FAILSAFE)
        if self.host_faults:
            raise FlightError(f"{self.host_faults[0]}: not taking off", EXIT_ERROR)

    async def _end(self) -> None:
        """Hand the vehicle back (see :class:`HandBack`). A step that fails here is logged and reported, but does
        not hide why the flight ended."""
        try:
            await self._hand_back()
        except FlightError as exc:
            self.log.event(self.now_t(), "error", exc.reason)
            print(f"warning: {exc.reason}", file=sys.stderr)

    async def _hand_back(self) -> None:
        if self.hand_back is HandBack.HOLD_AND_DISARM:
            await self.command("HOLD", mavlink.MAV_CMD_DO_SET_MODE, *HOLD_PARAMS)
            await self.command("disarm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, px4.FORCE_DISARM_MAGIC)
        elif self.failsafe:
            await self.command("HOLD", mavlink.MAV_CMD_DO_SET_MODE, *HOLD_PARAMS)  # the pilot takes over
        else:
            await self.command("LAND", mavlink.MAV_CMD_DO_SET_MODE, *LAND_PARAMS)
            await self._wait(lambda: not self.tm.armed, LAND_TIMEOUT_S, "the vehicle did not land and disarm")

    def send_hold(self) -> None:
        """HOLD, once and without waiting for the acknowledgement (on the way out)."""
        self.link.send(mavlink.MAVLink_command_long_message(
            self.m.link.target_system, self.m.link.target_component, mavlink.MAV_CMD_DO_SET_MODE, 0,
            *HOLD_PARAMS, 0, 0, 0, 0))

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
                                                    f"{px4.result_name(ack.result)}")
            except link.CommandTimeout:
                self.log.event(None, "warning", f"no answer to SET_MESSAGE_INTERVAL of message {msg_id}")

    def _prestreamed(self) -> bool:
        v = self.tm.vehicle
        return (self.prestream_from_ms is not None and v is not None
                and v.stamp_ms - self.prestream_from_ms >= PRESTREAM_S * 1e3)

    async def _wait(self, ready: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not ready():
            if time.monotonic() > deadline:
                raise FlightError(f"{what} within {timeout_s:g} s", EXIT_ERROR)
            await asyncio.sleep(0.01)

    async def heartbeat(self) -> None:
        """The companion computer's HEARTBEAT at 1 Hz on every link."""
        while True:
            for channel in filter(None, (self.link, self.load_link)):
                channel.send(link.heartbeat_onboard())
            await asyncio.sleep(1.0)


def _array(values: Sequence[float] | None) -> np.ndarray | None:
    return None if values is None else np.array(values, dtype=float)


def _signed(channel: link.Link, key: bytes | None) -> link.Link:
    """The channel signing with key, from before its first datagram is read (no await between the open and
    this), so that no unsigned sender can become its peer."""
    if key is not None and not channel.codec.signed:
        channel.enable_signing(key)
    return channel


async def fly(m: mission_mod.Mission, url: str, *, load_url: str | None = None, log_path: Path,
              hand_back: HandBack = HandBack.LAND, truth: GroundTruth | None = None,
              stale_after_s: float | None = None, quiet: bool = False,
              opened: link.Link | None = None, live: Callable[[str, int, bytes], None] | None = None) -> FlightResult:
    """Fly a validated mission against the autopilot at url (or on the link ``opened``); always writes the log
    and the metrics, and the raw MAVLink stream beside the log as a .tlog; ``live(topic, log_time_ns, data)``
    is handed every log message too (:meth:`offboard.log.live.LiveView.publish`). See :class:`Flight` for the rest."""
    key = signing.key_of(m)  # before anything is opened: a bad key file is bad input
    vehicle_link = _signed(opened or await link.Link.open(url, m.link.system_id, m.link.component_id), key)
    load_link = _signed(await link.Link.open(load_url, m.link.system_id, m.link.component_id), key) \
        if load_url else None
    path = path_points(trajectory_from_mission(m.trajectory), m.sim.duration_s)
    log = FlightLog.open(log_path, m.table, output=m.vehicle.output, desired_path_m=path,
                         expected_records=math.ceil(m.sim.duration_s * m.link.rate_hz) + 1)
    log.live = live
    tlog = link.Tlog(log_path.with_suffix(".tlog"))
    host_faults: list[str] = []
    log.on_error = _host_fault(host_faults, log, f"the flight log {log_path}")
    tlog.on_error = _host_fault(host_faults, log, f"the tlog {log_path.with_suffix('.tlog')}")
    for channel in filter(None, (vehicle_link, load_link)):
        channel.recorder = tlog
    exit_code, failsafe = 0, None
    try:
        flight = Flight(m, vehicle_link, load_link, log, hand_back=hand_back, truth=truth,
                        stale_after_s=stale_after_s, quiet=quiet)
        flight.host_faults = host_faults
        flight.progress.phase(f"waiting for HEARTBEAT on {_where(url, vehicle_link)}")
        unsubscribe = [c.subscribe(flight.on_message, flight.telemetry)
                       for c in filter(None, (vehicle_link, load_link))]
        beat = asyncio.create_task(flight.heartbeat())
        try:
            await flight.run()
            failsafe = flight.failsafe
            exit_code = EXIT_FAILSAFE if failsafe else 0
        except asyncio.CancelledError as exc:  # Ctrl-C (or SIGTERM): the log is closed below; ask the vehicle to hold
            by = f" by {exc.args[0]}" if exc.args and isinstance(exc.args[0], str) else ""
            log.event(flight.now_t(), "error", f"interrupted{by}: HOLD sent")
            flight.send_hold()
            raise
        except FlightError as exc:
            failsafe, exit_code = exc.reason, exc.exit_code
            log.event(flight.now_t(), "error", exc.reason)
        finally:
            beat.cancel()
            for undo in unsubscribe:
                undo()
            _report_refusals(log, flight, [c for c in (vehicle_link, load_link) if c is not None])
        metrics = _metrics(log, failsafe)
        log.write_metrics(metrics)
    finally:
        tlog.close()  # first: a failure it reports on closing still reaches the flight log
        log.close()
        for channel in filter(None, (vehicle_link, load_link)):
            channel.close()
    if flight.tm.mode is None and not flight.heard:  # nothing came back: no log of a flight that never was
        for written in (log_path, log_path.with_suffix(".tlog")):
            written.unlink(missing_ok=True)
    return FlightResult(metrics, failsafe, exit_code, log_path, tuple(host_faults))


def _where(url: str, channel: link.Link) -> str:
    """The link as the user knows it: the URL, or (a link opened for us) the local address it listens on."""
    if url:
        return url
    return f"udpin:{channel.local[0]}:{channel.local[1]}" if channel.local else "the link"


def _host_fault(faults: list[str], log: FlightLog, what: str) -> Callable[[str], None]:
    """The report of a log file that stopped (a full disk): kept, on the terminal, and in the flight log if it
    still writes. The flight goes on: the control never waits on the disk."""
    def report(reason: str) -> None:
        text = f"{what} stopped: {reason}"
        faults.append(text)
        print(f"warning: {text}; the flight goes on without it", file=sys.stderr)
        log.event(None, "warning", f"{text}; the flight goes on without it")

    return report


def _report_refusals(log: FlightLog, flight: Flight, channels: list[link.Link]) -> None:
    """What the links refused, in the log; datagrams from strangers and unsigned frames on the terminal too."""
    stats = [c.stats for c in channels]
    alarms = {"datagrams from other addresses": sum(s.strangers for s in stats),
              "frames without a valid signature": sum(s.unauthenticated for s in stats)}
    counts = {**alarms, "messages from other systems or components": flight.foreign}
    refused = ", ".join(f"{n} {what}" for what, n in counts.items() if n)
    if not refused:
        return
    alarm = any(alarms.values())
    log.event(flight.now_t(), "warning" if alarm else "info", f"link: dropped {refused}")
    if alarm:
        print(f"warning: link: dropped {refused}", file=sys.stderr)


def _metrics(log: FlightLog, failsafe: str | None) -> dict[str, Any]:
    try:
        metrics = log.metrics()  # streamed in flight, in constant memory
    except (LogError, MetricsError):  # no record at t >= 0: nothing flew
        metrics = {"duration_s": 0.0}
    metrics["failsafe"] = metrics.get("failsafe") or failsafe
    for key in ("setpoints_sent", "setpoint_rate_hz", "loop_period_p99_ms", "telemetry_gaps"):
        metrics.setdefault(key, None)
    return metrics
