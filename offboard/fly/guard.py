"""What stands between the law and the wire, both ways: every setpoint is checked before it is sent, every state
before the law sees it, and the flight is kept inside an envelope. Each check names why it failed; the app makes
that reason a failsafe (the law stops, HOLD is commanded, exit 3).

* :class:`SetpointGuard` (the wire): a setpoint whose force is not finite, that exceeds the vehicle's limits, or
  that holds a number MAVLink's float32 cannot carry is never sent. The limits, per output mode
  (:mod:`offboard.kernel.mavlink.setpoints`): ``thrust_body``, every component of the force in body FRD within
  ``vehicle.max_thrust_n`` (|thrust_body| <= 1 per axis, so nothing is clipped on the wire); ``acceleration``,
  ||a_sp|| <= ``vehicle.max_acceleration_m_s2`` and the thrust a_sp - g within ``vehicle.max_tilt_deg`` of the
  vertical; ``attitude``, the collective thrust within the largest one its message is normalised by, and the
  thrust axis of the attitude sent within ``vehicle.max_tilt_deg`` of the vertical; ``rates``, the body rates
  finite and within the autopilot's MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX and the collective thrust
  within 0..F_max.
* :class:`TelemetryCheck` (the law's input): each body's stream sample by sample. A position or velocity that is
  not finite; a stamp more than max(``link.max_stamp_jump_s``, the staleness limit) after the previous one; a
  velocity that changed by more than ``link.max_accel_m_s2`` dt + ``link.jump_tolerance_m_s`` or a position that
  moved by more than max(|V|) dt + ``link.jump_tolerance_m`` in the dt between two stamps (dt = 0, a stamp
  repeated: the same content within the tolerances, as the vehicle's LOCAL_POSITION_NED and ODOMETRY of one
  sample, or a re-sent sample); and, in flight, |P - p| off the cable length l = ``load.cable_length_m`` (the
  plant's, not the controller's belief) by more than ``link.cable_tolerance_m``. A sample older than the
  latest of its body (reordered on the way) is dropped, not judged. The decoder refuses a quaternion that is
  not a rotation (:func:`offboard.kernel.mavlink.telemetry.quaternion_fault`).
* :class:`Envelope` (in flight, from t = 0): the load's error ||p - p_*(t)|| within ``link.max_error_m``, the
  vehicle's speed ||V|| within ``link.max_speed_m_s``, and the cable slack for at most ``link.max_slack_s`` in
  all. Slack is the measured tension <= 0 where the link carries WINCH_STATUS (the SITL's truth, or a load cell;
  one stamped within the staleness limit of the load's state), else the predicted tension (5) <= 0; each slack
  sample counts for the interval that follows it, as the ``slack_s`` metric counts it, so that no flight whose
  metrics exceed the envelope ends with exit 0.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from offboard.kernel import attitude_loop
from offboard.kernel.frames import Array
from offboard.kernel.mavlink import setpoints
from offboard.kernel.mavlink.codec import FAST_TYPES, Fields
from offboard.kernel.mavlink.setpoints import (AccelerationOutput, AttitudeOutput, Demand, OutputMode, RatesOutput,
                                              Sent, ThrustBodyOutput)
from offboard.kernel.mission import LinkConfig, Mission

FLOAT32_MAX = 3.4028234663852886e38
THRUST_BODY_TOLERANCE = 1e-9   # rounding of the FRD rotation, not a margin


def _finite(values: Sequence[float] | Array) -> bool:
    """Every entry finite (plain math over a short vector: an array check costs more than the loop; a finite sum
    answers at once)."""
    return math.isfinite(sum(values)) or all(map(math.isfinite, values))


def _fmt(values: Sequence[float] | Array) -> str:
    return "[" + ", ".join(f"{float(x):.4g}" for x in np.ravel(values)) + "]"


class SetpointGuard:
    """``setpoint(demand, time_boot_ms, target)``: the mission's output mode's setpoint of the law's demand, or why
    it must not be sent; ``refusal(force_enu_n, msg, sent)``: why a built setpoint must not be sent, or None. One
    place for every output mode; a mode it knows no limits of is refused when the guard is made."""

    def __init__(self, m: Mission, output: OutputMode) -> None:
        self.m, self.output = m, output
        if not isinstance(output, (ThrustBodyOutput, AccelerationOutput, AttitudeOutput, RatesOutput)):
            raise TypeError(f"the setpoint guard knows no limits of the output mode {output.name!r}")

    def setpoint(self, demand: Demand, time_boot_ms: int,
                 target: tuple[int, int]) -> tuple[mavlink.MAVLink_message | Fields, Sent] | str:
        """The output mode's setpoint of demand, or why it must not be sent (a demand that is not finite is refused
        before any message is built of it). ``thrust_body``'s is the payload's values (:class:`Fields`, the same
        bytes), checked on its floats: the step's setpoint without a message object."""
        checked = None
        for what, value in (("force", demand.command_enu_n), ("force", demand.force_enu_n),
                            ("force rate", demand.rate_enu_n_s)):
            if value is not checked and not _finite(value.tolist()):  # the command is often the force itself
                return f"the law's {what} {_fmt(value)} is not finite"
            checked = value
        if isinstance(self.output, ThrustBodyOutput):
            fields, sent, unclipped = self.output.fields(demand, time_boot_ms, target)
            return (self._thrust_body(demand.command_enu_n, unclipped) or _unrepresentable_values(fields)
                    or (fields, sent))
        if isinstance(self.output, RatesOutput):
            rates, thrust = self.output.parts(demand)
            if reason := self._rates(rates, thrust, self.output.max_collective_thrust_n):
                return reason
        msg, sent = self.output.setpoint(demand, time_boot_ms, target)
        return self.refusal(demand.command_enu_n, msg, sent) or (msg, sent)

    def refusal(self, force_enu_n: Array, msg: mavlink.MAVLink_message, sent: Sent) -> str | None:
        force = np.asarray(force_enu_n, dtype=float)
        if not _finite(force):
            return f"the law's force {_fmt(force)} N is not finite"
        if isinstance(self.output, RatesOutput):
            reason = None   # the rates and the thrust are checked before the message is built (setpoint)
        elif isinstance(self.output, AttitudeOutput):
            reason = self._attitude(force, self.output.max_collective_thrust_n, np.asarray(msg.q, dtype=float))
        else:
            reason = (self._thrust_body(force) if isinstance(self.output, ThrustBodyOutput)
                      else self._acceleration(np.asarray(sent.setpoint_ned, dtype=float)))
        return reason or _unrepresentable(msg)

    def _thrust_body(self, force: Array, thrust_body: Array | None = None) -> str | None:
        """thrust_body output: every component of the force in body FRD within vehicle.max_thrust_n, judged on the
        thrust_body before the clip (``thrust_body``: already computed of force)."""
        v = self.m.vehicle
        if thrust_body is None:
            _, thrust_body = setpoints.force_to_thrust_body(force, v.yaw_deg, v.max_thrust_n)
        if max(map(abs, thrust_body.tolist())) > 1.0 + THRUST_BODY_TOLERANCE:
            return (f"thrust_body {_fmt(thrust_body)} beyond [-1, 1]: the force {_fmt(force)} N exceeds "
                    f"vehicle.max_thrust_n = {list(v.max_thrust_n)} N per body axis")
        return None

    def _attitude(self, force_enu: Array, max_collective_n: float, q_sent: Array) -> str | None:
        """attitude output: the collective thrust ||F|| (the commanded force's size, which the message carries)
        within the believed largest one (normalised <= 1, so nothing is clipped on the wire) and the thrust axis
        of the attitude sent within ``vehicle.max_tilt_deg`` of the vertical."""
        size = float(np.linalg.norm(force_enu))
        if size > max_collective_n * (1.0 + THRUST_BODY_TOLERANCE):
            return (f"collective thrust {size:.4g} N above the largest, {max_collective_n:.4g} N "
                    f"((M + m) g / controller.model.hover_thrust)")
        norm = float(np.linalg.norm(q_sent))
        if not math.isfinite(norm) or norm < 0.5:
            return f"the attitude sent {_fmt(q_sent)} is not a rotation"
        tilt = math.degrees(attitude_loop.tilt_rad(q_sent / norm))   # the tilt the law keeps within the limit
        if tilt > self.m.vehicle.max_tilt_deg:
            return f"the attitude sent tilts {tilt:.1f} deg from the vertical, above vehicle.max_tilt_deg = " \
                   f"{self.m.vehicle.max_tilt_deg:g} (force {_fmt(force_enu)} N ENU)"
        return None

    def _rates(self, rates_frd: Array, thrust_n: float, max_collective_n: float) -> str | None:
        """rates output: body rates finite and within the autopilot's MC_*RATE_MAX, the collective thrust finite,
        >= 0 and within the believed largest one (normalised <= 1, so nothing is clipped on the wire)."""
        ap = self.m.autopilot
        if not (np.all(np.isfinite(rates_frd)) and math.isfinite(thrust_n)):
            return f"the body rates {_fmt(rates_frd)} rad/s or the collective thrust {thrust_n:.4g} N are not finite"
        limits = np.radians([ap.mc_rollrate_max, ap.mc_pitchrate_max, ap.mc_yawrate_max])
        if np.any(np.abs(rates_frd) > limits):
            return (f"the body rates {_fmt(rates_frd)} rad/s exceed autopilot.mc_rollrate_max/mc_pitchrate_max/"
                    f"mc_yawrate_max = {_fmt([ap.mc_rollrate_max, ap.mc_pitchrate_max, ap.mc_yawrate_max])} deg/s")
        if thrust_n < 0 or thrust_n > max_collective_n * (1.0 + THRUST_BODY_TOLERANCE):
            return (f"collective thrust {thrust_n:.4g} N outside 0..{max_collective_n:.4g} N "
                    f"((M + m) g / controller.model.hover_thrust)")
        return None

    def _acceleration(self, a_ned: Array) -> str | None:
        v = self.m.vehicle
        if not np.all(np.isfinite(a_ned)):
            return f"acceleration {_fmt(a_ned)} m/s^2 is not finite"
        size = float(np.linalg.norm(a_ned))
        if size > v.max_acceleration_m_s2:
            return (f"||a_sp|| = {size:.4g} m/s^2 above vehicle.max_acceleration_m_s2 = {v.max_acceleration_m_s2:g} "
                    f"(a_sp = {_fmt(a_ned)} NED)")
        tilt = tilt_deg(a_ned)
        if tilt > v.max_tilt_deg:
            return (f"the thrust a_sp - g tilts {tilt:.1f} deg from the vertical, above vehicle.max_tilt_deg = "
                    f"{v.max_tilt_deg:g} (a_sp = {_fmt(a_ned)} NED)")
        return None


