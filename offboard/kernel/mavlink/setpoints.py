"""The controller's force u of (82) (newtons, ENU, the paper's frame) and what a real autopilot takes on the
wire, both ways (the app sends, the bridge receives), always through :mod:`offboard.kernel.frames`.

* ``thrust_body`` (fully actuated vehicle): SET_ATTITUDE_TARGET (82) with the level attitude of heading
  ``vehicle.yaw_deg`` and the MAVLink 2 extension ``thrust_body[3]``: the force in body FRD, divided per axis by
  ``vehicle.max_thrust_n`` (z negative is up). Type mask 39 = THRUST_BODY_SET (32) + ignore the body rates.
* ``acceleration`` (conventional multirotor with its own attitude loop): SET_POSITION_TARGET_LOCAL_NED in
  MAV_FRAME_LOCAL_NED with type mask 3135 (only afx, afy, afz used). The autopilot's mapping is taken as
  F = accel_mass_kg (a_sp - g), g = (0, 0, 9.81) NED, so the app sends a_sp = F_ned / accel_mass_kg + g.
* ``rates`` (a quadrotor's rate loop, docs/inner_loop.md section 9): SET_ATTITUDE_TARGET with the attitude ignored
  (type mask 128): body rates (FRD) and the collective thrust normalised by F_max, as the :class:`Demand` of the
  rates law carries them.
* ``attitude`` (a multirotor whose force direction is its attitude): SET_ATTITUDE_TARGET, type mask 0 (attitude,
  body rates and collective thrust all used): the attitude :func:`tilt_attitude` whose body -z axis lies along the
  commanded force at heading ``vehicle.yaw_deg``, the collective thrust = ||force|| / F_max clipped to 0..1, with
  F_max the controller's belief of the vehicle's largest collective thrust
  (:attr:`offboard.kernel.inner_loop.InnerLoopBelief.max_collective_thrust_n`), and the body rates (FRD) that
  attitude turns at along the force's rate u_dot (:func:`tilt_body_rates`): a feed-forward. PX4 reads only
  the yaw rate beside an attitude (as its yaw-rate feed-forward) and ignores roll and pitch rates; the
  compensation of the inner loop's lag therefore lives in the attitude itself (docs/inner_loop.md). On the
  quadrotor with compensation the attitude is the one whose PX4 rate setpoint is the rates law's (section 10 of
  docs/inner_loop.md, :mod:`offboard.kernel.attitude_loop`), sent with type mask 7 (body rates ignored) and the
  rates law's collective thrust.

Every mode sends the *commanded* force of a :class:`Demand`: the law's u of (82), or u through the inverse of
the inner loop (step 7 of docs/inner_loop.md) when the controller compensates for it.

An output mode (:func:`output_mode`) is the one object that turns a force into the mission's setpoint and says
what it sent; nothing else switches on ``vehicle.output``.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from offboard.kernel import frames, inner_loop
from offboard.kernel.frames import Array
from offboard.kernel.mavlink import px4
from offboard.kernel.mavlink.codec import Fields, SetAttitudeTargetThrustBody
from offboard.kernel.mission import Mission
from offboard.kernel.model import GRAVITY_M_S2

GRAVITY_NED = np.array([0.0, 0.0, GRAVITY_M_S2])
Vector3 = tuple[float, float, float]


@functools.lru_cache(maxsize=16)
def _level(yaw_deg: float) -> Array:
    """The level attitude of ENU heading yaw_deg (body FRD -> NED quaternion), read-only: a mission holds one
    heading, so each setpoint reuses it."""
    q = frames.quaternion_from_yaw_ned(frames.yaw_enu_to_ned(math.radians(yaw_deg)))
    q.setflags(write=False)
    return q


def level_attitude(yaw_deg: float) -> Array:
    """The level attitude (body FRD -> NED quaternion w, x, y, z) of ENU heading yaw_deg."""
    return _level(float(yaw_deg)).copy()


@dataclass(frozen=True)
class LevelFrame:
    """The level attitude of a heading and a vehicle's per-axis thrust limits as floats: what the thrust_body
    output rotates and divides every force by, made once per mission (:func:`level_frame`)."""

    q_wxyz: tuple[float, float, float, float]
    ned_to_frd: tuple[float, ...]  # the attitude's rotation transposed, row by row (9 floats)
    max_thrust_n: Vector3

    def normalised(self, force_enu_n: Array) -> tuple[Vector3, Vector3]:
        """(the force in NED, the force in body FRD divided per axis by max_thrust_n) of a force (ENU, N), as floats.

        For a finite force, the bits of ``frames.enu_to_ned(f)`` and of ``frames.ned_to_frd(., q) / max_thrust_n``:
        numpy's product of these small matrices adds the terms to 0.0 in order without fused multiply-adds, as each
        line here does (a sum started at 0.0 turns -0.0 into 0.0, hence the 0.0 of the NED swap). A force that is
        not finite gives a thrust_body that is not finite either, though not always on the same axes."""
        x, y, z = force_enu_n.tolist()
        north, east, down = y + 0.0, x + 0.0, 0.0 - z
        r = self.ned_to_frd
        lx, ly, lz = self.max_thrust_n
        return (north, east, down), ((0.0 + r[0] * north + r[1] * east + r[2] * down) / lx,
                                     (0.0 + r[3] * north + r[4] * east + r[5] * down) / ly,
                                     (0.0 + r[6] * north + r[7] * east + r[8] * down) / lz)


def level_frame(yaw_deg: float, max_thrust_n: Sequence[float]) -> LevelFrame:
    """The :class:`LevelFrame` of ENU heading yaw_deg and the vehicle's thrust limits (N per body FRD axis), made
    once per pair."""
    return _level_frame(float(yaw_deg), tuple(map(float, max_thrust_n)))


@functools.lru_cache(maxsize=16)
def _level_frame(yaw_deg: float, max_thrust_n: tuple[float, ...]) -> LevelFrame:
    q = _level(yaw_deg)
    w, x, y, z = q.tolist()
    lx, ly, lz = max_thrust_n
    return LevelFrame((w, x, y, z), tuple(frames.quaternion_to_matrix(q).T.ravel().tolist()),
                      (float(lx), float(ly), float(lz)))


def force_to_thrust_body(force_enu_n: Array, yaw_deg: float, max_thrust_n: Sequence[float]) -> tuple[Array, Array]:
    """(q, thrust_body): the level attitude held and the force in its body FRD, normalised per axis.

    Not clipped: a component beyond -1..1 means the force exceeds the vehicle's configured thrust.
    """
    frame = level_frame(yaw_deg, max_thrust_n)
    return np.array(frame.q_wxyz), np.array(frame.normalised(np.asarray(force_enu_n, dtype=float))[1])


def thrust_body_to_force_ned(q_wxyz: Array, thrust_body: Array, max_thrust_n: Sequence[float] | Array) -> Array:
    """The world force (NED, newtons) of a normalised body thrust at attitude q."""
    return frames.frd_to_ned(np.asarray(thrust_body, dtype=float) * np.asarray(max_thrust_n, dtype=float), q_wxyz)


def force_to_acceleration_ned(force_enu_n: Array, accel_mass_kg: float) -> Array:
    """a_sp (NED, m/s^2) with F = accel_mass_kg (a_sp - g): a_sp = F_ned / accel_mass_kg + g."""
    return frames.enu_to_ned(force_enu_n) / accel_mass_kg + GRAVITY_NED


def acceleration_ned_to_force(accel_ned_m_s2: Array, accel_mass_kg: float) -> Array:
    """The force (NED, newtons) an acceleration setpoint asks for: accel_mass_kg (a_sp - g)."""
    return accel_mass_kg * (np.asarray(accel_ned_m_s2, dtype=float) - GRAVITY_NED)


def matrix_to_quaternion(rotation: Array) -> Array:
    """The unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method, the stable branch)."""
    R = np.asarray(rotation, dtype=float)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    quat = np.array(q)
    return quat / np.linalg.norm(quat) * (1.0 if quat[0] >= 0 else -1.0)


def _tilt_axes(force_ned_n: Array, yaw_ned_rad: float) -> tuple[Array, Array, Array, float, float, bool]:
    """(x_b, y_b, z_b, ||F||, ||z_b x h||, regular) of the tilt attitude (see :func:`tilt_matrix`)."""
    force = np.asarray(force_ned_n, dtype=float)
    norm = float(np.linalg.norm(force))
    z_b = -force / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])
    heading = np.array([math.cos(yaw_ned_rad), math.sin(yaw_ned_rad), 0.0])
    y_b = np.cross(z_b, heading)
    size = float(np.linalg.norm(y_b))
    regular = size >= 1e-9 and norm > 1e-9
    if size < 1e-9:  # thrust horizontal along the heading: any roll will do
        y_b, size = np.array([-math.sin(yaw_ned_rad), math.cos(yaw_ned_rad), 0.0]), 1.0
    y_b = y_b / size
    return np.cross(y_b, z_b), y_b, z_b, norm, size, regular


def tilt_matrix(force_ned_n: Array, yaw_ned_rad: float) -> Array:
    """The rotation (body FRD -> NED, columns x_b, y_b, z_b) whose body -z axis points along the force, at heading
    yaw (NED, clockwise from North): z_b = -F/||F||, y_b = z_b x h / ||z_b x h|| with h = (cos yaw, sin yaw, 0),
    x_b = y_b x z_b. The same construction as the bridge's multirotor attitude (a test checks they agree); a
    zero force is level."""
    x_b, y_b, z_b, *_ = _tilt_axes(force_ned_n, yaw_ned_rad)
    return np.column_stack([x_b, y_b, z_b])


def tilt_attitude(force_ned_n: Array, yaw_ned_rad: float) -> Array:
    """:func:`tilt_matrix` as MAVLink's quaternion (w, x, y, z), w >= 0."""
    return matrix_to_quaternion(tilt_matrix(force_ned_n, yaw_ned_rad))


