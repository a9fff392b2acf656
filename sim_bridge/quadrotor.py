"""Rotational dynamics of an under-actuated X quadrotor with first-order rotors (the bridge's rigid body).

What is here: the attitude and body rates of the vehicle, and its four rotors. What is not: translation.
The existing point-mass plant moves the vehicle's centre of mass with the world thrust force this module
returns (:func:`thrust_force_ned_n`); this module never sees the position, the velocity or the cable.

The cable is attached at the centre of mass, so the cable force has no moment arm and produces no torque:
the rotational motion below is driven by the rotors alone (and the load enters only through the hover
thrust that sizes the rotors, see :func:`max_rotor_thrust_for`).

Frames and conventions
----------------------
* Body frame FRD (x forward, y right, z down); world frame NED (north, east, down). Gravity is +g along
  NED z.
* Attitude: unit quaternion ``q = (w, x, y, z)`` (Hamilton product, scalar first) rotating FRD vectors
  into NED: ``v_ned = q * v_frd * conj(q)``, i.e. ``v_ned = R(q) @ v_frd``. This is PX4's convention
  (``vehicle_attitude.q``).
* Body rates: ``omega_frd`` (rad/s), the angular velocity of FRD relative to NED expressed in FRD.
* Rotors: thrust ``T_i`` (N) along body -z (upwards in hover).

Rotor layout (PX4's quadx, "Generic Quadcopter" / SIH quadx motor order; index 0..3 = PX4 motor 1..4)::

              x (forward)
     2 (CW)   ^   0 (CCW)          0: front right, CCW seen from above
          \\   |   /                1: rear left,   CCW
            \\ | /                  2: front left,  CW
    ----------+---------> y (right) 3: rear right,  CW
            / | \\
          /   |   \\               arm length L from the centre of mass, arms at 45 deg to x:
     1 (CCW)      3 (CW)           position_i = (+-L/sqrt2, +-L/sqrt2, 0) in FRD

Body torque from the rotor thrusts (FRD, N m), with ``r_i`` the rotor position and ``s_i = +1`` for a
counter-clockwise rotor (seen from above), ``-1`` for clockwise::

    tau = sum_i r_i x (0, 0, -T_i) + (0, 0, s_i k_m T_i)
        = sum_i (-y_i T_i, x_i T_i, s_i k_m T_i)

A CCW propeller drags the airframe clockwise seen from above, which is a positive rotation about the
downward z axis: hence ``+k_m`` for CCW, as PX4's ``CA_ROTOR*_KM > 0`` for CCW and SIH's
``Q_MAX (+u0 + u1 - u2 - u3)``.

Dynamics (state x = (q, omega_frd, T), commanded thrusts ``T_cmd`` held constant over a step)::

    T_dot     = (clip(T_cmd, 0, T_max) - T) / tau_motor          (tau_motor = 0: T = clip(T_cmd, 0, T_max))
    omega_dot = J^-1 (tau(T) - omega x J omega)                   (Euler's equation, J = diag(Jxx, Jyy, Jzz))
    q_dot     = 1/2 q * (0, omega_frd)                            (quaternion kinematics)

The rotor lag is linear with a constant target inside the bounds, so its exact solution (and RK4's, whose
stability polynomial is positive for every step) never leaves [0, T_max]; the state is clamped anyway.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
GRAVITY_M_S2 = 9.81
NUM_ROTORS = 4
# Default largest RK4 sub-step, s. At 2 ms a rotor lag of 50 ms is sampled 25 times per time constant and a
# body turning at 10 rad/s moves 0.02 rad per sub-step: RK4's local error, O((h omega)^5), is ~1e-9 rad.
DEFAULT_MAX_SUBSTEP_S = 0.002

# Unit-arm rotor directions and spin signs, PX4 quadx motor order (see the module docstring).
_ROTOR_DIRECTIONS_FRD = np.array([[1.0, 1.0, 0.0],     # 0: front right
                                  [-1.0, -1.0, 0.0],   # 1: rear left
                                  [1.0, -1.0, 0.0],    # 2: front left
                                  [-1.0, 1.0, 0.0]]) / math.sqrt(2.0)  # 3: rear right
ROTOR_SPIN_DIRECTIONS = np.array([1.0, 1.0, -1.0, -1.0])  # +1: CCW seen from above (yaw torque +k_m T)
ROTOR_NAMES = ("front_right_ccw", "rear_left_ccw", "front_left_cw", "rear_right_cw")


class QuadrotorError(ValueError):
    """A parameter, state or input the rigid-body model cannot represent."""


def _positive(name: str, value: float, allow_zero: bool = False) -> None:
    ok = isinstance(value, (int, float)) and math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise QuadrotorError(f"{name} must be a finite number {'>=' if allow_zero else '>'} 0, got {value!r}")


def max_rotor_thrust_for(total_mass_kg: float, hover_fraction: float = 0.5, g: float = GRAVITY_M_S2) -> float:
    """Per-rotor maximum thrust (N) such that hovering ``total_mass_kg`` takes ``hover_fraction`` of the total.

    ``total_mass_kg`` is the vehicle plus the load hanging from it (the rotors carry both at hover). With
    four rotors: ``4 T_max hover_fraction = total_mass_kg g``. Give PX4's MPC_THR_HOVER the same fraction.
    """
    _positive("total_mass_kg", total_mass_kg)
    _positive("g", g)
    if not (isinstance(hover_fraction, (int, float)) and 0.0 < hover_fraction <= 1.0):
        raise QuadrotorError(f"hover_fraction must be in (0, 1], got {hover_fraction!r}")
    return total_mass_kg * g / (NUM_ROTORS * hover_fraction)


@dataclass(frozen=True)
class QuadrotorParams:
    """Physical constants of the rigid body and rotors, SI units; defaults from PX4's SIH quadx.

    Attributes
    ----------
    inertia_diag_kg_m2 : tuple of 3 floats
        Principal moments of inertia (Jxx, Jyy, Jzz) about the FRD axes, kg m^2 (SIH_IXX/IYY/IZZ).
    arm_length_m : float
        Distance from the centre of mass to each rotor hub, m; the arms are at 45 deg to body x, so the
        roll and pitch moment arm is ``arm_length_m / sqrt(2)``.
    motor_time_constant_s : float
        First-order lag of each rotor's thrust toward its command, s (SIH_T_TAU); 0: no lag.
    max_rotor_thrust_n : float
        Largest thrust of one rotor, N (SIH_T_MAX is 5 N for a 1 kg vehicle); see :func:`max_rotor_thrust_for`.
    yaw_moment_coefficient_m : float
        k_m, m: the reaction torque of one rotor is ``k_m T_i`` (sign by spin direction). Default 0.05 m, PX4's
        control-allocation default CA_ROTOR*_KM (SIH itself uses SIH_Q_MAX / SIH_T_MAX = 0.02 m).
    """

    inertia_diag_kg_m2: tuple[float, float, float] = (0.025, 0.025, 0.030)
    arm_length_m: float = 0.17
    motor_time_constant_s: float = 0.05
    max_rotor_thrust_n: float = 5.0
    yaw_moment_coefficient_m: float = 0.05
    _inertia: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        inertia = tuple(self.inertia_diag_kg_m2)
        if len(inertia) != 3:
            raise QuadrotorError(f"inertia_diag_kg_m2 needs 3 values, got {self.inertia_diag_kg_m2!r}")
        for k, value in enumerate(inertia):
            _positive(f"inertia_diag_kg_m2[{k}]", value)
        object.__setattr__(self, "inertia_diag_kg_m2", tuple(float(v) for v in inertia))
        _positive("arm_length_m", self.arm_length_m)
        _positive("motor_time_constant_s", self.motor_time_constant_s, allow_zero=True)
        _positive("max_rotor_thrust_n", self.max_rotor_thrust_n)
        _positive("yaw_moment_coefficient_m", self.yaw_moment_coefficient_m, allow_zero=True)
        inertia_array = np.array(self.inertia_diag_kg_m2)
        inertia_array.setflags(write=False)
        object.__setattr__(self, "_inertia", inertia_array)

    @property
    def inertia_kg_m2(self) -> Array:
        """Inertia matrix J (3x3, FRD, kg m^2)."""
        return np.diag(self._inertia)

    @property
    def rotor_positions_frd_m(self) -> Array:
        """Rotor hub positions (4x3, FRD, m), PX4 quadx motor order."""
        return self.arm_length_m * _ROTOR_DIRECTIONS_FRD


@dataclass(frozen=True, eq=False)
class QuadrotorState:
    """Attitude, body rates and rotor thrusts; arrays are copied and read-only.

    Attributes
    ----------
    q_frd_to_ned : (4,) array
        Unit quaternion (w, x, y, z), FRD -> NED (normalised on construction).
    rates_frd_rad_s : (3,) array
        Body angular velocity in FRD, rad/s.
    rotor_thrusts_n : (4,) array
        Thrust of each rotor, N, PX4 quadx motor order.
    """

    q_frd_to_ned: Array
    rates_frd_rad_s: Array
    rotor_thrusts_n: Array

    def __post_init__(self) -> None:
        for name, size in (("q_frd_to_ned", 4), ("rates_frd_rad_s", 3), ("rotor_thrusts_n", NUM_ROTORS)):
            value = np.array(getattr(self, name), dtype=float).reshape(-1)
            if value.shape != (size,) or not np.all(np.isfinite(value)):
                raise QuadrotorError(f"{name} must be {size} finite numbers, got {getattr(self, name)!r}")
            if name == "q_frd_to_ned":
                norm = float(np.linalg.norm(value))
                if norm < 1e-9:
                    raise QuadrotorError("q_frd_to_ned must not be zero")
                value = value / norm
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @classmethod
    def level(cls, rotor_thrust_n: float = 0.0, yaw_rad: float = 0.0) -> "QuadrotorState":
        """Level attitude at heading ``yaw_rad``, at rest, every rotor at ``rotor_thrust_n``."""
        return cls(np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]), np.zeros(3),
                   np.full(NUM_ROTORS, float(rotor_thrust_n)))

    def as_vector(self) -> Array:
        """The state as x = (q, omega_frd, T) in R^11."""
        return np.concatenate([self.q_frd_to_ned, self.rates_frd_rad_s, self.rotor_thrusts_n])

    @classmethod
    def from_vector(cls, x: ArrayLike) -> "QuadrotorState":
        """Inverse of :meth:`as_vector` (the quaternion is normalised)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (11,):
            raise QuadrotorError(f"a state vector has 11 entries, got shape {x.shape}")
        return cls(x[0:4], x[4:7], x[7:11])