def tilt_deg(a_ned: Array) -> float:
    """The angle of the thrust a_sp - g (NED: up is -z) from the vertical, degrees (0 for no thrust)."""
    thrust = np.asarray(a_ned, dtype=float) - setpoints.GRAVITY_NED
    size = float(np.linalg.norm(thrust))
    if size < 1e-9:
        return 0.0
    return math.degrees(math.acos(max(-1.0, min(1.0, -float(thrust[2]) / size))))


def _representable(x: object) -> bool:
    return not isinstance(x, float) or (math.isfinite(x) and abs(x) <= FLOAT32_MAX)


def _unrepresentable_values(fields: Fields) -> str | None:
    """:func:`_unrepresentable` of the message these values are the payload of (named only when one fails)."""
    if math.isfinite(sum(fields.values)) and max(map(abs, fields.values)) <= FLOAT32_MAX:
        return None  # a finite sum: no value is infinite or NaN
    for name, value in FAST_TYPES[fields.msg_type.id].named(fields.values).items():
        if not all(map(_representable, value if isinstance(value, list) else [value])):
            return f"{fields.msg_type.msgname}.{name} = {value} is not a finite float32"
    return None


def _unrepresentable(msg: mavlink.MAVLink_message) -> str | None:
    """A float field that is not finite or beyond float32 (which would be sent as inf, or not packed at all)."""
    for name in msg.get_fieldnames():
        value = getattr(msg, name, None)
        values = value if isinstance(value, (list, tuple)) else [value]
        if any(isinstance(x, float) and not (math.isfinite(x) and abs(x) <= FLOAT32_MAX) for x in values):
            return f"{msg.get_type()}.{name} = {value} is not a finite float32"
    return None