def tilt_body_rates(force_ned_n: Array, force_rate_ned_n_s: Array, yaw_ned_rad: float) -> Array:
    """The body rates (FRD, rad/s) at which :func:`tilt_attitude` turns while the force moves at force_rate.

    With R = [x_b y_b z_b] and R_dot = R S(omega): omega = (<y_b_dot, z_b>, <z_b_dot, x_b>, <x_b_dot, y_b>), where
    z_b_dot = -Pi(z_b) F_dot / ||F||, y_b_dot = Pi(y_b) (z_b_dot x h) / ||z_b x h||, x_b_dot = y_b_dot x z_b +
    y_b x z_b_dot (the exact derivative of the construction; zero where it is singular).
    """
    x_b, y_b, z_b, norm, size, regular = _tilt_axes(force_ned_n, yaw_ned_rad)
    if not regular:
        return np.zeros(3)
    f_dot = np.asarray(force_rate_ned_n_s, dtype=float)
    heading = np.array([math.cos(yaw_ned_rad), math.sin(yaw_ned_rad), 0.0])
    z_dot = -(f_dot - (f_dot @ z_b) * z_b) / norm
    a_dot = np.cross(z_dot, heading)
    y_dot = (a_dot - (a_dot @ y_b) * y_b) / size
    x_dot = np.cross(y_dot, z_b) + np.cross(y_b, z_dot)
    return np.array([y_dot @ z_b, z_dot @ x_b, x_dot @ y_b])


