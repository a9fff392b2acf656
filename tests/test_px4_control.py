"""PX4's multicopter chain (attitude, rate, allocation, acceleration -> attitude) on its own and closed on the
rigid body of :mod:`sim_bridge.quadrotor`, on random states."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from sim_bridge import px4_control as pc
from sim_bridge import quadrotor as qr

G = 9.81
DEFAULTS = pc.Px4McParams()
SQRT_HALF = math.sqrt(0.5)



def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def euler_deg(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.degrees([math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                       math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
                       math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))])


def crossing_time_s(times: np.ndarray, values: np.ndarray, level: float) -> float:
    """First time values reaches level, linearly interpolated between samples."""
    k = int(np.argmax(values >= level))
    if k == 0:
        return float(times[0])
    fraction = (level - values[k - 1]) / (values[k] - values[k - 1])
    return float(times[k - 1] + fraction * (times[k] - times[k - 1]))


def angle_between_rad(q1: np.ndarray, q2: np.ndarray) -> float:
    dot = abs(float(np.dot(q1, q2)))
    return 2.0 * math.acos(min(1.0, dot))


def tilt_deg(q: np.ndarray) -> float:
    return math.degrees(math.acos(min(1.0, pc.quat_to_dcm(q)[2, 2])))


def test_defaults_are_px4s():
    p = DEFAULTS
    assert (p.mc_roll_p, p.mc_pitch_p, p.mc_yaw_p, p.mc_yaw_weight) == (6.5, 6.5, 2.8, 0.4)
    assert (p.mc_rollrate_p, p.mc_rollrate_i, p.mc_rollrate_d, p.mc_rollrate_k) == (0.15, 0.2, 0.003, 1.0)
    assert (p.mc_pitchrate_p, p.mc_pitchrate_i, p.mc_pitchrate_d, p.mc_pitchrate_k) == (0.15, 0.2, 0.003, 1.0)
    assert (p.mc_yawrate_p, p.mc_yawrate_i, p.mc_yawrate_d, p.mc_yawrate_k) == (0.2, 0.1, 0.0, 1.0)
    assert (p.mc_rr_int_lim, p.mc_pr_int_lim, p.mc_yr_int_lim) == (0.3, 0.3, 0.3)
    assert (p.mc_rollrate_max_deg_s, p.mc_pitchrate_max_deg_s, p.mc_yawrate_max_deg_s) == (220.0, 220.0, 200.0)
    assert (p.mpc_tiltmax_air_deg, p.mpc_thr_hover, p.mpc_thr_min, p.mpc_thr_max) == (45.0, 0.5, 0.12, 1.0)
    assert (p.mpc_thr_xy_marg, p.mpc_acc_decouple, p.mc_airmode) == (0.3, True, 0)
    for bad in ({"mpc_thr_hover": 1.2}, {"mc_airmode": 3}, {"mpc_tiltmax_air_deg": 95.0}, {"mc_roll_p": -1.0},
                {"mpc_thr_min": 0.9, "mpc_thr_max": 0.5}):
        with pytest.raises(pc.Px4ControlError):
            pc.Px4McParams(**bad)


# --- attitude controller -----------------------------------------------------------------------------------

def test_attitude_control_small_errors_see_the_p_gains(rng):
    """Linearised: rate setpoint = (MC_ROLL_P, MC_PITCH_P, MC_YAW_P) times the small body-axis error."""
    for _ in range(20):
        q = random_quaternion(rng)
        error_frd = rng.normal(scale=1e-4, size=3)
        angle = float(np.linalg.norm(error_frd))
        q_sp = pc.quat_multiply(q, np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * error_frd / angle]))
        rate_sp = pc.attitude_control(q, q_sp, DEFAULTS)
        # exact to first order; the reduced-attitude split leaves O(angle^2) terms
        assert np.allclose(rate_sp, DEFAULTS.attitude_p_gains * error_frd, rtol=0, atol=1e-3 * angle)
    assert np.allclose(pc.attitude_control(q, q, DEFAULTS), 0.0, atol=1e-15)


def test_attitude_control_weights_yaw_and_puts_tilt_first(rng):
    """A pure heading error gives only a yaw rate (of the yaw-weighted error); a pure tilt error no yaw rate,
    whatever MC_YAW_WEIGHT (the reduced attitude fixes the thrust axis without turning about it)."""
    psi = rng.uniform(0.3, 2.5)
    rate_sp = pc.attitude_control(pc.quat_from_euler(0, 0, 0), pc.quat_from_euler(0, 0, psi), DEFAULTS)
    w = DEFAULTS.mc_yaw_weight
    expected_z = min(2 * math.sin(w * psi / 2) * DEFAULTS.mc_yaw_p / w, math.radians(DEFAULTS.mc_yawrate_max_deg_s))
    assert np.allclose(rate_sp, [0.0, 0.0, expected_z], atol=1e-12)
    for _ in range(20):
        q = random_quaternion(rng)
        e_z = pc.quat_to_dcm(q)[:, 2]
        axis_ned = np.cross(e_z, rng.normal(size=3))  # a world rotation about an axis orthogonal to body z
        axis_ned /= np.linalg.norm(axis_ned)
        angle = rng.uniform(0.05, 2.5)
        turn_ned = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis_ned])
        tilt_only = pc.quat_multiply(turn_ned, q)  # moves the thrust axis, keeps the heading about it
        rates = [pc.attitude_control(q, tilt_only, pc.Px4McParams(mc_yaw_weight=yw)) for yw in (0.2, 0.4, 1.0)]
        for r in rates:
            assert abs(r[2]) < 1e-12
            assert np.allclose(r, rates[0], atol=1e-12)


def test_attitude_control_saturates_and_feeds_yaw_rate_forward(rng):
    limits = DEFAULTS.rate_limits_rad_s
    for _ in range(50):
        rate_sp = pc.attitude_control(random_quaternion(rng), random_quaternion(rng), DEFAULTS,
                                      yawspeed_sp_rad_s=rng.normal(scale=5.0))
        assert np.all(np.abs(rate_sp) <= limits + 1e-15)
    q = random_quaternion(rng)
    rate_sp = pc.attitude_control(q, q, DEFAULTS, yawspeed_sp_rad_s=0.5)
    assert np.allclose(rate_sp, 0.5 * pc.quat_to_dcm(q).T @ [0.0, 0.0, 1.0], atol=1e-15)  # world z, in FRD


def test_attitude_control_converges_from_any_attitude(rng):
    """Kinematics only (the body turns at the rate setpoint): every attitude reaches its setpoint, even half a
    turn away, so the error and its signs are right on the whole sphere (PX4's AttitudeControlConvergence)."""
    dt = 0.01
    for _ in range(8):
        q, q_sp = random_quaternion(rng), random_quaternion(rng)
        for _ in range(400):
            rate = pc.attitude_control(q, q_sp, DEFAULTS)
            angle = float(np.linalg.norm(rate)) * dt
            if angle > 0:
                q = pc.quat_multiply(q, np.concatenate([[math.cos(angle / 2)],
                                                        math.sin(angle / 2) * rate / np.linalg.norm(rate)]))
        assert angle_between_rad(q, q_sp) < 2e-3


# --- rate controller ---------------------------------------------------------------------------------------

def test_rate_controller_pid_with_d_on_measurement(rng):
    params = pc.Px4McParams(mc_rollrate_k=2.0, mc_yawrate_d=0.001)
    p, i, d, _ = params.rate_gains
    assert np.allclose(p, [0.3, 0.15, 0.2]) and np.allclose(i, [0.4, 0.2, 0.1])
    assert np.allclose(d, [0.006, 0.003, 0.001])
    ctl = pc.RateController(params)
    rate, rate_sp, accel = rng.normal(size=3), rng.normal(size=3), rng.normal(scale=10.0, size=3)
    torque = ctl.update(rate, rate_sp, accel, 0.004)
    assert np.allclose(torque, p * (rate_sp - rate) - d * accel)  # no integral yet, no derivative kick
    error = rate_sp - rate
    i_factor = np.maximum(0.0, 1.0 - (error / math.radians(400.0)) ** 2)
    assert np.allclose(ctl.integral, i * i_factor * error * 0.004)
    torque2 = ctl.update(rate, rate_sp, accel, 0.004)
    assert np.allclose(torque2, torque + ctl.integral / 2)  # the integral enters the next output


def test_rate_controller_integrator_limit_and_antiwindup():
    ctl = pc.RateController(DEFAULTS)
    for _ in range(2000):
        ctl.update(np.zeros(3), np.array([1.0, -1.0, 0.5]), np.zeros(3), 0.01)
    assert np.allclose(ctl.integral, [0.3, -0.3, 0.3])  # clamped at MC_*_INT_LIM
    ctl.reset()
    ctl.set_saturation([True, False, False], [False, True, False])
    for _ in range(10):
        ctl.update(np.zeros(3), np.array([1.0, -1.0, 1.0]), np.zeros(3), 0.01)
    assert ctl.integral[0] == 0.0 and ctl.integral[1] == 0.0 and ctl.integral[2] > 0.0  # no push into saturation
    ctl.update(np.zeros(3), np.array([-1.0, 1.0, 0.0]), np.zeros(3), 0.01)
    assert ctl.integral[0] < 0.0 and ctl.integral[1] > 0.0  # out of saturation is allowed
    frozen = ctl.integral
    ctl.update(np.zeros(3), np.array([5.0, 5.0, 5.0]), np.zeros(3), 0.01, landed=True)
    assert np.array_equal(ctl.integral, frozen)
    big = pc.RateController(DEFAULTS)
    big.update(np.zeros(3), np.full(3, math.radians(400.0)), np.zeros(3), 0.01)
    assert np.allclose(big.integral, 0.0)  # I factor is 0 at a 400 deg/s error


# --- allocation --------------------------------------------------------------------------------------------

def test_quadx_mix_is_px4s_normalised_mix():
    mix, _ = pc.quadx_mix_matrix()
    expected = np.array([[-SQRT_HALF, SQRT_HALF, 1.0, -1.0],
                         [SQRT_HALF, -SQRT_HALF, 1.0, -1.0],
                         [SQRT_HALF, SQRT_HALF, -1.0, -1.0],
                         [-SQRT_HALF, -SQRT_HALF, -1.0, -1.0]])
    assert np.allclose(mix, expected, atol=1e-12)
    assert np.allclose(pc.quadx_mix_matrix(arm_length_m=0.3, km_m=0.02)[0], expected, atol=1e-12)


def test_allocation_is_exact_when_nothing_saturates(rng):
    for _ in range(50):
        torque, thrust = rng.normal(scale=0.05, size=3), rng.uniform(0.3, 0.7)
        out = pc.allocate_quadx(torque, thrust)
        assert np.allclose(out.allocated_torque, torque, atol=1e-12)
        assert out.allocated_thrust == pytest.approx(thrust, abs=1e-12)
        assert not out.saturation_positive.any() and not out.saturation_negative.any()


@pytest.mark.parametrize("airmode", [0, 1, 2])
def test_allocation_keeps_commands_in_range_and_roll_pitch_signs(rng, airmode):
    """Any demand: motor commands in [0, 1]; roll and pitch keep their sign and never exceed the demand."""
    for _ in range(400):
        torque = rng.normal(scale=rng.choice([0.1, 0.5, 2.0]), size=3)
        out = pc.allocate_quadx(torque, rng.uniform(0.0, 1.0), airmode)
        assert np.all(out.motor_commands >= 0.0) and np.all(out.motor_commands <= 1.0)
        got, want = out.allocated_torque[:2], torque[:2]
        assert np.all(got * want >= -1e-12)
        assert np.all(np.abs(got) <= np.abs(want) + 1e-12)
        short = np.abs(out.unallocated_torque) > 1e-3
        assert np.all(out.saturation_positive[short] | out.saturation_negative[short])


def test_allocation_default_airmode_prioritises_attitude_over_thrust_and_yaw(rng):
    """MC_AIRMODE 0: a roll/pitch demand that fits the motor range is kept exactly, in size and direction,
    by lowering the collective; yaw is the axis that gives way, and never reverses."""
    mix = pc.quadx_mix_matrix()[0]
    kept = 0
    for _ in range(400):
        torque = rng.normal(scale=0.4, size=2)
        thrust = rng.uniform(0.0, 1.0)
        spread = mix[:, :2] @ torque
        if spread.max() - spread.min() > 1.0 or thrust + spread.min() < 0.0:
            continue  # does not fit even with the collective lowered
        kept += 1
        out = pc.allocate_quadx([torque[0], torque[1], 0.0], thrust)
        assert np.allclose(out.allocated_torque[:2], torque, atol=1e-12)
        assert out.allocated_thrust <= thrust + 1e-12
        yawed = pc.allocate_quadx([torque[0], torque[1], rng.normal(scale=1.0)], thrust)
        assert yawed.allocated_torque[2] * yawed.unallocated_torque[2] >= -1e-12  # yaw cut, not reversed
    assert kept > 100
    # a pure roll or pitch demand of any size keeps its direction
    for axis in (0, 1):
        torque = np.zeros(3)
        torque[axis] = rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 3.0)
        out = pc.allocate_quadx(torque, rng.uniform(0.05, 0.95))
        assert abs(out.allocated_torque[1 - axis]) < 1e-12 and out.allocated_torque[axis] * torque[axis] > 0