class Verdict(enum.Enum):
    """A sample the law may see (ADMIT), or one older than the latest of its body (OLD: dropped, not judged)."""

    ADMIT = "admit"
    OLD = "old"


class TelemetryCheck:
    """``admit(body, stamp_ms, position, velocity)``: Verdict.ADMIT, Verdict.OLD, or why the sample is implausible;
    ``cable(vehicle_position, load_position)``: why the paired bodies are off the cable length, or None. ENU
    3-vectors, plain floats (math on them: no array per sample)."""

    def __init__(self, cfg: LinkConfig, cable_length_m: float, stale_after_s: float) -> None:
        self.cfg, self.cable_length_m = cfg, cable_length_m
        self.max_jump_ms = 1e3 * max(cfg.max_stamp_jump_s, stale_after_s)
        self._last: dict[str, tuple[int, Sequence[float], Sequence[float]]] = {}

    def admit(self, body: str, stamp_ms: int, P: Sequence[float], V: Sequence[float]) -> Verdict | str:
        if not (_finite(P) and _finite(V)):
            return f"{body} state not finite (position {_fmt(P)} m, velocity {_fmt(V)} m/s)"
        last = self._last.get(body)
        if last is None:
            self._last[body] = (stamp_ms, P, V)
            return Verdict.ADMIT
        last_ms, P0, V0 = last
        if stamp_ms < last_ms:
            return Verdict.OLD
        if stamp_ms - last_ms > self.max_jump_ms:
            return (f"{body} stamp jumped {1e-3 * (stamp_ms - last_ms):.3f} s ahead (from {last_ms} ms to "
                    f"{stamp_ms} ms), beyond {1e-3 * self.max_jump_ms:g} s (link.max_stamp_jump_s)")
        cfg, dt = self.cfg, 1e-3 * (stamp_ms - last_ms)
        dv, dp = math.dist(V, V0), math.dist(P, P0)
        dv_max = cfg.max_accel_m_s2 * dt + cfg.jump_tolerance_m_s
        dp_max = max(math.hypot(*V0), math.hypot(*V)) * dt + cfg.jump_tolerance_m
        if dv > dv_max or dp > dp_max:
            return self._jump(body, stamp_ms, last_ms, dt, dv, dv_max, dp, dp_max)
        self._last[body] = (stamp_ms, P, V)
        return Verdict.ADMIT

    @staticmethod
    def _jump(body: str, stamp_ms: int, last_ms: int, dt: float, dv: float, dv_max: float, dp: float,
              dp_max: float) -> str:
        """Why a velocity or position moved beyond what the vehicle can do in dt."""
        when = (f"stamp {stamp_ms} ms repeated with other content:" if dt == 0
                else f"in {1e3 * dt:.0f} ms (stamps {last_ms} to {stamp_ms} ms):")
        if dv > dv_max:
            return (f"{body} velocity changed by {dv:.4g} m/s {when} at most {dv_max:.4g} m/s "
                    f"(link.max_accel_m_s2, link.jump_tolerance_m_s)")
        return (f"{body} position moved by {dp:.4g} m {when} at most {dp_max:.4g} m "
                f"(|V| dt + link.jump_tolerance_m)")

    def cable(self, vehicle_position: Sequence[float], load_position: Sequence[float]) -> str | None:
        """|P - p| against l (the cable of (2)), beyond link.cable_tolerance_m."""
        distance = math.dist(vehicle_position, load_position)
        if abs(distance - self.cable_length_m) > self.cfg.cable_tolerance_m:
            return (f"|P - p| = {distance:.4g} m is off the cable length l = {self.cable_length_m:g} m by more than "
                    f"link.cable_tolerance_m = {self.cfg.cable_tolerance_m:g} m")
        return None