def attitude_setpoint(force_enu_n: Array, force_rate_enu_n_s: Array, command_enu_n: Array, yaw_deg: float,
                      max_collective_thrust_n: float, time_boot_ms: int, target_system: int,
                      target_component: int) -> mavlink.MAVLink_set_attitude_target_message:
    """SET_ATTITUDE_TARGET (mask 0): the tilt attitude of the commanded force, its collective thrust normalised
    by max_collective_thrust_n (clipped to 0..1), and the body rates of the attitude of u along u_dot."""
    yaw_ned = frames.yaw_enu_to_ned(math.radians(yaw_deg))
    command_ned = frames.enu_to_ned(command_enu_n)
    q = tilt_attitude(command_ned, yaw_ned)
    rates = tilt_body_rates(frames.enu_to_ned(force_enu_n), frames.enu_to_ned(force_rate_enu_n_s), yaw_ned)
    return attitude_target(px4.ATTITUDE_RATES_THRUST_MASK, q, rates, float(np.linalg.norm(command_ned)),
                           max_collective_thrust_n, time_boot_ms, target_system, target_component)


def attitude_target(type_mask: int, q_wxyz: Array | Sequence[float], rates_frd_rad_s: Array | Sequence[float],
                    collective_n: float, max_collective_thrust_n: float, time_boot_ms: int, target_system: int,
                    target_component: int) -> mavlink.MAVLink_set_attitude_target_message:
    """SET_ATTITUDE_TARGET of every attitude-target output: the type mask, the attitude (FRD -> NED), the body rates
    (FRD, rad/s) and the collective thrust (N) normalised by max_collective_thrust_n, clipped to 0..1."""
    thrust = min(1.0, max(0.0, float(collective_n) / max_collective_thrust_n))
    return mavlink.MAVLink_set_attitude_target_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, type_mask, [float(v) for v in q_wxyz],
        float(rates_frd_rad_s[0]), float(rates_frd_rad_s[1]), float(rates_frd_rad_s[2]), thrust)