def test_motor_commands_map_linearly_to_thrust(rng):
    u = rng.uniform(0, 1, size=4)
    assert np.allclose(pc.motor_thrusts_n(u, 7.0), 7.0 * u)
    assert np.allclose(pc.motor_thrusts_n([-0.1, 0.0, 1.0, 1.2], 5.0), [0.0, 0.0, 5.0, 5.0])


# --- acceleration -> thrust -> attitude ----------------------------------------------------------------------

def test_zero_acceleration_is_level_hover(rng):
    yaw = rng.uniform(-math.pi, math.pi)
    sp = pc.attitude_setpoint_from_acceleration(np.zeros(3), yaw, DEFAULTS)
    assert np.allclose(sp.thrust_sp_ned, [0.0, 0.0, -DEFAULTS.mpc_thr_hover])
    assert sp.collective_thrust == pytest.approx(DEFAULTS.mpc_thr_hover)
    assert angle_between_rad(sp.q_sp_frd_to_ned, pc.quat_from_euler(0.0, 0.0, yaw)) < 1e-12


def test_thrust_direction_is_acceleration_minus_gravity(rng):
    """Inside the limits the thrust is h/g (a_sp - g e_z): coupled for any a_sp; decoupled (PX4's default
    MPC_ACC_DECOUPLE) the direction ignores a_z, so it holds for level acceleration and the vertical part always."""
    coupled = pc.Px4McParams(mpc_acc_decouple=False, mpc_thr_hover=rng.uniform(0.3, 0.6))
    g, h = coupled.one_g_m_s2, coupled.mpc_thr_hover
    checked = 0
    for _ in range(200):
        acc = rng.normal(scale=[3.0, 3.0, 2.0])
        expected = h / g * (acc - np.array([0.0, 0.0, g]))
        tilt = math.degrees(math.atan2(np.linalg.norm(expected[:2]), -expected[2]))
        if tilt > 44.0 or np.linalg.norm(expected) > 0.95 or -expected[2] < coupled.mpc_thr_min:
            continue
        checked += 1
        thrust = pc.acceleration_to_thrust_ned(acc, coupled)
        assert np.allclose(thrust, expected, atol=1e-12)
        level = np.array([acc[0], acc[1], 0.0])
        assert np.allclose(pc.acceleration_to_thrust_ned(level, DEFAULTS),
                           DEFAULTS.mpc_thr_hover / g * (level - [0.0, 0.0, g]), atol=1e-12)
        decoupled = pc.acceleration_to_thrust_ned(acc, pc.Px4McParams(mpc_thr_hover=h))
        assert decoupled[2] == pytest.approx(expected[2], abs=1e-12)
        assert decoupled[0] * acc[1] - decoupled[1] * acc[0] == pytest.approx(0.0, abs=1e-12)
        q_sp, collective = pc.thrust_to_attitude(thrust, 0.3)
        assert np.allclose(-collective * pc.quat_to_dcm(q_sp)[:, 2], thrust, atol=1e-12)
    assert checked > 50


