"""PX4's multicopter control chain below the velocity loop, for the bridge's emulated autopilot.

Re-implemented from a reading of PX4-Autopilot's sources (no code copied), with PX4's parameter names and
defaults (:class:`Px4McParams`):

* acceleration setpoint -> normalised thrust vector -> attitude setpoint + collective thrust
  (``mc_pos_control/PositionControl``: ``_accelerationControl`` and the thrust saturation of
  ``_velocityControl``; ``ControlMath::limitTilt``, ``bodyzToAttitude``, ``thrustToAttitude``):
  :func:`acceleration_to_thrust_ned`, :func:`limit_tilt`, :func:`body_z_to_attitude`,
  :func:`thrust_to_attitude`, :func:`attitude_setpoint_from_acceleration`;
* attitude controller (``mc_att_control/AttitudeControl``): quaternion error with the reduced (tilt-first)
  attitude and the yaw weight, body-rate setpoint, saturated: :func:`attitude_control`;
* rate controller (``lib/rate_control``): PID with D on the measured angular acceleration, integrator with
  PX4's anti-windup (allocator saturation flags, rate-error-dependent I factor, limit):
  :class:`RateController`;
* control allocation for quadx (``control_allocator``: rotor effectiveness from the geometry,
  pseudo-inverse, PX4's normalisation, sequential desaturation per MC_AIRMODE, clipping):
  :func:`quadx_mix_matrix`, :func:`allocate_quadx`; and :func:`motor_thrusts_n` from the normalised motor
  commands to rotor thrusts;
* :class:`Px4AttitudeChain`: attitude -> rate -> allocation with the saturation feedback, as the three PX4
  modules run one after the other.

Frames: world NED, body FRD; quaternions (w, x, y, z) FRD -> NED (PX4's ``vehicle_attitude.q``). Thrust
and torque are normalised as in PX4: collective thrust 0..1 of the total maximum, torques in the units of
the allocator's normalised mix (for this quadx, 1 unit of roll/pitch torque is ``2 L T_max`` N m and 1 unit
of yaw is ``4 k_m T_max`` N m with arm length L, per-rotor maximum thrust T_max and moment ratio k_m).

Where this differs from PX4 (all deliberate; the bridge has no sensors, no estimator and no scheduler):

1. Time: every piece is a discrete update with the ``dt_s`` the caller gives, run in the order attitude ->
   rate -> allocation within one call. PX4 runs the rate loop and the allocator on every gyro sample
   (IMU_GYRO_RATEMAX, hundreds of Hz), the attitude loop on every attitude estimate and the position
   controller on every local-position estimate (tens of Hz), as separate tasks with uORB latency between
   them; PX4 also clamps the rate loop's dt to [0.125 ms, 20 ms]. None of that is modelled.
2. No sensors or filters: the states are the true ones. No gyro low-pass or notch filters (IMU_GYRO_CUTOFF,
   IMU_GYRO_NF*), no D-term low-pass (IMU_DGYRO_CUTOFF): the D term uses the angular acceleration the caller
   gives (the bridge can pass the rigid body's exact one). No yaw-torque low-pass (MC_YAW_TQ_CUTOFF). These
   filters add phase lag in PX4, so real PX4 responds a little slower and with more overshoot.
3. The attitude setpoint is used as given (no setpoint smoothing; one recent PX4 revision adds a second-order
   reference model on the attitude setpoint, not modelled). No battery scaling (MC_BAT_SCALE_EN = 0, PX4's
   default), no rate feed-forward unless MC_*RATE_FF is set (PX4's default 0).
4. Hover thrust: fixed MPC_THR_HOVER. PX4 estimates it online by default (MPC_USE_HTE = 1); set
   ``mpc_thr_hover`` to the true hover fraction of vehicle plus load.
5. Position controller: only the acceleration -> thrust -> attitude part. The position and velocity P/PID
   loops, their anti-windup and the setpoint validity logic are not here (the offboard application sends
   acceleration setpoints). The vertical-priority thrust saturation with MPC_THR_XY_MARG is kept, since it
   shapes the attitude setpoint.
6. Allocation: PX4's algorithm for a quadx (sequential desaturation, MC_AIRMODE 0/1/2, clip to [0, 1]) on a
   4-axis problem (roll, pitch, yaw, thrust z): the x/y thrust axes of PX4's 6-axis allocation are zero
   for a planar multirotor. No slew-rate limits (CA_R*_SLEW, default 0), no motor idle/ESC output mapping.
   The saturation flags reach the rate controller one call later, as PX4's control_allocator_status does.
7. Motor model: normalised command u -> thrust ``u T_max`` (linear). PX4's default THR_MDL_FAC = 0 assumes
   exactly that; with a non-zero factor PX4 pre-distorts the output to cancel the motor's quadratic curve,
   so the end-to-end map is linear again: the linear map is what the bridge needs either way.
8. Arithmetic: float64 instead of PX4's float32 (the thresholds that PX4 writes as FLT_EPSILON keep
   FLT_EPSILON's value).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from offboard.kernel.frames import quat_multiply

Array = NDArray[np.float64]
FLT_EPSILON = 1.1920929e-07  # PX4's float thresholds, kept at float32's value
CONSTANTS_ONE_G_M_S2 = 9.80665  # PX4's CONSTANTS_ONE_G, used by the acceleration -> thrust mapping
NUM_MOTORS = 4
# Allocation axes of the 4-axis problem (PX4's ControlAxis ROLL, PITCH, YAW, THRUST_Z).
ROLL, PITCH, YAW, THRUST_Z = 0, 1, 2, 3
# PX4's sequential desaturation ignores actuators whose entry in the desaturation vector is below this.
_DESATURATION_MIN_EFFECTIVENESS = 0.2
# Yaw may push outputs 15 % of the range above the maximum before being desaturated (PX4's mixYaw).
_YAW_HEADROOM_FRACTION = 0.15
# PX4's rate-error scale of the integrator's I factor, rad/s (400 deg/s).
_I_FACTOR_RATE_RAD_S = math.radians(400.0)


class Px4ControlError(ValueError):
    """A parameter or input the control chain cannot use."""


@dataclass(frozen=True)
class Px4McParams:
    """PX4 multicopter control parameters, PX4's names (lower case) and defaults; angles as PX4 gives them.

    Attitude control (mc_att_control): ``mc_roll_p``, ``mc_pitch_p``, ``mc_yaw_p`` (MC_ROLL_P, MC_PITCH_P,
    MC_YAW_P, 1/s: rate setpoint per rad of error), ``mc_yaw_weight`` (MC_YAW_WEIGHT, 0..1: share of the yaw
    error acted on relative to roll/pitch), ``mc_rollrate_max_deg_s``, ``mc_pitchrate_max_deg_s``,
    ``mc_yawrate_max_deg_s`` (MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX, deg/s: rate setpoint limits).

    Rate control (mc_rate_control), per axis roll/pitch/yaw: ``mc_*rate_p``, ``_i``, ``_d`` (MC_ROLLRATE_P,
    MC_ROLLRATE_I, MC_ROLLRATE_D, ...; normalised torque per rad/s, per rad, per rad/s^2), ``_ff``
    (MC_ROLLRATE_FF, ...: feed-forward of the rate setpoint), ``_k`` (MC_ROLLRATE_K, ...: overall gain
    multiplying P, I and D), ``mc_rr_int_lim``, ``mc_pr_int_lim``, ``mc_yr_int_lim`` (MC_RR_INT_LIM,
    MC_PR_INT_LIM, MC_YR_INT_LIM: integrator limits, normalised torque).

    Control allocation: ``mc_airmode`` (MC_AIRMODE: 0 disabled, 1 roll/pitch, 2 roll/pitch/yaw).

    Position control, acceleration -> thrust (mc_pos_control): ``mpc_thr_hover`` (MPC_THR_HOVER,
    normalised collective thrust that hovers), ``mpc_thr_min`` and ``mpc_thr_max`` (MPC_THR_MIN,
    MPC_THR_MAX, collective thrust limits), ``mpc_thr_xy_marg`` (MPC_THR_XY_MARG, horizontal thrust kept when
    the vertical saturates), ``mpc_tiltmax_air_deg`` (MPC_TILTMAX_AIR, deg), ``mpc_acc_decouple``
    (MPC_ACC_DECOUPLE: tilt from the horizontal acceleration only, ignoring the vertical one),
    ``one_g_m_s2`` (PX4's CONSTANTS_ONE_G).
    """

    mc_roll_p: float = 6.5
    mc_pitch_p: float = 6.5
    mc_yaw_p: float = 2.8
    mc_yaw_weight: float = 0.4
    mc_rollrate_max_deg_s: float = 220.0
    mc_pitchrate_max_deg_s: float = 220.0
    mc_yawrate_max_deg_s: float = 200.0

    mc_rollrate_p: float = 0.15
    mc_rollrate_i: float = 0.2
    mc_rollrate_d: float = 0.003
    mc_rollrate_ff: float = 0.0
    mc_rollrate_k: float = 1.0
    mc_rr_int_lim: float = 0.3
    mc_pitchrate_p: float = 0.15
    mc_pitchrate_i: float = 0.2
    mc_pitchrate_d: float = 0.003
    mc_pitchrate_ff: float = 0.0
    mc_pitchrate_k: float = 1.0
    mc_pr_int_lim: float = 0.3
    mc_yawrate_p: float = 0.2
    mc_yawrate_i: float = 0.1
    mc_yawrate_d: float = 0.0
    mc_yawrate_ff: float = 0.0
    mc_yawrate_k: float = 1.0
    mc_yr_int_lim: float = 0.3

    mc_airmode: int = 0

    mpc_thr_hover: float = 0.5
    mpc_thr_min: float = 0.12
    mpc_thr_max: float = 1.0
    mpc_thr_xy_marg: float = 0.3
    mpc_tiltmax_air_deg: float = 45.0
    mpc_acc_decouple: bool = True
    one_g_m_s2: float = CONSTANTS_ONE_G_M_S2

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if name in ("mc_airmode", "mpc_acc_decouple"):
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise Px4ControlError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.mc_airmode not in (0, 1, 2):
            raise Px4ControlError(f"mc_airmode must be 0, 1 or 2, got {self.mc_airmode!r}")
        if not 0.0 < self.mpc_thr_hover < 1.0:
            raise Px4ControlError(f"mpc_thr_hover must be in (0, 1), got {self.mpc_thr_hover!r}")
        if not 0.0 <= self.mpc_thr_min < self.mpc_thr_max <= 1.0:
            raise Px4ControlError("need 0 <= mpc_thr_min < mpc_thr_max <= 1")
        if not 0.0 < self.mpc_tiltmax_air_deg < 90.0:
            raise Px4ControlError(f"mpc_tiltmax_air_deg must be in (0, 90), got {self.mpc_tiltmax_air_deg!r}")
        if self.one_g_m_s2 <= 0:
            raise Px4ControlError("one_g_m_s2 must be > 0")

    @property
    def attitude_p_gains(self) -> Array:
        """(MC_ROLL_P, MC_PITCH_P, MC_YAW_P), 1/s."""
        return np.array([self.mc_roll_p, self.mc_pitch_p, self.mc_yaw_p])

    @property
    def rate_limits_rad_s(self) -> Array:
        """(MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX) in rad/s."""
        return np.radians([self.mc_rollrate_max_deg_s, self.mc_pitchrate_max_deg_s, self.mc_yawrate_max_deg_s])

    @property
    def rate_gains(self) -> tuple[Array, Array, Array, Array]:
        """Effective (P, I, D, FF) per axis: K times P, I and D (PX4's ideal/parallel form), FF as is."""
        k = np.array([self.mc_rollrate_k, self.mc_pitchrate_k, self.mc_yawrate_k])
        p = k * np.array([self.mc_rollrate_p, self.mc_pitchrate_p, self.mc_yawrate_p])
        i = k * np.array([self.mc_rollrate_i, self.mc_pitchrate_i, self.mc_yawrate_i])
        d = k * np.array([self.mc_rollrate_d, self.mc_pitchrate_d, self.mc_yawrate_d])
        ff = np.array([self.mc_rollrate_ff, self.mc_pitchrate_ff, self.mc_yawrate_ff])
        return p, i, d, ff

    @property
    def integrator_limits(self) -> Array:
        """(MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM), normalised torque."""
        return np.array([self.mc_rr_int_lim, self.mc_pr_int_lim, self.mc_yr_int_lim])


# --- quaternion helpers (w, x, y, z), Hamilton product; FRD -> NED ---------------------------------------

def _vec(value: ArrayLike, size: int, name: str) -> Array:
    out = np.asarray(value, dtype=float).reshape(-1)
    if out.shape != (size,) or not np.all(np.isfinite(out)):
        raise Px4ControlError(f"{name} must be {size} finite numbers, got {value!r}")
    return out


def _unit_quat(value: ArrayLike, name: str) -> Array:
    q = _vec(value, 4, name)
    norm = float(np.linalg.norm(q))
    if norm < 1e-9:
        raise Px4ControlError(f"{name} must not be zero")
    return q / norm




def quat_conjugate(q: ArrayLike) -> Array:
    """Conjugate (the inverse of a unit quaternion)."""
    w, x, y, z = np.asarray(q, dtype=float)
    return np.array([w, -x, -y, -z])


def quat_canonical(q: ArrayLike) -> Array:
    """The one of q, -q whose first non-zero component is positive (w >= 0 in general), as PX4's canonical()."""
    q = np.asarray(q, dtype=float)
    for value in q:
        if abs(value) > 1e-12:
            return q if value > 0 else -q
    return q


def quat_to_dcm(q_frd_to_ned: ArrayLike) -> Array:
    """R with v_ned = R @ v_frd."""
    w, x, y, z = np.asarray(q_frd_to_ned, dtype=float)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def dcm_to_quat(dcm: ArrayLike) -> Array:
    """Unit quaternion of a rotation matrix (largest-pivot method, numerically safe for any rotation)."""
    r = np.asarray(dcm, dtype=float)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = np.array([0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s])
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = np.array([(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s])
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = np.array([(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = np.array([(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s])
    return q / np.linalg.norm(q)


def quat_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Array:
    """FRD -> NED quaternion of Tait-Bryan angles (yaw, then pitch, then roll; PX4's Eulerf)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def _cross(a: Array, b: Array) -> Array:
    """a x b for 3-vectors (cheaper than np.cross on tiny arrays)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _quat_between(src: Array, dst: Array) -> Array:
    """Shortest rotation taking the direction src to the direction dst (as matrix::Quaternion(src, dst))."""
    cross = _cross(src, dst)
    dot = float(src @ dst)
    if np.linalg.norm(cross) < 1e-5 and dot < 0:
        # opposite vectors: a half turn about an axis orthogonal to src (the least aligned coordinate axis)
        axis = np.zeros(3)
        axis[int(np.argmin(np.abs(src)))] = 1.0
        cross = _cross(src, axis)
        q = np.array([0.0, *cross])
    else:
        q = np.array([dot + math.sqrt(float(src @ src) * float(dst @ dst)), *cross])
    return q / np.linalg.norm(q)


# --- (a) attitude controller ------------------------------------------------------------------------------

def attitude_control(q_frd_to_ned: ArrayLike, q_sp_frd_to_ned: ArrayLike, params: Px4McParams,
                     yawspeed_sp_rad_s: float = 0.0) -> Array:
    """Body-rate setpoint (FRD, rad/s) that turns attitude q toward q_sp, as PX4's AttitudeControl::update.

    1. Reduced attitude: the shortest world rotation taking the current thrust axis (body z) onto the
       desired one, applied to q: the attitude that fixes the tilt without touching the heading.
    2. The remaining yaw rotation from it to q_sp is scaled by MC_YAW_WEIGHT, so the setpoint actually
       tracked is the reduced attitude plus a fraction of the yaw error (tilt first: roll/pitch are not
       sacrificed for yaw). If the thrust axes are opposite (half turn), the full q_sp is used.
    3. Error quaternion qe = q^-1 q_sp' (canonical), error vector 2 Im(qe) (= sin(angle/2) 2 axis), times
       (MC_ROLL_P, MC_PITCH_P, MC_YAW_P / MC_YAW_WEIGHT): the division compensates the yaw scaling so that
       small yaw errors still see MC_YAW_P.
    4. Plus the yaw-rate feed-forward: ``yawspeed_sp_rad_s`` about world z, expressed in FRD.
    5. Each axis clamped to MC_*RATE_MAX.
    """
    q = _unit_quat(q_frd_to_ned, "q_frd_to_ned")
    qd = _unit_quat(q_sp_frd_to_ned, "q_sp_frd_to_ned")
    yaw_w = min(max(params.mc_yaw_weight, 0.0), 1.0)
    gains = params.attitude_p_gains
    if yaw_w > 1e-4:
        gains[2] /= yaw_w

    e_z = quat_to_dcm(q)[:, 2]
    e_z_d = quat_to_dcm(qd)[:, 2]
    qd_red = _quat_between(e_z, e_z_d)
    if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
        qd_red = qd  # thrust axes opposite: full attitude control does the right thing there
    else:
        qd_red = quat_multiply(qd_red, q)

    q_mix = quat_canonical(quat_multiply(quat_conjugate(qd_red), qd))
    w_mix = min(max(q_mix[0], -1.0), 1.0)
    z_mix = min(max(q_mix[3], -1.0), 1.0)
    qd = quat_multiply(qd_red, np.array([math.cos(yaw_w * math.acos(w_mix)), 0.0, 0.0,
                                         math.sin(yaw_w * math.asin(z_mix))]))

    qe = quat_canonical(quat_multiply(quat_conjugate(q), qd))
    rate_sp = 2.0 * qe[1:4] * gains
    if yawspeed_sp_rad_s:
        rate_sp = rate_sp + quat_to_dcm(q)[2, :] * float(yawspeed_sp_rad_s)  # world z in FRD
    limits = params.rate_limits_rad_s
    return np.clip(rate_sp, -limits, limits)


# --- (b) rate controller ----------------------------------------------------------------------------------

class RateController:
    """PX4's body-rate PID (lib/rate_control): normalised torque from the rate error; holds the integrator.

    ``torque = P e + integral - D angular_accel + FF rate_sp`` with e = rate_sp - rate: the D term acts on the
    measured angular acceleration (no derivative kick on setpoint steps). The output uses the integral from
    before this update; then the integral advances by forward Euler, ``I_factor I e dt``, unless landed, with
    PX4's anti-windup: on an axis the allocator reported saturated positive (negative), the error is limited
    to <= 0 (>= 0) so the integral cannot push further into the saturation; ``I_factor = max(0, 1 -
    (e / 400 deg/s)^2)`` reduces integration for large rate errors (after flips); the result is clamped to
    MC_*_INT_LIM and dropped if not finite.
    """

    def __init__(self, params: Px4McParams) -> None:
        self._p, self._i, self._d, self._ff = params.rate_gains
        self._limit = params.integrator_limits
        self._integral = np.zeros(3)
        self._sat_positive = np.zeros(3, dtype=bool)
        self._sat_negative = np.zeros(3, dtype=bool)

    def retune(self, params: Px4McParams) -> None:
        """New gains and integrator limits (a parameter set in flight, as PX4 takes it): the integral is kept,
        within the new limits."""
        self._p, self._i, self._d, self._ff = params.rate_gains
        self._limit = params.integrator_limits
        self._integral = np.clip(self._integral, -self._limit, self._limit)

    @property
    def integral(self) -> Array:
        """Integrator state (normalised torque), a copy."""
        return self._integral.copy()

    def reset(self) -> None:
        """Zero the integrator and the saturation flags (PX4 does this while disarmed)."""
        self._integral[:] = 0.0
        self._sat_positive[:] = False
        self._sat_negative[:] = False

    def set_saturation(self, positive: ArrayLike, negative: ArrayLike) -> None:
        """Allocator feedback per axis: torque could not be raised (positive) / lowered (negative) further."""
        self._sat_positive = np.asarray(positive, dtype=bool).reshape(3).copy()
        self._sat_negative = np.asarray(negative, dtype=bool).reshape(3).copy()

    def update(self, rates_frd_rad_s: ArrayLike, rates_sp_frd_rad_s: ArrayLike,
               angular_accel_frd_rad_s2: ArrayLike, dt_s: float, landed: bool = False) -> Array:
        """Normalised torque setpoint (roll, pitch, yaw) for this step; advances the integrator by dt_s."""
        rate = _vec(rates_frd_rad_s, 3, "rates_frd_rad_s")
        rate_sp = _vec(rates_sp_frd_rad_s, 3, "rates_sp_frd_rad_s")
        accel = _vec(angular_accel_frd_rad_s2, 3, "angular_accel_frd_rad_s2")
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise Px4ControlError(f"dt_s must be > 0, got {dt_s!r}")
        error = rate_sp - rate
        torque = self._p * error + self._integral - self._d * accel + self._ff * rate_sp
        if not landed:
            e = error.copy()
            e = np.where(self._sat_positive, np.minimum(e, 0.0), e)
            e = np.where(self._sat_negative, np.maximum(e, 0.0), e)
            i_factor = np.maximum(0.0, 1.0 - (e / _I_FACTOR_RATE_RAD_S) ** 2)
            candidate = self._integral + i_factor * self._i * e * dt_s
            finite = np.isfinite(candidate)
            self._integral = np.where(finite, np.clip(candidate, -self._limit, self._limit), self._integral)
        return torque


# --- (c) control allocation and motors --------------------------------------------------------------------

# Rotor geometry of PX4's quadx (CA_ROTOR0..3): unit arm directions (x, y) and CA_ROTOR*_KM signs (+: CCW).
_QUADX_ROTORS = ((1.0, 1.0, 1.0), (-1.0, -1.0, 1.0), (1.0, -1.0, -1.0), (-1.0, 1.0, -1.0))


def quadx_effectiveness(arm_length_m: float = 0.17, km_m: float = 0.05, ct: float = 1.0) -> Array:
    """Effectiveness B (rows roll, pitch, yaw torque, thrust z; columns motors 0..3), PX4's rotor model.

    Each rotor at r_i with axis (0, 0, -1) gives thrust ``ct axis`` and moment ``ct r_i x axis - ct km_i axis``
    (ActuatorEffectivenessRotors), km_i = +-km_m by spin direction. After PX4's normalisation the mix of a
    symmetric X does not depend on the arm length, |km| or ct.
    """
    b = np.zeros((4, NUM_MOTORS))
    for i, (sx, sy, spin) in enumerate(_QUADX_ROTORS):
        x, y = sx * arm_length_m / math.sqrt(2.0), sy * arm_length_m / math.sqrt(2.0)
        b[:, i] = [-ct * y, ct * x, ct * spin * km_m, -ct]
    return b


def quadx_mix_matrix(arm_length_m: float = 0.17, km_m: float = 0.05) -> tuple[Array, Array]:
    """PX4's normalised mix M (motors x axes) and its axis scale s, from the pseudo-inverse of B.

    As ControlAllocationPseudoInverse: M = pinv(B), then roll and pitch columns share the scale
    sqrt(max(|M_roll|^2, |M_pitch|^2) / (n/2)), yaw is scaled by its largest entry and thrust by the mean
    norm of the rotors' thrust rows; entries below 1e-3 are zeroed. For the quadx this gives entries
    +-sqrt(2)/2 for roll and pitch, +-1 for yaw, -1 for thrust z (thrust z is negative upwards). The
    allocated (normalised) control of motor commands u is ``s * (B @ u)``.
    """
    b = quadx_effectiveness(arm_length_m, km_m)
    mix: Array = np.asarray(np.linalg.pinv(b), dtype=float)
    scale = np.ones(4)
    rp = math.sqrt(max(float(mix[:, ROLL] @ mix[:, ROLL]), float(mix[:, PITCH] @ mix[:, PITCH])) / (NUM_MOTORS / 2))
    scale[ROLL] = scale[PITCH] = rp
    scale[YAW] = float(np.max(mix[:, YAW]))
    scale[THRUST_Z] = float(np.mean(np.abs(mix[:, THRUST_Z])))
    mix = mix / scale
    mix[np.abs(mix) < 1e-3] = 0.0
    return mix, scale


_QUADX_MIX, _QUADX_SCALE = quadx_mix_matrix()
_QUADX_B = quadx_effectiveness()


@dataclass(frozen=True, eq=False)
class Allocation:
    """Result of one allocation.

    Attributes
    ----------
    motor_commands : (4,) array
        Normalised motor commands in [0, 1], PX4 quadx motor order.
    allocated_torque : (3,) array
        Normalised roll/pitch/yaw torque the commands achieve.
    allocated_thrust : float
        Normalised collective thrust the commands achieve.
    unallocated_torque : (3,) array
        Setpoint minus allocated torque.
    saturation_positive, saturation_negative : (3,) bool arrays
        PX4's flags for the rate controller: the torque setpoint was not achieved (|unallocated|^2 >= 1e-6) and
        this axis is short in the positive (negative) direction.
    """

    motor_commands: Array
    allocated_torque: Array
    allocated_thrust: float
    unallocated_torque: Array
    saturation_positive: Array = field(repr=False)
    saturation_negative: Array = field(repr=False)


def _desaturation_gain(vector: Array, u: Array, u_min: float, u_max: float) -> float:
    """PX4's computeDesaturationGain: k_min + k_max of the shifts along vector that bring each output in."""
    k_min = 0.0
    k_max = 0.0
    for v, value in zip(vector, u):
        if abs(v) < _DESATURATION_MIN_EFFECTIVENESS:
            continue
        for bound, exceeded in ((u_min, value < u_min), (u_max, value > u_max)):
            if exceeded:
                k = (bound - value) / v
                k_min = min(k_min, k)
                k_max = max(k_max, k)
    return k_min + k_max


def _desaturate(u: Array, vector: Array, u_min: float, u_max: float, increase_only: bool = False) -> Array:
    """PX4's desaturateActuators: shift along vector by the gain, then by half the new gain (balances both ends)."""
    gain = _desaturation_gain(vector, u, u_min, u_max)
    if increase_only and gain < 0.0:
        return u
    u = u + gain * vector
    gain = 0.5 * _desaturation_gain(vector, u, u_min, u_max)
    return u + gain * vector


def _mix_yaw(u: Array, control: Array, u_min: float, u_max: float) -> Array:
    """PX4's mixYaw: add yaw, desaturate it alone with 15 % headroom above the maximum, then only lower thrust."""
    u = u + _QUADX_MIX[:, YAW] * control[YAW]
    u = _desaturate(u, _QUADX_MIX[:, YAW], u_min, u_max + (u_max - u_min) * _YAW_HEADROOM_FRACTION)
    return _desaturate(u, _QUADX_MIX[:, THRUST_Z], u_min, u_max, increase_only=True)


def allocate_quadx(torque_sp: ArrayLike, collective_thrust: float, airmode: int = 0) -> Allocation:
    """Four normalised motor commands in [0, 1] from normalised torque and collective thrust (0..1).

    PX4's ControlAllocationSequentialDesaturation on the quadx mix, then the clip to [0, 1]:

    * MC_AIRMODE 0 (PX4's default): mix roll, pitch and thrust; desaturate along thrust but only by
      lowering it (thrust is never raised to make room); then reduce roll, then pitch, each along its own
      mix vector, until the outputs fit; then yaw (``_mix_yaw``).
    * MC_AIRMODE 1: as 0, but thrust may also be raised to keep roll/pitch.
    * MC_AIRMODE 2: mix everything, desaturate along thrust (both ways), then along yaw.

    Roll/pitch thus have priority over yaw (yaw is added last and is the only axis reduced for it; the final
    thrust-only desaturation and clip may trim roll/pitch slightly when yaw used its headroom). Where a
    single desaturation pass (with PX4's 0.5 second pass) cannot fit every output, the clip cuts the rest; each
    of roll and pitch is reduced separately, so the roll/pitch direction is kept exactly only when one of them
    (or neither) needs reducing.
    """
    torque = _vec(torque_sp, 3, "torque_sp")
    if not math.isfinite(collective_thrust):
        raise Px4ControlError(f"collective_thrust must be finite, got {collective_thrust!r}")
    if airmode not in (0, 1, 2):
        raise Px4ControlError(f"airmode must be 0, 1 or 2, got {airmode!r}")
    control = np.array([torque[0], torque[1], torque[2], -float(collective_thrust)])
    u_min, u_max = 0.0, 1.0
    thrust_vec = _QUADX_MIX[:, THRUST_Z]
    if airmode == 2:
        u = _QUADX_MIX @ control
        u = _desaturate(u, thrust_vec, u_min, u_max)
        u = _desaturate(u, _QUADX_MIX[:, YAW], u_min, u_max)
    else:
        no_yaw = control.copy()
        no_yaw[YAW] = 0.0
        u = _QUADX_MIX @ no_yaw
        if airmode == 1:
            u = _desaturate(u, thrust_vec, u_min, u_max)
        else:
            u = _desaturate(u, thrust_vec, u_min, u_max, increase_only=True)
            u = _desaturate(u, _QUADX_MIX[:, ROLL], u_min, u_max)
            u = _desaturate(u, _QUADX_MIX[:, PITCH], u_min, u_max)
        u = _mix_yaw(u, control, u_min, u_max)
    u = np.clip(u, u_min, u_max)

    allocated = _QUADX_SCALE * (_QUADX_B @ u)
    unallocated = control[:3] - allocated[:3]
    achieved = float(unallocated @ unallocated) < 1e-6
    positive = np.zeros(3, dtype=bool) if achieved else unallocated > FLT_EPSILON
    negative = np.zeros(3, dtype=bool) if achieved else unallocated < -FLT_EPSILON
    for array in (u, allocated, unallocated, positive, negative):
        array.setflags(write=False)
    return Allocation(u, allocated[:3], float(-allocated[THRUST_Z]), unallocated, positive, negative)


def motor_thrusts_n(motor_commands: ArrayLike, max_rotor_thrust_n: float) -> Array:
    """Rotor thrust commands (N) from normalised motor commands: linear, ``u T_max``, u clipped to [0, 1].

    Linear in thrust, as PX4 assumes with THR_MDL_FAC = 0 (its default); a matched non-zero THR_MDL_FAC
    would make PX4 cancel the motor's curve, which is linear end to end as well.
    """
    u = _vec(motor_commands, NUM_MOTORS, "motor_commands")
    if not (math.isfinite(max_rotor_thrust_n) and max_rotor_thrust_n > 0):
        raise Px4ControlError(f"max_rotor_thrust_n must be > 0, got {max_rotor_thrust_n!r}")
    return np.clip(u, 0.0, 1.0) * max_rotor_thrust_n


# --- (d) acceleration -> thrust -> attitude (position controller's output stage) --------------------------

def limit_tilt(body_unit: ArrayLike, world_unit: ArrayLike, max_angle_rad: float) -> Array:
    """The unit vector body_unit rotated toward world_unit until their angle is at most max_angle_rad.

    As ControlMath::limitTilt: keeps the direction of the horizontal part (the rejection of body_unit from
    world_unit); for a body_unit (anti)parallel to world_unit the rejection falls back to +x.
    """
    body = _vec(body_unit, 3, "body_unit")
    world = _vec(world_unit, 3, "world_unit")
    dot = float(body @ world)
    angle = min(math.acos(min(max(dot, -1.0), 1.0)), max_angle_rad)
    rejection = body - dot * world
    if float(rejection @ rejection) < FLT_EPSILON:
        rejection[0] = 1.0
    return math.cos(angle) * world + math.sin(angle) * rejection / np.linalg.norm(rejection)


def acceleration_to_thrust_ned(acc_sp_ned_m_s2: ArrayLike, params: Px4McParams,
                               hover_thrust: float | None = None) -> Array:
    """Normalised thrust vector (NED) for an acceleration setpoint, as PX4's position controller makes it.

    PositionControl::_accelerationControl: the desired body z is ``-(a_x, a_y, a_z - g)`` normalised (with
    MPC_ACC_DECOUPLE, a_z is left out of the direction: ``-(a_x, a_y, -g)``), tilt-limited to
    MPC_TILTMAX_AIR; the collective thrust is ``(a_z - g) h / g`` (h = hover thrust: the hover thrust makes
    one g) divided by the vertical component of body z, so that the vertical thrust is the one a_z needs
    whatever the tilt, and at least MPC_THR_MIN. Coupled, the thrust is exactly ``h/g (a_sp - g e_z)``
    while inside the limits. Then the saturation of _velocityControl: vertical thrust first, limited to
    what MPC_THR_MAX leaves after min(horizontal, MPC_THR_XY_MARG); horizontal thrust gets the rest.
    """
    acc = _vec(acc_sp_ned_m_s2, 3, "acc_sp_ned_m_s2")
    h = params.mpc_thr_hover if hover_thrust is None else float(hover_thrust)
    if not 0.0 < h < 1.0:
        raise Px4ControlError(f"hover_thrust must be in (0, 1), got {h!r}")
    g = params.one_g_m_s2
    z_specific_force = -g if params.mpc_acc_decouple else acc[2] - g
    body_z = np.array([-acc[0], -acc[1], -z_specific_force])
    norm = float(np.linalg.norm(body_z))
    body_z = body_z / norm if norm > 0 else np.array([0.0, 0.0, 1.0])
    body_z = limit_tilt(body_z, np.array([0.0, 0.0, 1.0]), math.radians(params.mpc_tiltmax_air_deg))
    collective = (acc[2] * (h / g) - h) / body_z[2]
    collective = min(collective, -max(params.mpc_thr_min, 10e-4))
    thrust = body_z * collective

    thrust_max_sq = params.mpc_thr_max ** 2
    xy = thrust[:2].copy()
    xy_norm = float(np.linalg.norm(xy))
    allocated_xy = min(xy_norm, params.mpc_thr_xy_marg)
    thrust[2] = max(thrust[2], -math.sqrt(max(thrust_max_sq - allocated_xy ** 2, 0.0)))
    xy_max_sq = thrust_max_sq - thrust[2] ** 2
    xy_max = math.sqrt(xy_max_sq) if xy_max_sq > 0 else 0.0
    if xy_norm > xy_max:
        thrust[:2] = xy / xy_norm * xy_max
    return thrust


def body_z_to_attitude(body_z_ned: ArrayLike, yaw_sp_rad: float) -> Array:
    """Attitude (FRD -> NED quaternion) with body z along body_z_ned and heading yaw_sp_rad (bodyzToAttitude).

    body x = y_C x body z with y_C = (-sin yaw, cos yaw, 0) (x keeps the heading's vertical plane), flipped
    when upside down so the nose stays forward; for a horizontal body z, x is set down (yaw undefined);
    body y = z x x. A zero body z means level.
    """
    body_z = _vec(body_z_ned, 3, "body_z_ned")
    if float(body_z @ body_z) < FLT_EPSILON:
        body_z = np.array([0.0, 0.0, 1.0])
    body_z = body_z / np.linalg.norm(body_z)
    y_c = np.array([-math.sin(yaw_sp_rad), math.cos(yaw_sp_rad), 0.0])
    body_x = _cross(y_c, body_z)
    if body_z[2] < 0.0:
        body_x = -body_x
    if abs(body_z[2]) < 1e-6:
        body_x = np.array([0.0, 0.0, 1.0])
    body_x = body_x / np.linalg.norm(body_x)
    body_y = _cross(body_z, body_x)
    return dcm_to_quat(np.column_stack([body_x, body_y, body_z]))


def thrust_to_attitude(thrust_sp_ned: ArrayLike, yaw_sp_rad: float) -> tuple[Array, float]:
    """(attitude setpoint, collective thrust) of a normalised NED thrust vector (thrustToAttitude).

    The body z axis points against the thrust; the collective thrust is the vector's length.
    """
    thrust = _vec(thrust_sp_ned, 3, "thrust_sp_ned")
    return body_z_to_attitude(-thrust, yaw_sp_rad), float(np.linalg.norm(thrust))


@dataclass(frozen=True, eq=False)
class AttitudeSetpoint:
    """What the position controller hands to the attitude controller.

    Attributes
    ----------
    q_sp_frd_to_ned : (4,) array
        Attitude setpoint.
    collective_thrust : float
        Normalised collective thrust, 0..1 (PX4's -thrust_body[2]).
    thrust_sp_ned : (3,) array
        The normalised thrust vector it came from.
    """

    q_sp_frd_to_ned: Array
    collective_thrust: float
    thrust_sp_ned: Array


def attitude_setpoint_from_acceleration(acc_sp_ned_m_s2: ArrayLike, yaw_sp_rad: float, params: Px4McParams,
                                        hover_thrust: float | None = None) -> AttitudeSetpoint:
    """Acceleration setpoint (NED) and yaw -> attitude setpoint and collective thrust, as PX4 does it."""
    thrust = acceleration_to_thrust_ned(acc_sp_ned_m_s2, params, hover_thrust)
    q_sp, collective = thrust_to_attitude(thrust, yaw_sp_rad)
    return AttitudeSetpoint(q_sp, collective, thrust)


# --- the chain --------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ChainOutput:
    """One step of :class:`Px4AttitudeChain`: rate setpoint (FRD, rad/s), normalised torque, allocation."""

    rates_sp_frd_rad_s: Array
    torque_sp: Array
    allocation: Allocation


class Px4AttitudeChain:
    """mc_att_control -> mc_rate_control -> control_allocator for a quadx, with the saturation feedback.

    Each :meth:`update` runs the three in PX4's order on the given state; the allocator's saturation flags
    are fed to the rate controller's integrator on the next update (one step later, as in PX4).
    """

    def __init__(self, params: Px4McParams | None = None) -> None:
        self.params = params if params is not None else Px4McParams()
        self.rate_controller = RateController(self.params)

    def reset(self) -> None:
        """Forget the integrator and the saturation feedback."""
        self.rate_controller.reset()

    def update(self, q_frd_to_ned: ArrayLike, rates_frd_rad_s: ArrayLike, angular_accel_frd_rad_s2: ArrayLike,
               q_sp_frd_to_ned: ArrayLike, collective_thrust: float, dt_s: float, yawspeed_sp_rad_s: float = 0.0,
               landed: bool = False) -> ChainOutput:
        """Motor commands for the attitude setpoint and collective thrust (normalised 0..1)."""
        rates_sp = attitude_control(q_frd_to_ned, q_sp_frd_to_ned, self.params, yawspeed_sp_rad_s)
        torque = self.rate_controller.update(rates_frd_rad_s, rates_sp, angular_accel_frd_rad_s2, dt_s, landed)
        allocation = allocate_quadx(torque, collective_thrust, self.params.mc_airmode)
        self.rate_controller.set_saturation(allocation.saturation_positive, allocation.saturation_negative)
        return ChainOutput(rates_sp, torque, allocation)