def thrust_body_fields(force_enu_n: Array, yaw_deg: float, max_thrust_n: Sequence[float], time_boot_ms: int,
                       target_system: int, target_component: int) -> tuple[Fields, Array, Array, Array]:
    """SET_ATTITUDE_TARGET (mask 39) as the values of its payload (wire order: no message object, the app's
    setpoint of every step); with the force in NED, the thrust_body it carries (clipped to -1..1) and the one
    before the clip (a component beyond -1..1: the force exceeds the vehicle's thrust)."""
    frame = level_frame(yaw_deg, max_thrust_n)
    fields, force_ned, clipped, unclipped = _thrust_body(frame, np.asarray(force_enu_n, dtype=float), time_boot_ms,
                                                         target_system, target_component)
    return fields, np.array(force_ned), np.array(clipped), np.array(unclipped)


def _thrust_body(frame: LevelFrame, force_enu_n: Array, time_boot_ms: int, target_system: int,
                 target_component: int) -> tuple[Fields, Vector3, Vector3, Vector3]:
    """:func:`thrust_body_fields` in the level frame, its vectors as floats."""
    force_ned, unclipped = frame.normalised(force_enu_n)
    a, b, c = unclipped
    if not (-1.0 <= a <= 1.0 and -1.0 <= b <= 1.0 and -1.0 <= c <= 1.0):  # np.clip's values (NaN stays NaN)
        a = -1.0 if a < -1.0 else 1.0 if a > 1.0 else a
        b = -1.0 if b < -1.0 else 1.0 if b > 1.0 else b
        c = -1.0 if c < -1.0 else 1.0 if c > 1.0 else c
    qw, qx, qy, qz = frame.q_wxyz
    values = (int(time_boot_ms) & 0xFFFFFFFF, qw, qx, qy, qz, 0.0, 0.0, 0.0, min(1.0, math.sqrt(a * a + b * b + c * c)),
              target_system, target_component, px4.ATTITUDE_THRUST_BODY_MASK, a, b, c)
    return Fields(SetAttitudeTargetThrustBody, values), force_ned, (a, b, c), unclipped


def thrust_body_setpoint(force_enu_n: Array, yaw_deg: float, max_thrust_n: Sequence[float], time_boot_ms: int,
                         target_system: int, target_component: int) -> SetAttitudeTargetThrustBody:
    """SET_ATTITUDE_TARGET (mask 39) carrying the force as a level attitude and thrust_body (clipped to -1..1)."""
    fields, *_ = thrust_body_fields(force_enu_n, yaw_deg, max_thrust_n, time_boot_ms, target_system,
                                    target_component)
    v = fields.values
    return SetAttitudeTargetThrustBody(v[0], v[9], v[10], v[11], list(v[1:5]), v[5], v[6], v[7], v[8], v[12:15])


def acceleration_setpoint(force_enu_n: Array, accel_mass_kg: float, time_boot_ms: int, target_system: int,
                          target_component: int) -> mavlink.MAVLink_set_position_target_local_ned_message:
    """SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, mask 3135) with the acceleration that yields the force."""
    a = force_to_acceleration_ned(force_enu_n, accel_mass_kg)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, mavlink.MAV_FRAME_LOCAL_NED,
        px4.ACCELERATION_MASK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(a[0]), float(a[1]), float(a[2]), 0.0, 0.0)


@dataclass(frozen=True)
class Sent:
    """What a setpoint carried, for the log: ``setpoint_ned`` the force (thrust_body, N) or the acceleration
    (m/s^2) in NED, ``thrust_body_frd`` the normalised body thrust (None for acceleration setpoints)."""

    setpoint_ned: Array
    thrust_body_frd: Array | None


@dataclass(slots=True)
class Demand:
    """What one control period asks of the vehicle (ENU, SI; a record to treat as read-only, not frozen because a
    frozen dataclass takes several times as long to build, once per period): ``force_enu_n`` the force u of (82) it
    should deliver,
    ``rate_enu_n_s`` u's rate along the closed loop (N/s; zero for a held force), ``command_enu_n`` the force to
    command: u itself, or u through the inverse of the inner loop (step 7, docs/inner_loop.md); for the ``rates``
    output (steps 7 to 9, docs/inner_loop.md section 9) also the body-rate setpoint (FRD, rad/s) and the collective
    thrust (N) to send (None: zero rates and ||command||); for the quadrotor's compensated ``attitude`` output
    (section 10) also the attitude setpoint (FRD -> NED quaternion) whose PX4 rate setpoint is those body rates
    (None: the tilt attitude of the command)."""

    force_enu_n: Array
    rate_enu_n_s: Array
    command_enu_n: Array
    body_rates_frd_rad_s: Array | None = None
    collective_thrust_n: float | None = None
    attitude_frd_to_ned: Array | None = None

    @classmethod
    def held(cls, force_enu_n: Array) -> Demand:
        """A force held as it is: no rate, commanded unchanged."""
        force = np.asarray(force_enu_n, dtype=float)
        return cls(force, np.zeros(3), force)