@pytest.mark.parametrize("decouple", [True, False])
def test_tilt_and_thrust_limits_hold_for_any_acceleration(rng, decouple):
    params = pc.Px4McParams(mpc_acc_decouple=decouple, mpc_tiltmax_air_deg=rng.uniform(20.0, 60.0))
    for _ in range(300):
        acc = rng.normal(size=3) * rng.choice([1.0, 10.0, 100.0, 1e4])
        sp = pc.attitude_setpoint_from_acceleration(acc, rng.uniform(-math.pi, math.pi), params)
        thrust = sp.thrust_sp_ned
        assert math.degrees(math.atan2(np.linalg.norm(thrust[:2]), -thrust[2])) <= params.mpc_tiltmax_air_deg + 1e-9
        assert tilt_deg(sp.q_sp_frd_to_ned) <= params.mpc_tiltmax_air_deg + 1e-9
        assert params.mpc_thr_min - 1e-12 <= sp.collective_thrust <= params.mpc_thr_max + 1e-12


def test_limit_tilt_keeps_the_horizontal_direction(rng):
    for _ in range(50):
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        limited = pc.limit_tilt(v, np.array([0.0, 0.0, 1.0]), math.radians(30.0))
        angle = math.degrees(math.acos(min(1.0, limited[2])))
        assert angle == pytest.approx(min(30.0, math.degrees(math.acos(v[2]))), abs=1e-9)
        assert limited[0] * v[1] - limited[1] * v[0] == pytest.approx(0.0, abs=1e-12)
        assert np.linalg.norm(limited) == pytest.approx(1.0)