# --- quaternion helpers (w, x, y, z), Hamilton product ------------------------------------------------------



def rotation_matrix_frd_to_ned(q_frd_to_ned: ArrayLike) -> Array:
    """R(q) with v_ned = R @ v_frd, for a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q_frd_to_ned, dtype=float)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _cross(a: Array, b: Array) -> Array:
    """a x b for 3-vectors (np.cross costs ten times more on tiny arrays)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


# --- the physics --------------------------------------------------------------------------------------------

def clamp_thrusts_n(command_thrusts_n: ArrayLike, params: QuadrotorParams) -> Array:
    """Rotor thrust commands limited to what a rotor can give, [0, max_rotor_thrust_n] (N)."""
    command = np.asarray(command_thrusts_n, dtype=float).reshape(-1)
    if command.shape != (NUM_ROTORS,) or not np.all(np.isfinite(command)):
        raise QuadrotorError(f"command_thrusts_n must be {NUM_ROTORS} finite numbers, got {command_thrusts_n!r}")
    return np.clip(command, 0.0, params.max_rotor_thrust_n)


def body_torque_frd_nm(rotor_thrusts_n: ArrayLike, params: QuadrotorParams) -> Array:
    """Torque of the rotors about the centre of mass, FRD, N m: arm geometry for roll/pitch, k_m for yaw."""
    thrusts = np.asarray(rotor_thrusts_n, dtype=float)
    positions = params.rotor_positions_frd_m
    return np.array([-positions[:, 1] @ thrusts,
                     positions[:, 0] @ thrusts,
                     params.yaw_moment_coefficient_m * (ROTOR_SPIN_DIRECTIONS @ thrusts)])