def as_demand(demand: Array | Demand) -> Demand:
    """A Demand as it is; a bare force as :meth:`Demand.held`."""
    return demand if isinstance(demand, Demand) else Demand.held(demand)


class OutputMode(Protocol):
    """How the force reaches the autopilot: ``setpoint(demand, time_boot_ms, target) -> (message, sent)``, the
    demand a :class:`Demand` or a bare force (held, commanded as it is)."""

    @property
    def name(self) -> str:  # read-only, as the frozen dataclasses below have it
        ...

    def setpoint(self, demand: Array | Demand, time_boot_ms: int,
                 target: tuple[int, int]) -> tuple[mavlink.MAVLink_message, Sent]: ...


@dataclass(frozen=True)
class ThrustBodyOutput:
    """SET_ATTITUDE_TARGET with a level attitude at ``yaw_deg`` and thrust_body normalised by ``max_thrust_n``."""

    yaw_deg: float
    max_thrust_n: tuple[float, float, float]
    name: str = "thrust_body"

    @functools.cached_property
    def frame(self) -> LevelFrame:
        """The level frame every setpoint of this output is computed in."""
        return level_frame(self.yaw_deg, self.max_thrust_n)

    def setpoint(self, demand: Array | Demand, time_boot_ms: int,
                 target: tuple[int, int]) -> tuple[mavlink.MAVLink_message, Sent]:
        force_enu_n = as_demand(demand).command_enu_n
        msg = thrust_body_setpoint(force_enu_n, self.yaw_deg, self.max_thrust_n, time_boot_ms, *target)
        return msg, Sent(frames.enu_to_ned(force_enu_n), np.asarray(msg.thrust_body, dtype=float))

    def fields(self, demand: Array | Demand, time_boot_ms: int,
               target: tuple[int, int]) -> tuple[Fields, Sent, Array]:
        """:meth:`setpoint` as the payload's values (the same bytes on the wire), and thrust_body before the clip."""
        fields, force_ned, clipped, unclipped = _thrust_body(self.frame, as_demand(demand).command_enu_n,
                                                             time_boot_ms, *target)
        return fields, Sent(np.array(force_ned), np.array(clipped)), np.array(unclipped)

    def payload(self, demand: Array | Demand, time_boot_ms: int, target: tuple[int, int]) -> Fields:
        """The payload's values of :meth:`fields` alone (the offline loop's setpoint of every period, which keeps
        no record of what was sent)."""
        return _thrust_body(self.frame, as_demand(demand).command_enu_n, time_boot_ms, *target)[0]


@dataclass(frozen=True)
class AccelerationOutput:
    """SET_POSITION_TARGET_LOCAL_NED (mask 3135) with a_sp = F_ned / accel_mass_kg + g."""

    accel_mass_kg: float
    name: str = "acceleration"

    def setpoint(self, demand: Array | Demand, time_boot_ms: int,
                 target: tuple[int, int]) -> tuple[mavlink.MAVLink_message, Sent]:
        msg = acceleration_setpoint(as_demand(demand).command_enu_n, self.accel_mass_kg, time_boot_ms, *target)
        return msg, Sent(np.array([msg.afx, msg.afy, msg.afz]), None)


# SET_ATTITUDE_TARGET with the body rates ignored: attitude and collective thrust (no yaw-rate feed-forward).
ATTITUDE_THRUST_MASK = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                        | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                        | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)


def inverted_attitude_setpoint(q_sp_wxyz: Array, collective_n: float, max_collective_thrust_n: float,
                               time_boot_ms: int, target_system: int,
                               target_component: int) -> mavlink.MAVLink_set_attitude_target_message:
    """SET_ATTITUDE_TARGET (mask 7, body rates ignored): the attitude q_sp (FRD -> NED) and the collective thrust
    normalised by max_collective_thrust_n (clipped to 0..1); the rate fields are zero (unused)."""
    return attitude_target(ATTITUDE_THRUST_MASK, q_sp_wxyz, (0.0, 0.0, 0.0), collective_n, max_collective_thrust_n,
                           time_boot_ms, target_system, target_component)