def test_body_z_to_attitude_has_the_axis_and_the_heading(rng):
    for _ in range(50):
        body_z = rng.normal(size=3)
        yaw = rng.uniform(-math.pi, math.pi)
        q = pc.body_z_to_attitude(body_z, yaw)
        dcm = pc.quat_to_dcm(q)
        assert np.allclose(dcm[:, 2], body_z / np.linalg.norm(body_z), atol=1e-12)
        assert np.allclose(dcm.T @ dcm, np.eye(3), atol=1e-12)
        heading = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        side = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        assert abs(dcm[:, 0] @ side) < 1e-12  # body x in the heading's vertical plane
        assert dcm[:, 0] @ heading > 0.0  # nose forward, upright or inverted


# --- the chain closed on the rigid body ----------------------------------------------------------------------

TOTAL_MASS_KG = 1.5  # vehicle 1.1 kg + load 0.4 kg
HOVER = 0.5


def fly(q_sp: np.ndarray, duration_s: float, dt_s: float, params: pc.Px4McParams = DEFAULTS,
        rotor_efficiency: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rigid body + rotors + PX4 chain at a fixed loop rate from level hover: times (s) and Euler angles (deg)."""
    t_max = qr.max_rotor_thrust_for(TOTAL_MASS_KG, HOVER, G)
    body = qr.QuadrotorParams(max_rotor_thrust_n=t_max)
    chain = pc.Px4AttitudeChain(params)
    state = qr.QuadrotorState.level(TOTAL_MASS_KG * G / 4)
    angles = []
    for _ in range(int(round(duration_s / dt_s))):
        out = chain.update(state.q_frd_to_ned, state.rates_frd_rad_s,
                           qr.angular_acceleration_frd_rad_s2(state, body), q_sp, HOVER, dt_s)
        thrusts = pc.motor_thrusts_n(out.allocation.motor_commands, t_max)
        if rotor_efficiency is not None:
            thrusts = thrusts * rotor_efficiency
        state = qr.step(state, thrusts, dt_s, body)
        angles.append(euler_deg(state.q_frd_to_ned))
    return dt_s * np.arange(1, len(angles) + 1), np.array(angles)


def linear_step_response(times: np.ndarray) -> np.ndarray:
    """Small-angle model of one roll/pitch axis: attitude P -> rate PID (D on omega_dot) -> rotor lag -> b/s^2.

    b = 2 L T_max / J is the angular acceleration of one unit of normalised torque (mix sqrt2/2 on four rotors
    at L/sqrt2). States: angle, rate, achieved torque a (a' = (u - a)/tau), integral z.
    """
    t_max = qr.max_rotor_thrust_for(TOTAL_MASS_KG, HOVER, G)
    body = qr.QuadrotorParams(max_rotor_thrust_n=t_max)
    b = 2 * body.arm_length_m * t_max / body.inertia_diag_kg_m2[0]
    tau = body.motor_time_constant_s
    kp, ki, kd, ka = DEFAULTS.mc_rollrate_p, DEFAULTS.mc_rollrate_i, DEFAULTS.mc_rollrate_d, DEFAULTS.mc_roll_p
    a = np.array([[0.0, 1.0, 0.0, 0.0],
                  [0.0, 0.0, b, 0.0],
                  [-kp * ka / tau, -kp / tau, -(1.0 + kd * b) / tau, 1.0 / tau],
                  [-ki * ka, -ki, 0.0, 0.0]])
    system = signal.StateSpace(a, [[0.0], [0.0], [kp * ka / tau], [ki * ka]], [[1.0, 0.0, 0.0, 0.0]], [[0.0]])
    return signal.step(system, T=np.concatenate([[0.0], times]))[1][1:]  # lsim starts the clock at T[0]


@pytest.mark.parametrize("axis", [0, 1])
def test_attitude_step_response_is_px4_like(axis):
    """10 deg roll (pitch) step with PX4's default gains on the SIH-like body (1.5 kg, hover at 50 %), 400 Hz.

    Measured: 90 % at 0.245 s, overshoot 17 %. The band: the rate loop's bandwidth is P b ~ 15 rad/s
    (b ~ 100 rad/s^2 per unit torque) and the attitude P is 6.5/s, a second-order-like loop with
    omega_n ~ 10 rad/s and zeta ~ 0.6 once the 50 ms rotor lag is in: rise times of 0.15-0.35 s and
    overshoot of 5-30 % are what those gains give on any reasonably sized quad (PX4's tuning guide expects
    an underdamped but quick step). The small-angle linear model of the same loop must agree closely.
    """
    step_deg = 10.0
    q_sp = pc.quat_from_euler(math.radians(step_deg) if axis == 0 else 0.0,
                              math.radians(step_deg) if axis == 1 else 0.0, 0.0)
    times, angles = fly(q_sp, 1.0, 0.0025)
    response = angles[:, axis]
    t90 = crossing_time_s(times, response, 0.9 * step_deg)
    overshoot = (response.max() - step_deg) / step_deg
    assert 0.15 <= t90 <= 0.35
    assert 0.05 <= overshoot <= 0.30
    assert np.max(np.abs(angles[:, 1 - axis])) < 1e-9 and np.max(np.abs(angles[:, 2])) < 1e-9  # no coupling
    linear = step_deg * linear_step_response(times)
    # the chain runs at 400 Hz against a continuous model: a few ms of sampling delay at most
    assert crossing_time_s(times, linear, 0.9 * step_deg) == pytest.approx(t90, abs=0.003)
    assert np.max(np.abs(response - linear)) < 0.03 * step_deg


def test_integrator_removes_steady_state_error_of_a_weak_rotor():
    """Front-right rotor at 90 %: a constant roll, pitch and yaw disturbance. With PX4's rate integrators the
    attitude error goes to zero; without them it stays (about 1 deg)."""
    weak = np.array([0.9, 1.0, 1.0, 1.0])
    q_sp = pc.quat_from_euler(math.radians(10.0), 0.0, 0.0)
    times, angles = fly(q_sp, 4.0, 0.004, rotor_efficiency=weak)
    error = angles - np.array([10.0, 0.0, 0.0])
    assert np.max(np.abs(error[-1, :2])) < 0.05
    at_2s = error[int(2.0 / 0.004) - 1]
    assert abs(error[-1, 2]) < 0.3 and abs(error[-1, 2]) < 0.6 * abs(at_2s[2])  # yaw (I = 0.1) still closing
    no_i = pc.Px4McParams(mc_rollrate_i=0.0, mc_pitchrate_i=0.0, mc_yawrate_i=0.0)
    _, angles_no_i = fly(q_sp, 1.5, 0.004, params=no_i, rotor_efficiency=weak)
    error_no_i = angles_no_i[-1] - np.array([10.0, 0.0, 0.0])
    assert np.all(np.abs(error_no_i) > 0.5)


def test_yaw_step_converges_without_tilting():
    times, angles = fly(pc.quat_from_euler(0.0, 0.0, math.radians(30.0)), 2.0, 0.004)
    assert np.max(np.abs(angles[:, :2])) < 1e-9
    assert crossing_time_s(times, angles[:, 2], 27.0) < 1.0
    assert angles[:, 2].max() < 30.5 and abs(angles[-1, 2] - 30.0) < 0.5