def total_thrust_n(state: QuadrotorState) -> float:
    """Sum of the rotor thrusts, N (along body -z)."""
    return float(np.sum(state.rotor_thrusts_n))


def thrust_force_ned_n(state: QuadrotorState) -> Array:
    """World force of the rotors, NED, N: the summed thrust along body -z, rotated into NED.

    This is the input of the point-mass plant (which adds gravity, the cable and the wind); in hover it is
    (0, 0, -M g) and balances the weight.
    """
    return rotation_matrix_frd_to_ned(state.q_frd_to_ned) @ np.array([0.0, 0.0, -total_thrust_n(state)])


def angular_acceleration_frd_rad_s2(state: QuadrotorState, params: QuadrotorParams) -> Array:
    """omega_dot from Euler's equation, FRD, rad/s^2 (what a noiseless gyro derivative would read)."""
    inertia = params._inertia
    omega = state.rates_frd_rad_s
    torque = body_torque_frd_nm(state.rotor_thrusts_n, params)
    return (torque - _cross(omega, inertia * omega)) / inertia


def derivative(x: ArrayLike, command_thrusts_n: ArrayLike, params: QuadrotorParams) -> Array:
    """Right-hand side x_dot of x = (q, omega_frd, T) for a held thrust command (see the module docstring).

    The command is clamped to [0, T_max] here. With ``motor_time_constant_s == 0`` the thrusts are not a
    dynamic state (their derivative is 0; :func:`step` sets them to the clamped command).
    """
    x = np.asarray(x, dtype=float)
    if x.shape != (11,):
        raise QuadrotorError(f"a state vector has 11 entries, got shape {x.shape}")
    return _derivative(x, clamp_thrusts_n(command_thrusts_n, params), params)


