"""The vehicle the emulated autopilot flies, one interface for both kinds of ``vehicle.kind``.

Each step the autopilot hands the vehicle a :data:`Demand` (what the current mode and setpoint ask for) and the
vehicle advances the bridge's plant (:class:`sim_bridge.plant.Plant`: vehicle and load as point masses and the
cable, ENU) over the step, with the world force its actuators produce.

* ``fully_actuated`` (:class:`FullyActuated`, the default, today's vehicle): an ideal force source. An attitude
  demand is followed through a first-order response (slerp by 1 - exp(-dt/tau), tau =
  ``plant.attitude_time_constant_s``, 0 = at once) and the world force is the body thrust (thrust_body
  normalised per axis by ``vehicle.max_thrust_n``) rotated by the current attitude; a force demand (acceleration,
  force and hold/land setpoints) tilts the attitude setpoint so that body -z points along the force, at the
  held heading, as a multirotor's attitude loop does. The plant is stepped once per step with that force held.
* ``quadrotor`` (:class:`Quadrotor`): the rigid body of :mod:`sim_bridge.quadrotor` (attitude, body rates, four
  rotors in an X with a first-order response, thrust limits, a yaw moment per rotor) behind PX4's multicopter
  chain of :mod:`sim_bridge.px4_control`, with the mission's PX4 parameters (``[autopilot]``):

  - attitude demand (SET_ATTITUDE_TARGET with a quaternion): attitude controller -> rate controller ->
    allocation. The collective thrust is ``-thrust_body[2]`` (the normalised ``thrust`` field without
    THRUST_BODY_SET), a fraction of the four rotors' total ``4 vehicle.max_rotor_thrust_n`` (not of
    ``vehicle.max_thrust_n``, the fully actuated vehicle's), clipped to 0..1; a 3-D thrust_body is taken as PX4
    takes it on a multicopter: only its z component is used. The body yaw rate, when not ignored, is PX4's
    yaw_sp_move_rate (a yaw-rate feed-forward about world z); roll and pitch rates beside an attitude are ignored,
    as PX4 ignores them.
  - rates demand (SET_ATTITUDE_TARGET with the attitude ignored): the body rates (FRD, rad/s) go straight into
    the rate controller; an axis whose rate bit is set gets a zero rate (PX4 would pass NaN on).
  - force demand: the acceleration ``a = F / autopilot.accel_mass_kg + g`` (NED; for an acceleration setpoint
    that is the a_sp as received, since the autopilot keeps it as F = accel_mass_kg (a_sp - g); for hold and land
    the hold controller's acceleration) through PX4's acceleration -> thrust vector -> attitude mapping with the
    hover thrust MPC_THR_HOVER (``autopilot.mpc_thr_hover``, by default the true hover fraction), the tilt limit
    MPC_TILTMAX_AIR and the heading held at ``vehicle.yaw_deg``; once per step, as PX4's position controller
    runs at the estimator's rate.

  The rate loop (attitude, rate controller, allocation) runs at :data:`RATE_LOOP_HZ` or a little faster: each step
  is cut into ceil(dt x 1000) equal sub-steps (4 at the default 250 Hz), the motor commands held over each. Over a
  sub-step the rigid body is integrated first (RK4), then the plant with the thrust force's mean over the sub-step
  held (a zero-order hold of the mean): the rotation and the rotors do not depend on the translation (the cable is
  attached at the centre of mass, so it exerts no torque), so the sub-step's end attitude is known before the plant
  moves. The mean is the rotors' exact mean thrust (first-order response to a held command) along body -z at the
  middle attitude; its error is of second order in the sub-step over a flight. Measured (tests/test_vehicle.py): 2 s
  with a 15 deg tilt step and the rotors stepping up, against each sub-step's physics cut in 32: 7e-7 m/s and 1.2e-6
  m over more than 10 m of motion, below the float32 resolution of the telemetry (and below the plant's own
  integration floor, about 6e-7 m over 2 s between 1 ms and 0.125 ms steps of the same forces).

  The cable is attached at the centre of mass: its force acts on the translation (in the plant) and produces no
  moment. The vehicle starts level at the held heading, at rest, every rotor at a quarter of the hover thrust
  of vehicle and load, the rate integrators at zero.

Where the emulated chain differs from PX4, besides :mod:`sim_bridge.px4_control`'s list: the rate loop at
1 kHz (PX4: IMU_GYRO_RATEMAX, 400 Hz by default on most boards) and the position controller's output stage at
the telemetry rate; no hover thrust estimator (MPC_USE_HTE), MPC_THR_HOVER is fixed; with the yaw ignored in an
acceleration setpoint the heading is held at ``vehicle.yaw_deg``; the ignored rate axes of a rates-only setpoint
are zero. Kept as PX4 has them, and worth knowing to a client of acceleration setpoints: PX4 maps with its own
g (CONSTANTS_ONE_G = 9.80665, the bridge's is 9.81: a_sp = 0 is hover exactly, other vertical accelerations are
off by 0.03 %), and with MPC_ACC_DECOUPLE (the default) the tilt comes from the horizontal acceleration alone,
so the horizontal thrust is ``h/g a_xy (1 - a_z/g)``, not ``h/g a_xy``, while the vertical acceleration is not
zero; MPC_TILTMAX_AIR (45 deg) caps the tilt of what is asked for.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np
from numpy.typing import NDArray

from offboard.kernel.mavlink.setpoints import tilt_attitude  # the app's construction, one definition
from offboard.kernel import frames, multirotor
from offboard.kernel.errors import BadInput
from offboard.kernel.mavlink import setpoints
from offboard.kernel.mission import Mission
from sim_bridge import px4_control as pc
from sim_bridge import quadrotor as qr
from sim_bridge.plant import Plant, PlantError

Array = NDArray[np.float64]
Floats = Array | Sequence[float]   # a demand's vector: an array, or plain floats (the autopilot's setpoints)
_QUATERNION_BYTES = struct.Struct("<4d")  # an attitude's bits: the key of what is computed once per attitude
RATE_LOOP_HZ = 1000.0  # PX4's rate loop and allocator, emulated: sub-steps of the bridge's step
KINDS = ("fully_actuated", "quadrotor")


# ---- what the autopilot asks of the vehicle ---------------------------------------------------------------
# Records, built once per step: treat them as read-only (not frozen: a frozen dataclass takes several times as
# long to build).

@dataclass(slots=True)
class AttitudeDemand:
    """An attitude (FRD -> NED quaternion) and a normalised body thrust (FRD); a yaw-rate feed-forward (rad/s)."""

    q_wxyz: Floats
    thrust_body: Floats
    yaw_rate_rad_s: float = 0.0


@dataclass(slots=True)
class RatesDemand:
    """Body rates (FRD, rad/s) and a normalised body thrust: straight into the rate loop (a quadrotor only)."""

    rates_frd_rad_s: Floats
    thrust_body: Floats


@dataclass(slots=True)
class ForceDemand:
    """A world force (NED, N), F = accel_mass_kg (a - g) for the accelerations of setpoints and of hold/land."""

    force_ned_n: Array


Demand = AttitudeDemand | RatesDemand | ForceDemand


class Vehicle(Protocol):
    """What the autopilot needs of a vehicle: its attitude and rates for the telemetry, and a step."""

    kind: str
    takes_rates: bool  # rates-only setpoints are flown (else refused)

    @property
    def q(self) -> Array:
        """Attitude, FRD -> NED quaternion (w, x, y, z)."""
        ...

    @property
    def rotation(self) -> Array:
        """Its rotation matrix (FRD -> NED)."""
        ...

    @property
    def rates_frd_rad_s(self) -> Array:
        """Body rates, FRD, rad/s."""
        ...

    @property
    def q_values(self) -> list[float]:
        """:attr:`q` as floats (the telemetry's, packed every step without an array)."""
        ...

    @property
    def rates_values(self) -> list[float]:
        """:attr:`rates_frd_rad_s` as floats (read-only)."""
        ...

    @property
    def euler(self) -> tuple[float, float, float]:
        """:func:`euler_rad` of :attr:`q`."""
        ...

    @property
    def rotor_thrusts_n(self) -> Array | None:
        """True rotor thrusts (N, PX4 quadx motor order), None without rotors."""
        ...

    def to_body(self, vector_ned: Sequence[float]) -> list[float]:
        """A NED vector in the body FRD axes of the current attitude."""
        ...

    def step(self, dt: float, demand: Demand, plant: Plant, wind_load_n: Array, wind_vehicle_n: Array) -> None:
        """Fly dt seconds on the demand: the vehicle's own state and the plant advance together."""
        ...


# ---- attitude helpers -------------------------------------------------------------------------------------

def slerp(q0: np.ndarray, q1: np.ndarray, fraction: float) -> np.ndarray:
    """The rotation fraction of the way from q0 to q1 along the shorter arc."""
    dot = float(np.dot(q0, q1))
    if dot < 0.0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + fraction * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    return (math.sin((1 - fraction) * theta) * q0 + math.sin(fraction * theta) * q1) / math.sin(theta)


def mean_body_rates(q0: Sequence[float], q1: Sequence[float], dt: float) -> list[float]:
    """The constant body rate (FRD, rad/s) that turns q0 into q1 in dt seconds (about one fixed body axis): the
    rotation vector of dq = canonical(conj(q0) q1) over dt, on plain floats."""
    aw, ax, ay, az = q0[0], -q0[1], -q0[2], -q0[3]
    bw, bx, by, bz = q1
    dq = [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
          aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw]
    first = next((value for value in dq if abs(value) > 1e-12), 1.0)  # PX4's canonical(): that one positive
    if first < 0.0:
        dq = [-value for value in dq]
    size = math.sqrt(dq[1] * dq[1] + dq[2] * dq[2] + dq[3] * dq[3])
    scale = 2.0 / dt if size < 1e-12 else 2.0 * math.atan2(size, dq[0]) / (size * dt)
    return [dq[1] * scale, dq[2] * scale, dq[3] * scale]


def _rotation_rows(q: Sequence[float]) -> tuple[float, ...]:
    """The rotation matrix of a quaternion (w, x, y, z), normalised, row by row (9 floats): body to world, as
    :func:`offboard.kernel.frames.quaternion_to_matrix` (plain floats: a bridge step's 3-vectors)."""
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


def euler_rad(q_wxyz: Array | Sequence[float]) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of an FRD -> NED quaternion (an array, or floats), Tait-Bryan z-y-x (MAVLink's
    ATTITUDE, PX4's Eulerf)."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float).tolist() if isinstance(q_wxyz, np.ndarray) else q_wxyz
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


# ---- the fully actuated vehicle ---------------------------------------------------------------------------

class FullyActuated:
    """An ideal force source with a first-order attitude response (see the module docstring)."""

    kind = "fully_actuated"
    takes_rates = False
    rotor_thrusts_n = None

    def __init__(self, mission: Mission) -> None:
        self._yaw_ned = frames.yaw_enu_to_ned(math.radians(mission.vehicle.yaw_deg))
        self._q: Array | None = setpoints.level_attitude(mission.vehicle.yaw_deg)  # None: made from _q_list when read
        self._tau = mission.plant.attitude_time_constant_s
        self._max_thrust = [float(v) for v in mission.vehicle.max_thrust_n]
        self._max_thrust_z = mission.vehicle.max_thrust_n[2]
        self._q_list: list[float] = self._q.tolist()
        self._rows = _rotation_rows(self._q_list)
        self._rotation: Array | None = None
        self._rates: Array | None = np.zeros(3)
        self._rates_list: list[float] | None = [0.0, 0.0, 0.0]
        self._q_bits = _QUATERNION_BYTES.pack(*self._q_list)
        # The last step's start attitude, its bytes and dt; the turn whose mean rate was computed last, and the rate
        # (a held attitude turns the same way each step: its rate is computed once).
        self._turn: tuple[list[float], bytes, float] = (self._q_list, self._q_bits, 1.0)
        self._last_turn: tuple[bytes, bytes, float] | None = None
        self._last_rates = self._rates_list
        self._euler_of: bytes | None = None  # the attitude (its bytes) whose Euler angles are in _euler
        self._euler = (0.0, 0.0, 0.0)

    @property
    def q(self) -> Array:
        if self._q is None:
            self._q = np.array(self._q_list)
        return self._q

    @property
    def q_values(self) -> list[float]:
        return self._q_list

    @property
    def rotation(self) -> Array:
        if self._rotation is None:
            self._rotation = np.array(self._rows).reshape(3, 3)
        return self._rotation

    @property
    def rates_values(self) -> list[float]:
        """The mean body rate of the last step (the attitude response is a rotation about one axis per step);
        computed when first read after the step."""
        if self._rates_list is None:
            previous, previous_bits, dt = self._turn
            turn = (previous_bits, self._q_bits, dt)
            if turn != self._last_turn:  # the same bytes: the same rate
                self._last_turn, self._last_rates = turn, mean_body_rates(previous, self._q_list, dt)
            self._rates_list = self._last_rates
        return self._rates_list

    @property
    def euler(self) -> tuple[float, float, float]:
        """Computed once per attitude (a held one keeps its angles)."""
        if self._euler_of != self._q_bits:
            self._euler, self._euler_of = euler_rad(self._q_list), self._q_bits
        return self._euler

    @property
    def rates_frd_rad_s(self) -> Array:
        """:attr:`rates_values` as an array."""
        if self._rates is None:
            self._rates = np.array(self.rates_values)
        return self._rates

    def to_body(self, vector_ned: Sequence[float]) -> list[float]:
        """A NED vector in body FRD axes (the transposed rotation, on plain floats)."""
        r, (x, y, z) = self._rows, vector_ned
        return [r[0] * x + r[3] * y + r[6] * z, r[1] * x + r[4] * y + r[7] * z, r[2] * x + r[5] * y + r[8] * z]

    def step(self, dt: float, demand: Demand, plant: Plant, wind_load_n: Array, wind_vehicle_n: Array) -> None:
        if isinstance(demand, AttitudeDemand):
            q_sp, thrust_body = demand.q_wxyz, demand.thrust_body
        elif isinstance(demand, ForceDemand):
            force_ned = demand.force_ned_n
            q_sp = tilt_attitude(force_ned, self._yaw_ned)
            thrust_body = np.array([0.0, 0.0, -np.linalg.norm(force_ned) / self._max_thrust_z])
        else:  # the autopilot refuses rates-only setpoints for this vehicle
            raise TypeError("a fully actuated vehicle takes no rates-only demand")
        previous, previous_bits = self._q_list, self._q_bits
        if self._tau <= 0:  # at once: the setpoint itself
            q = q_sp.tolist() if isinstance(q_sp, np.ndarray) else list(q_sp)
            self._q = None
        else:
            self._q = slerp(self.q, np.asarray(q_sp, dtype=float), 1.0 - math.exp(-dt / self._tau))
            q = self._q.tolist()
        self._q_list, self._q_bits = q, _QUATERNION_BYTES.pack(*q)
        self._turn, self._rates, self._rates_list = (previous, previous_bits, dt), None, None
        if q != previous:  # a held attitude (the thrust_body output's level one) keeps its rotation
            self._rows = _rotation_rows(q)  # also rotates the odometry's velocity
            self._rotation = None
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = self._rows
        # setpoints.thrust_body_to_force_ned, then NED -> ENU, on plain floats
        tx, ty, tz = thrust_body.tolist() if isinstance(thrust_body, np.ndarray) else thrust_body
        lx, ly, lz = self._max_thrust
        x, y, z = tx * lx, ty * ly, tz * lz
        plant.advance(dt, [r3 * x + r4 * y + r5 * z, r0 * x + r1 * y + r2 * z, -(r6 * x + r7 * y + r8 * z)],
                      wind_load_n.tolist(), wind_vehicle_n.tolist())


# ---- the quadrotor ----------------------------------------------------------------------------------------

def px4_params(m: Mission) -> pc.Px4McParams:
    """PX4's multicopter parameters of the mission's ``[autopilot]`` (MPC_THR_HOVER: the belief, by default true)."""
    ap = m.autopilot
    return pc.Px4McParams(
        mc_roll_p=ap.mc_roll_p, mc_pitch_p=ap.mc_pitch_p, mc_yaw_p=ap.mc_yaw_p, mc_yaw_weight=ap.mc_yaw_weight,
        mc_rollrate_max_deg_s=ap.mc_rollrate_max, mc_pitchrate_max_deg_s=ap.mc_pitchrate_max,
        mc_yawrate_max_deg_s=ap.mc_yawrate_max,
        mc_rollrate_p=ap.mc_rollrate_p, mc_rollrate_i=ap.mc_rollrate_i, mc_rollrate_d=ap.mc_rollrate_d,
        mc_rollrate_ff=ap.mc_rollrate_ff, mc_rollrate_k=ap.mc_rollrate_k, mc_rr_int_lim=ap.mc_rr_int_lim,
        mc_pitchrate_p=ap.mc_pitchrate_p, mc_pitchrate_i=ap.mc_pitchrate_i, mc_pitchrate_d=ap.mc_pitchrate_d,
        mc_pitchrate_ff=ap.mc_pitchrate_ff, mc_pitchrate_k=ap.mc_pitchrate_k, mc_pr_int_lim=ap.mc_pr_int_lim,
        mc_yawrate_p=ap.mc_yawrate_p, mc_yawrate_i=ap.mc_yawrate_i, mc_yawrate_d=ap.mc_yawrate_d,
        mc_yawrate_ff=ap.mc_yawrate_ff, mc_yawrate_k=ap.mc_yawrate_k, mc_yr_int_lim=ap.mc_yr_int_lim,
        mc_airmode=ap.mc_airmode, mpc_thr_hover=multirotor.believed_hover_thrust(m), mpc_thr_min=ap.mpc_thr_min,
        mpc_thr_max=ap.mpc_thr_max, mpc_thr_xy_marg=ap.mpc_thr_xy_marg, mpc_tiltmax_air_deg=ap.mpc_tiltmax_air,
        mpc_acc_decouple=ap.mpc_acc_decouple)


def quadrotor_params(m: Mission) -> qr.QuadrotorParams:
    """The rigid body and rotors of the mission's ``[vehicle]``."""
    v = m.vehicle
    return qr.QuadrotorParams(inertia_diag_kg_m2=v.inertia_kg_m2, arm_length_m=v.arm_length_m,
                              motor_time_constant_s=v.motor_time_constant_s,
                              max_rotor_thrust_n=multirotor.max_rotor_thrust_n(m),
                              yaw_moment_coefficient_m=v.rotor_moment_ratio_m)


class Quadrotor:
    """The rigid-body quadrotor behind PX4's attitude, rate and allocation chain (see the module docstring).

    ``rate_loop_hz``: the rate loop's rate (sub-steps of a step); ``physics_splits``: pieces each sub-step's
    physics (rigid body and plant) is cut into, the commands unchanged (1; more only to measure the hold's error).
    """

    kind = "quadrotor"
    takes_rates = True

    def __init__(self, mission: Mission, rate_loop_hz: float = RATE_LOOP_HZ, physics_splits: int = 1) -> None:
        self.body = quadrotor_params(mission)
        self.px4 = px4_params(mission)
        self.rate_controller = pc.RateController(self.px4)
        self.rate_loop_hz, self.physics_splits = rate_loop_hz, physics_splits
        self._yaw_ned = frames.yaw_enu_to_ned(math.radians(mission.vehicle.yaw_deg))
        self._accel_mass_kg = mission.autopilot.accel_mass_kg
        hover_n = multirotor.total_mass_kg(mission) * multirotor.GRAVITY_M_S2 / qr.NUM_ROTORS
        self.state = qr.QuadrotorState.level(min(hover_n, self.body.max_rotor_thrust_n), self._yaw_ned)
        self.motor_commands = np.full(qr.NUM_ROTORS, hover_n / self.body.max_rotor_thrust_n)
        self.rates_sp_frd_rad_s = np.zeros(3)
        self.q_sp: Array | None = None         # the attitude setpoint flown (None: rates)
        self.collective_thrust = multirotor.true_hover_fraction(mission)
        self._rotation: Array | None = None

    @property
    def q(self) -> Array:
        return self.state.q_frd_to_ned

    @property
    def rotation(self) -> Array:
        if self._rotation is None:
            self._rotation = qr.rotation_matrix_frd_to_ned(self.state.q_frd_to_ned)
        return self._rotation

    @property
    def rates_frd_rad_s(self) -> Array:
        return self.state.rates_frd_rad_s

    @property
    def q_values(self) -> list[float]:
        return self.state.q_frd_to_ned.tolist()

    @property
    def rates_values(self) -> list[float]:
        return self.state.rates_frd_rad_s.tolist()

    @property
    def euler(self) -> tuple[float, float, float]:
        return euler_rad(self.state.q_frd_to_ned)

    def to_body(self, vector_ned: Sequence[float]) -> list[float]:
        """A NED vector in body FRD axes."""
        return (self.rotation.T @ np.asarray(vector_ned, dtype=float)).tolist()

    @property
    def rotor_thrusts_n(self) -> Array:
        return self.state.rotor_thrusts_n

    def retune(self, params: pc.Px4McParams) -> None:
        """Fly on with new PX4 parameters (a PARAM_SET), from the next step; the rate integrators are kept."""
        self.px4 = params
        self.rate_controller.retune(params)

    def _setpoint(self, demand: Demand) -> tuple[Array | None, Array | None, float, float]:
        """(rates setpoint or None, attitude setpoint or None, collective thrust 0..1, yaw-rate feed-forward)."""
        if isinstance(demand, ForceDemand):
            accel = np.asarray(demand.force_ned_n, dtype=float) / self._accel_mass_kg + setpoints.GRAVITY_NED
            sp = pc.attitude_setpoint_from_acceleration(accel, self._yaw_ned, self.px4)
            return None, sp.q_sp_frd_to_ned, sp.collective_thrust, 0.0
        collective = min(max(-float(demand.thrust_body[2]), 0.0), 1.0)
        if isinstance(demand, RatesDemand):
            return np.asarray(demand.rates_frd_rad_s, dtype=float), None, collective, 0.0
        return None, np.asarray(demand.q_wxyz, dtype=float), collective, demand.yaw_rate_rad_s

    def _mean_force_ned(self, q0: Array, q1: Array, thrusts0: Array, target: Array, h: float) -> Array:
        """The mean world thrust force (NED, N) over a sub-step of h seconds from attitude q0 to q1.

        The summed rotor thrust's mean is exact (each rotor's first-order response to its held target,
        ``c + (T0 - c) tau/h (1 - exp(-h/tau))``; without a lag the target itself), along body -z at the
        sub-step's middle attitude (normalised q0 + q1, the slerp half-way); the error, the product of the
        rotation and the thrust's change within the sub-step, is of third order in h.
        """
        tau = self.body.motor_time_constant_s
        if tau > 0.0:
            thrusts = target + (thrusts0 - target) * (tau / h * -math.expm1(-h / tau))
        else:
            thrusts = target
        q_mid = q0 + (q1 if float(q0 @ q1) >= 0.0 else -q1)
        thrust_frd = np.array([0.0, 0.0, -float(np.sum(thrusts))])
        return qr.rotation_matrix_frd_to_ned(q_mid / np.linalg.norm(q_mid)) @ thrust_frd

    def step(self, dt: float, demand: Demand, plant: Plant, wind_load_n: Array, wind_vehicle_n: Array) -> None:
        try:
            self._step(dt, demand, plant, wind_load_n, wind_vehicle_n)
        except (qr.QuadrotorError, pc.Px4ControlError) as exc:  # a non-finite state or setpoint: the flight diverged
            raise PlantError(f"the quadrotor cannot fly on: {exc}") from exc

    def _step(self, dt: float, demand: Demand, plant: Plant, wind_load_n: Array, wind_vehicle_n: Array) -> None:
        rates_sp, q_sp, collective, yaw_rate = self._setpoint(demand)
        self.q_sp, self.collective_thrust = q_sp, collective
        n = max(1, math.ceil(dt * self.rate_loop_hz - 1e-9))
        h = dt / n
        piece = h / self.physics_splits
        body, px4, t_max = self.body, self.px4, self.body.max_rotor_thrust_n
        state = self.state
        for _ in range(n):
            if q_sp is not None:
                rates_sp = pc.attitude_control(state.q_frd_to_ned, q_sp, px4, yaw_rate)
            assert rates_sp is not None, "an attitude or a rates setpoint (see _setpoint)"
            torque = self.rate_controller.update(state.rates_frd_rad_s, rates_sp,
                                                 qr.angular_acceleration_frd_rad_s2(state, body), h)
            allocation = pc.allocate_quadx(torque, collective, px4.mc_airmode)
            self.rate_controller.set_saturation(allocation.saturation_positive, allocation.saturation_negative)
            command = pc.motor_thrusts_n(allocation.motor_commands, t_max)
            target = qr.clamp_thrusts_n(command, body)
            for _ in range(self.physics_splits):
                q0, thrusts = state.q_frd_to_ned, state.rotor_thrusts_n
                state = qr.step(state, command, piece, body)
                force_ned = self._mean_force_ned(q0, state.q_frd_to_ned, thrusts, target, piece)
                plant.step(piece, frames.ned_to_enu(force_ned), wind_load_n, wind_vehicle_n)
            self.motor_commands = allocation.motor_commands
        self.state = state
        self.rates_sp_frd_rad_s = np.asarray(rates_sp, dtype=float)
        self._rotation = None


def make_vehicle(m: Mission) -> Vehicle:
    """The vehicle of ``vehicle.kind``; a PX4 parameter set the chain cannot use is bad input (exit 2)."""
    if m.vehicle.kind == "fully_actuated":
        return FullyActuated(m)
    try:
        return Quadrotor(m)
    except (pc.Px4ControlError, qr.QuadrotorError) as exc:
        raise BadInput(f"{m.source}: [autopilot]/[vehicle] of the quadrotor: {exc}") from None
