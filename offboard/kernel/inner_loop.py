"""The controller's belief of the vehicle's inner loop: what turns a commanded force into the delivered one.

The law (82) assumes the vehicle delivers its force u at once (footnote 1 of the paper: full actuation, or "a
fast attitude inner loop"). On a multirotor the force is the collective thrust s along the body's -z axis b,
and both lag their commands: b is turned by the autopilot's attitude and rate loops, s by the rotors. The
controller models each channel as a linear response H(s) to its command (the tilt on the tangent plane of b;
docs/inner_loop.md) and believes in the coefficients of its inverse,

    1 / H(s) ~ 1 + a1 s + a2 s^2 + a3 s^3,

a1 being the channel's time constant (its first moment: the lag of a slow command). A first-order channel
tau x_dot = x_c - x has (tau, 0, 0), exactly. The keys (``controller.model.tilt_inverse_s``,
``controller.model.thrust_inverse_s``, ``controller.model.hover_thrust``) default to the vehicle the bridge
flies (``vehicle.kind``):

* fully_actuated: the tilt follows its setpoint through the first-order response of
  ``plant.attitude_time_constant_s`` (tau, 0, 0); the thrust at once (0, 0, 0); hover_thrust =
  (M + m) g / ``vehicle.max_thrust_n[2]``;
* quadrotor (what its ``acceleration`` output compensates with; its compensated ``attitude`` output and its
  ``rates`` output take :class:`RateLoopBelief` instead): the tilt through PX4's attitude P loop around its rate
  PID, the rotors' first-order lag and the rigid body (:func:`px4_tilt_response`, linearised per roll axis),
  whose inverse is fitted by least squares over :data:`FIT_BAND_RAD_S` (the exact inverse has relative degree 3
  and a slow pole at the rate PID's zero -I/P: :func:`fit_inverse`); the thrust through the four rotors' common
  lag (``vehicle.motor_time_constant_s``, 0, 0); hover_thrust = :func:`offboard.kernel.multirotor.true_hover_fraction`.

The largest collective thrust the ``attitude`` output normalises by is F_max = (M_hat + m_hat) g / hover_thrust
with the controller's masses (``controller.model``): the bridge's ``vehicle.max_thrust_n[2]`` (fully actuated)
or four times ``vehicle.max_rotor_thrust_n`` (quadrotor) when the belief is the truth.
``controller.inner_loop_compensation`` defaults to true for a quadrotor, false for the fully actuated vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from offboard.kernel import frames, multirotor
from offboard.kernel.mission import Mission, belief_params
from offboard.kernel.model import GRAVITY_M_S2

# The band (rad/s) over which a higher-order response's inverse is fitted: it covers the law's own loops (the
# cable's angular velocity loop, k_omega = 6 rad/s with the paper's gains) with a margin.
FIT_BAND_RAD_S = (0.1, 20.0)
Coefficients = tuple[float, float, float]


@dataclass(frozen=True)
class InnerLoopBelief:
    """The inner loop as the controller believes it (see the module docstring): ``compensation`` whether the
    command goes through its inverse; the inverse's coefficients (s, s^2, s^3) per channel; ``hover_thrust`` 0..1;
    ``max_collective_thrust_n`` N."""

    compensation: bool
    tilt_inverse_s: Coefficients
    thrust_inverse_s: Coefficients
    hover_thrust: float
    max_collective_thrust_n: float

    @property
    def attitude_time_constant_s(self) -> float:
        """tau_a = a1 of the tilt: its first moment."""
        return self.tilt_inverse_s[0]

    @property
    def thrust_time_constant_s(self) -> float:
        """tau_s = a1 of the collective thrust."""
        return self.thrust_inverse_s[0]

    @property
    def higher_order(self) -> bool:
        """Whether any s^2 or s^3 coefficient is set (the compensation then needs u's second and third rates)."""
        return any(c != 0.0 for c in (*self.tilt_inverse_s[1:], *self.thrust_inverse_s[1:]))


def px4_tilt_response(m: Mission) -> tuple[np.ndarray, np.ndarray]:
    """(numerator, denominator) polynomials (highest power first) of theta / theta_sp, the roll angle's response
    to its setpoint through PX4's chain on the mission's quadrotor, linearised about hover:

        omega_sp = MC_ROLL_P (theta_sp - theta),
        c = K ((P + I/s)(omega_sp - omega) - D s omega) + FF omega_sp    (normalised torque),
        J omega_dot = k_c c_delivered,  c_delivered = c / (1 + tau_m s),  theta_dot = omega,

    with k_c = 2 L T_max (N m per unit of PX4's normalised roll torque for a quadx, T_max one rotor's thrust).
    """
    ap, v = m.autopilot, m.vehicle
    k = ap.mc_rollrate_k
    p_, i_, d_, ff = k * ap.mc_rollrate_p, k * ap.mc_rollrate_i, k * ap.mc_rollrate_d, ap.mc_rollrate_ff
    kj = 2.0 * v.arm_length_m * multirotor.max_rotor_thrust_n(m) / v.inertia_kg_m2[0]
    s = np.poly1d([1.0, 0.0])
    num_r = kj * np.poly1d([p_ + ff, i_])
    den_r = s * s * np.poly1d([v.motor_time_constant_s, 1.0]) + kj * np.poly1d([p_, i_]) + kj * d_ * s * s
    K = ap.mc_roll_p
    return (K * num_r).coeffs, (s * den_r + K * num_r).coeffs


def fit_inverse(num: np.ndarray, den: np.ndarray, band: tuple[float, float] = FIT_BAND_RAD_S) -> Coefficients:
    """(a1, a2, a3) of 1 + a1 s + a2 s^2 + a3 s^3 closest to 1/H(s) = den/num on the imaginary axis over the band
    (least squares, 200 points); H(0) = 1 is assumed (a tracking loop)."""
    w = np.linspace(band[0], band[1], 200)
    target = np.polyval(den, 1j * w) / np.polyval(num, 1j * w) - 1.0
    basis = np.column_stack([(1j * w) ** k for k in (1, 2, 3)])
    a, *_ = np.linalg.lstsq(np.vstack([basis.real, basis.imag]), np.concatenate([target.real, target.imag]),
                            rcond=None)
    return float(a[0]), float(a[1]), float(a[2])


def bridge_defaults(m: Mission) -> tuple[Coefficients, Coefficients, float]:
    """(tilt inverse, thrust inverse, hover thrust) of the vehicle the bridge flies for mission m."""
    if m.vehicle.kind == "quadrotor":
        return (fit_inverse(*px4_tilt_response(m)), (m.vehicle.motor_time_constant_s, 0.0, 0.0),
                multirotor.true_hover_fraction(m))
    hover = (m.vehicle.mass_kg + m.load.mass_kg) * GRAVITY_M_S2 / m.vehicle.max_thrust_n[2]
    return (m.plant.attitude_time_constant_s, 0.0, 0.0), (0.0, 0.0, 0.0), hover


def compensates(m: Mission) -> bool:
    """``controller.inner_loop_compensation``, defaulting to true for a quadrotor and false otherwise."""
    compensation = m.controller.inner_loop_compensation
    return m.vehicle.kind == "quadrotor" if compensation is None else compensation


def through_rate_loop(m: Mission) -> bool:
    """Whether the law reaches the vehicle through PX4's rate loop, believed as :class:`RateLoopBelief` (steps 7 to
    9, docs/inner_loop.md sections 9 and 10): the ``rates`` output, and the quadrotor's compensated ``attitude``
    output, whose attitude carries the rate setpoint."""
    attitude = m.vehicle.output == "attitude" and m.vehicle.kind == "quadrotor" and compensates(m)
    return m.vehicle.output == "rates" or attitude


def belief(m: Mission) -> InnerLoopBelief:
    """The mission's inner-loop belief, every default filled in."""
    model = m.controller.model
    tilt, thrust, hover = bridge_defaults(m)
    tilt = tilt if model.tilt_inverse_s is None else model.tilt_inverse_s
    thrust = thrust if model.thrust_inverse_s is None else model.thrust_inverse_s
    hover = hover if model.hover_thrust is None else model.hover_thrust
    masses = belief_params(m)
    return InnerLoopBelief(compensates(m), tuple(tilt), tuple(thrust), hover,  # type: ignore[arg-type]
                           (masses.M + masses.m) * GRAVITY_M_S2 / hover)


# Step 7's default force-error rate for the rates output, 1/s, and the rate-error rate as a multiple of it
# (docs/inner_loop.md, section 9): the believed loop is exact, so these act only on a mismatch.
RATES_K_F_1_S = 10.0
RATES_K_W_FACTOR = 2.0


@dataclass(frozen=True)
class RateLoopBelief:
    """What the ``rates`` output believes of the quadrotor below its body-rate setpoint (docs/inner_loop.md,
    section 9): the rigid body (inertia ``inertia_kg_m2`` about FRD), the rotors' common first-order lag
    ``motor_time_constant_s`` (> 0), the normalised-torque scale ``torque_scale_n_m`` (N m per unit of PX4's
    normalised roll, pitch, yaw torque: 2 L T_max, 2 L T_max, 4 k_m T_max), the largest collective thrust
    ``max_collective_thrust_n`` (4 T_max), PX4's rate PID as the autopilot is configured (effective P, I, D, FF
    per axis, the integrator limits, the rate setpoint limits in rad/s), the heading held (NED, rad), the gains
    of steps 7 to 9 (1/s) with the cross-term weights (0: none), and PX4's attitude P loop above the rate loop
    (``attitude_p`` = MC_ROLL_P, MC_PITCH_P, MC_YAW_P in 1/s, ``yaw_weight`` = MC_YAW_WEIGHT), which the
    ``attitude`` output inverts (section 10), keeping the attitude it sends within ``max_tilt_rad``
    (``vehicle.max_tilt_deg``, the setpoint guard's limit)."""

    inertia_kg_m2: tuple[float, float, float]
    motor_time_constant_s: float
    torque_scale_n_m: tuple[float, float, float]
    max_collective_thrust_n: float
    rate_p: tuple[float, float, float]
    rate_i: tuple[float, float, float]
    rate_d: tuple[float, float, float]
    rate_ff: tuple[float, float, float]
    integrator_limit: tuple[float, float, float]
    max_rates_rad_s: tuple[float, float, float]
    yaw_ned_rad: float
    k_f: float
    k_w: float
    k_t: float
    k_psi: float
    inv_gamma_f: float
    attitude_p: tuple[float, float, float]
    yaw_weight: float
    max_tilt_rad: float


def rate_loop_belief(m: Mission) -> RateLoopBelief:
    """The mission's rate-loop belief: ``controller.model.inertia_kg_m2`` and ``motor_time_constant_s`` default to
    the vehicle's; the rotors' largest thrust is the belief's F_max / 4; PX4's rate and attitude gains are the
    ``[autopilot]`` keys (the autopilot's configuration, which the app would read from its parameters)."""
    v, ap, model, c = m.vehicle, m.autopilot, m.controller.model, m.controller
    inertia = _triple(model.inertia_kg_m2 if model.inertia_kg_m2 is not None else v.inertia_kg_m2)
    tau_m = model.motor_time_constant_s if model.motor_time_constant_s is not None else v.motor_time_constant_s
    f_max = belief(m).max_collective_thrust_n
    t_max = f_max / 4.0
    scale = (2.0 * v.arm_length_m * t_max, 2.0 * v.arm_length_m * t_max, 4.0 * v.rotor_moment_ratio_m * t_max)
    k = (ap.mc_rollrate_k, ap.mc_pitchrate_k, ap.mc_yawrate_k)
    p = (ap.mc_rollrate_p, ap.mc_pitchrate_p, ap.mc_yawrate_p)
    i = (ap.mc_rollrate_i, ap.mc_pitchrate_i, ap.mc_yawrate_i)
    d = (ap.mc_rollrate_d, ap.mc_pitchrate_d, ap.mc_yawrate_d)
    k_f = c.k_f if c.k_f is not None else RATES_K_F_1_S
    return RateLoopBelief(
        inertia, tau_m, scale, f_max, _triple(np.multiply(k, p)), _triple(np.multiply(k, i)),
        _triple(np.multiply(k, d)), (ap.mc_rollrate_ff, ap.mc_pitchrate_ff, ap.mc_yawrate_ff),
        (ap.mc_rr_int_lim, ap.mc_pr_int_lim, ap.mc_yr_int_lim),
        _triple(np.radians([ap.mc_rollrate_max, ap.mc_pitchrate_max, ap.mc_yawrate_max])),
        frames.yaw_enu_to_ned(math.radians(v.yaw_deg)), k_f, RATES_K_W_FACTOR * k_f,
        1.0 / tau_m if tau_m > 0 else 0.0, ap.mc_yaw_p, 0.0 if math.isinf(c.gamma_f) else 1.0 / c.gamma_f,
        (ap.mc_roll_p, ap.mc_pitch_p, ap.mc_yaw_p), ap.mc_yaw_weight, math.radians(v.max_tilt_deg))


def _triple(values: object) -> tuple[float, float, float]:
    a, b, c = (float(x) for x in np.asarray(values, dtype=float).ravel())
    return a, b, c