def _derivative(x: Array, command_n: Array, params: QuadrotorParams) -> Array:
    """:func:`derivative` for a checked state and an already clamped command."""
    q, omega, thrusts = x[0:4], x[4:7], x[7:11]
    inertia = params._inertia
    torque = body_torque_frd_nm(thrusts, params)
    omega_dot = (torque - _cross(omega, inertia * omega)) / inertia
    qw, qx, qy, qz = q
    wx, wy, wz = omega
    q_dot = 0.5 * np.array([-qx * wx - qy * wy - qz * wz,
                            qw * wx + qy * wz - qz * wy,
                            qw * wy - qx * wz + qz * wx,
                            qw * wz + qx * wy - qy * wx])
    tau = params.motor_time_constant_s
    thrusts_dot = (command_n - thrusts) / tau if tau > 0.0 else np.zeros(NUM_ROTORS)
    return np.concatenate([q_dot, omega_dot, thrusts_dot])


def step(state: QuadrotorState, command_thrusts_n: ArrayLike, dt_s: float, params: QuadrotorParams,
         max_substep_s: float = DEFAULT_MAX_SUBSTEP_S) -> QuadrotorState:
    """Advance the rigid body and rotors by ``dt_s`` with the thrust command held (zero-order hold).

    Integration: classic fixed-step RK4 on x = (q, omega_frd, T), with ``n = ceil(dt_s / max_substep_s)``
    equal sub-steps of ``dt_s / n`` (so the bridge's period need not divide the sub-step). After each
    sub-step the quaternion is renormalised (RK4 does not keep |q| = 1; the drift per sub-step is
    O(h^5) and the projection removes it) and the thrusts are clamped to [0, T_max].
    """
    dt_s = float(dt_s)
    if not (math.isfinite(dt_s) and dt_s >= 0):
        raise QuadrotorError(f"dt_s must be a finite number >= 0, got {dt_s!r}")
    _positive("max_substep_s", float(max_substep_s))
    command = clamp_thrusts_n(command_thrusts_n, params)
    x = state.as_vector()
    if params.motor_time_constant_s == 0.0:
        x[7:11] = command
    if dt_s == 0:
        return QuadrotorState.from_vector(x)
    n = max(1, math.ceil(dt_s / max_substep_s - 1e-9))
    h = dt_s / n
    for _ in range(n):
        k1 = _derivative(x, command, params)
        k2 = _derivative(x + 0.5 * h * k1, command, params)
        k3 = _derivative(x + 0.5 * h * k2, command, params)
        k4 = _derivative(x + h * k3, command, params)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        x[0:4] /= np.linalg.norm(x[0:4])
        x[7:11] = np.clip(x[7:11], 0.0, params.max_rotor_thrust_n)
    return QuadrotorState.from_vector(x)


# --- diagnostics ---------------------------------------------------------------------------------------------

def rotational_kinetic_energy_j(state: QuadrotorState, params: QuadrotorParams) -> float:
    """1/2 omega . J omega, J."""
    omega = state.rates_frd_rad_s
    return 0.5 * float(omega @ (params._inertia * omega))


def angular_momentum_ned(state: QuadrotorState, params: QuadrotorParams) -> Array:
    """Angular momentum about the centre of mass in NED, R(q) J omega_frd, kg m^2/s."""
    return rotation_matrix_frd_to_ned(state.q_frd_to_ned) @ (params._inertia * state.rates_frd_rad_s)