class Envelope:
    """``left(dt_s, error_m, speed_m_s, tension_n, measured)``: why this sample of the flight is outside the
    envelope, or None; dt_s is the interval since the previous sample (the first: 0)."""

    def __init__(self, cfg: LinkConfig) -> None:
        self.cfg = cfg
        self.slack_s = 0.0
        self._slack = False

    def left(self, dt_s: float, error_m: float, speed_m_s: float, tension_n: float, measured: bool) -> str | None:
        cfg = self.cfg
        if self._slack:
            self.slack_s += dt_s
        self._slack = tension_n <= 0  # NaN: not slack
        if not error_m <= cfg.max_error_m:
            return f"the load's error {error_m:.4g} m is above link.max_error_m = {cfg.max_error_m:g} m"
        if not speed_m_s <= cfg.max_speed_m_s:
            return f"the vehicle's speed {speed_m_s:.4g} m/s is above link.max_speed_m_s = {cfg.max_speed_m_s:g} m/s"
        if self.slack_s > cfg.max_slack_s:
            what = "measured tension (WINCH_STATUS)" if measured else "predicted tension (5)"
            return (f"the cable was slack ({what} <= 0) for {self.slack_s:.3f} s in all, above link.max_slack_s = "
                    f"{cfg.max_slack_s:g} s")
        return None