@dataclass(frozen=True)
class AttitudeOutput:
    """SET_ATTITUDE_TARGET: a demand that carries an attitude setpoint (the quadrotor's compensated output,
    docs/inner_loop.md section 10) sends it with its collective thrust (mask 7, body rates ignored); any other
    sends the tilt attitude of the commanded force at ``yaw_deg``, its collective thrust and the body rates of u's
    attitude along u_dot (feed-forward, mask 0). The thrust is normalised by ``max_collective_thrust_n``."""

    yaw_deg: float
    max_collective_thrust_n: float
    name: str = "attitude"

    def setpoint(self, demand: Array | Demand, time_boot_ms: int,
                 target: tuple[int, int]) -> tuple[mavlink.MAVLink_message, Sent]:
        d = as_demand(demand)
        if d.attitude_frd_to_ned is not None:
            collective = float(np.linalg.norm(d.command_enu_n)) if d.collective_thrust_n is None \
                else d.collective_thrust_n
            msg = inverted_attitude_setpoint(d.attitude_frd_to_ned, collective, self.max_collective_thrust_n,
                                             time_boot_ms, *target)
        else:
            msg = attitude_setpoint(d.force_enu_n, d.rate_enu_n_s, d.command_enu_n, self.yaw_deg,
                                    self.max_collective_thrust_n, time_boot_ms, *target)
        return msg, Sent(frames.enu_to_ned(d.command_enu_n), None)


# SET_ATTITUDE_TARGET with the attitude ignored: body rates and collective thrust only (PX4's rate loop).
RATES_THRUST_MASK = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE


def rates_setpoint(rates_frd_rad_s: Array, collective_n: float, max_collective_thrust_n: float, time_boot_ms: int,
                   target_system: int, target_component: int) -> mavlink.MAVLink_set_attitude_target_message:
    """SET_ATTITUDE_TARGET (mask 128, attitude ignored): body rates (FRD, rad/s) and the collective thrust
    normalised by max_collective_thrust_n (clipped to 0..1); the quaternion field is the identity (unused)."""
    return attitude_target(RATES_THRUST_MASK, (1.0, 0.0, 0.0, 0.0), np.asarray(rates_frd_rad_s, dtype=float),
                           collective_n, max_collective_thrust_n, time_boot_ms, target_system, target_component)


@dataclass(frozen=True)
class RatesOutput:
    """SET_ATTITUDE_TARGET with the attitude ignored (mask 128): the demand's body rates and collective thrust,
    normalised by ``max_collective_thrust_n``; a demand without them (a held force) sends zero rates and its size."""

    max_collective_thrust_n: float
    name: str = "rates"

    @staticmethod
    def parts(demand: Array | Demand) -> tuple[Array, float]:
        """(body rates FRD rad/s, collective thrust N) a demand asks for."""
        d = as_demand(demand)
        rates = np.zeros(3) if d.body_rates_frd_rad_s is None else np.asarray(d.body_rates_frd_rad_s, dtype=float)
        thrust = float(np.linalg.norm(d.command_enu_n)) if d.collective_thrust_n is None else d.collective_thrust_n
        return rates, thrust

    def setpoint(self, demand: Array | Demand, time_boot_ms: int,
                 target: tuple[int, int]) -> tuple[mavlink.MAVLink_message, Sent]:
        rates, thrust = self.parts(demand)
        msg = rates_setpoint(rates, thrust, self.max_collective_thrust_n, time_boot_ms, *target)
        return msg, Sent(frames.enu_to_ned(as_demand(demand).command_enu_n), None)


def output_mode(m: Mission) -> OutputMode:
    """The output mode a mission's ``vehicle.output`` names."""
    if m.vehicle.output == "thrust_body":
        return ThrustBodyOutput(m.vehicle.yaw_deg, tuple(m.vehicle.max_thrust_n))  # type: ignore[arg-type]
    if m.vehicle.output == "attitude":
        return AttitudeOutput(m.vehicle.yaw_deg, inner_loop.belief(m).max_collective_thrust_n)
    if m.vehicle.output == "rates":
        return RatesOutput(inner_loop.belief(m).max_collective_thrust_n)
    return AccelerationOutput(m.autopilot.accel_mass_kg)
