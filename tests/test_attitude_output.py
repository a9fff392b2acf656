"""The quadrotor's compensated ``attitude`` output (docs/inner_loop.md, section 10): the rates law's body-rate
setpoint carried by an attitude, PX4's attitude P loop inverted; the inverse against the bridge's attitude
controller, the setpoint's bytes into the bridge's autopilot, PX4's rate setpoint over a flown period, and the
baseline's figure."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from scipy.integrate import solve_ivp

from offboard.control import compensation as comp
from offboard.control.controller import Controller
from offboard.fly.guard import SetpointGuard
from offboard.kernel import attitude_loop, frames, inner_loop, mission
from offboard.kernel.errors import BadInput
from offboard.kernel.mavlink import setpoints
from offboard.kernel.mavlink.codec import Codec, parse_datagram
from sim_bridge import px4_control as pc

ATTITUDE = "missions/quadrotor/attitude.toml"


def random_quaternion(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def px4(rng: np.random.Generator, weight: float, roll_pitch: tuple[float, float],
        yaw: tuple[float, float], limits_deg_s: tuple[float, float, float] = (220.0, 220.0, 200.0)) -> pc.Px4McParams:
    """PX4's attitude gains drawn at random (MC_ROLL_P, MC_PITCH_P in roll_pitch, MC_YAW_P in yaw) at the weight."""
    return pc.Px4McParams(mc_roll_p=rng.uniform(*roll_pitch), mc_pitch_p=rng.uniform(*roll_pitch),
                          mc_yaw_p=rng.uniform(*yaw), mc_yaw_weight=weight, mc_rollrate_max_deg_s=limits_deg_s[0],
                          mc_pitchrate_max_deg_s=limits_deg_s[1], mc_yawrate_max_deg_s=limits_deg_s[2])


# ---- the inverse ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("weight", [0.4, 1.0])
def test_inverse_is_exact_against_px4s_attitude_controller(weight: float, rng: np.random.Generator) -> None:
    """Any attitude, random wanted rates within MC_*RATE_MAX, random MC_ROLL_P and MC_PITCH_P (5..12) and MC_YAW_P
    (3..5; the domain holds every rate within the limits there): the bridge's PX4 attitude controller, given q and
    the inverse's setpoint, asks for the wanted rates to 1e-9 rad/s (measured: 5e-14), and the inverse asks for them
    unchanged."""
    for _ in range(2000):
        params = px4(rng, weight, (5.0, 12.0), (3.0, 5.0))
        q = random_quaternion(rng)
        wanted = rng.uniform(-1.0, 1.0, size=3) * params.rate_limits_rad_s
        q_sp, asked = attitude_loop.attitude_for_rates(q, wanted, params.attitude_p_gains, weight)
        np.testing.assert_allclose(asked, wanted, rtol=1e-15, atol=1e-15)   # unchanged (to the rounding of k v / k)
        assert np.linalg.norm(q_sp) == pytest.approx(1.0, abs=1e-12) and q_sp[0] >= 0
        np.testing.assert_allclose(pc.attitude_control(q, q_sp, params), wanted, rtol=0, atol=1e-9)


@pytest.mark.parametrize("weight", [0.0, 0.1, 0.4, 1.0])
def test_inverse_outside_its_domain_asks_for_less_along_the_same_direction(weight: float,
                                                                            rng: np.random.Generator) -> None:
    """Slow attitude gains (1..3) and rates up to 10 rad/s, no rate limit: where the wanted rates are beyond what
    an attitude setpoint can ask (an error rotation beyond 150 degrees, or a setpoint's twist beyond a half turn)
    the inverse scales them down, and PX4 asks for what it says to 1e-9; with a yaw weight below PX4's threshold
    the yaw error is not acted on, so the yaw rate asked for is zero."""
    scaled = 0
    for _ in range(1000):
        params = px4(rng, weight, (1.0, 3.0), (1.0, 3.0), (1e4, 1e4, 1e4))
        q = random_quaternion(rng)
        wanted = rng.normal(size=3) * 5.0
        q_sp, asked = attitude_loop.attitude_for_rates(q, wanted, params.attitude_p_gains, weight)
        np.testing.assert_allclose(pc.attitude_control(q, q_sp, params), asked, rtol=0, atol=1e-9)
        reachable = wanted.copy()
        if weight <= attitude_loop.YAW_WEIGHT_MIN:
            reachable[2] = 0.0
        scale = float(asked @ reachable) / float(reachable @ reachable)
        assert 0.0 < scale <= 1.0 + 1e-15
        np.testing.assert_allclose(asked, scale * reachable, rtol=1e-12, atol=1e-12)
        scaled += scale < 1.0 - 1e-12
    assert scaled > 100   # the domain's edges were reached


def test_a_setpoint_beyond_the_tilt_limit_asks_for_less_along_the_same_direction(rng: np.random.Generator) -> None:
    """Attitudes within 50 degrees of level, wanted rates up to the limits, a tilt limit of 60 degrees: the
    setpoint sent never tilts beyond it (unless the vehicle already does), PX4 asks for the rates the inverse
    says to 1e-9, those are the wanted ones scaled down along their direction, and the largest such scale to
    2^-29 (a little more would break the limit); within the limit nothing changes."""
    limit = math.radians(60.0)
    scaled = 0
    for _ in range(1000):
        params = px4(rng, 0.4, (5.0, 12.0), (3.0, 5.0))
        heading, tilt, direction = rng.uniform(-math.pi, math.pi), math.radians(rng.uniform(0.0, 50.0)), \
            rng.uniform(-math.pi, math.pi)
        yaw = np.array([math.cos(heading / 2), 0.0, 0.0, math.sin(heading / 2)])
        lean = np.array([math.cos(tilt / 2), math.sin(tilt / 2) * math.cos(direction),
                         math.sin(tilt / 2) * math.sin(direction), 0.0])
        q = frames.quat_multiply(yaw, lean)   # tilted by `tilt` from level, at any heading
        assert attitude_loop.tilt_rad(q) == pytest.approx(tilt, abs=1e-12)
        wanted = rng.uniform(-1.0, 1.0, size=3) * params.rate_limits_rad_s
        q_sp, asked = attitude_loop.attitude_within_tilt(q, wanted, params.attitude_p_gains, 0.4, limit)
        assert attitude_loop.tilt_rad(q_sp) <= limit + 1e-12
        np.testing.assert_allclose(pc.attitude_control(q, q_sp, params), asked, rtol=0, atol=1e-9)
        scale = float(asked @ wanted) / float(wanted @ wanted)
        np.testing.assert_allclose(asked, scale * wanted, rtol=1e-12, atol=1e-12)
        free, _ = attitude_loop.attitude_for_rates(q, wanted, params.attitude_p_gains, 0.4)
        if attitude_loop.tilt_rad(free) <= limit:
            assert scale == pytest.approx(1.0, abs=1e-15)
        else:
            scaled += 1
            beyond, _ = attitude_loop.attitude_for_rates(q, (scale + 2.0 ** -28) * wanted, params.attitude_p_gains,
                                                         0.4)
            assert attitude_loop.tilt_rad(beyond) > limit
    assert scaled > 50   # the limit was reached


def test_predicted_attitude_is_the_kinematics_to_second_order(rng: np.random.Generator) -> None:
    """q exp(theta / 2), theta = omega t + omega_dot t^2 / 2, against q_dot = q (0, omega + omega_dot t) / 2
    integrated: the error falls as t^3 (a ninth when t is a third)."""
    for _ in range(20):
        q, omega, omega_dot = random_quaternion(rng), rng.normal(size=3) * 2.0, rng.normal(size=3) * 30.0

        def rhs(t: float, y: np.ndarray) -> np.ndarray:
            return 0.5 * frames.quat_multiply(y, np.array([0.0, *(omega + omega_dot * t)]))

        errors = []
        for t in (0.006, 0.002):
            exact = solve_ivp(rhs, (0.0, t), q, rtol=1e-13, atol=1e-15).y[:, -1]
            errors.append(np.abs(comp.predicted_attitude(q, omega, omega_dot, t) - exact).max())
        assert errors[1] < errors[0] / 20.0 and errors[1] < 1e-7


def test_attitude_loop_rate_is_the_bridges() -> None:
    """The app's belief of how often the attitude loop runs in a held setpoint is the bridge's sub-step rate; at
    250 Hz its four runs are at 0, 1, 2 and 3 ms, their mean at 1.5 ms."""
    from sim_bridge import vehicle

    assert attitude_loop.ATTITUDE_LOOP_HZ == vehicle.RATE_LOOP_HZ
    assert attitude_loop.mean_run_time(0.004) == pytest.approx(0.0015, abs=1e-15)
    assert attitude_loop.mean_run_time(0.0005) == 0.0


# ---- which law, the wire, the guard -----------------------------------------------------------------------------

def test_the_quadrotors_compensated_attitude_output_flies_the_rates_law() -> None:
    """The quadrotor's attitude output with compensation is the rates law carrying an attitude; without it, and
    for the quadrotor's acceleration output and the fully actuated vehicle's attitude output, step 7 is kept; a
    zero believed rotor lag is refused naming the key."""
    m = mission.load(ATTITUDE)
    gains = Controller.from_mission(m, compiled_law=False).gains
    law = comp.inner_loop(m, gains, compiled_law=False)
    assert isinstance(law, comp.RateLoop) and law.attitude_output and law.compensate
    assert isinstance(comp.RateLoop.from_mission(mission.load("missions/quadrotor/rates.toml"), gains, False),
                      comp.RateLoop)
    for overrides in (["controller.inner_loop_compensation=false"], ["vehicle.output=acceleration"],
                      ["vehicle.kind=fully_actuated", "controller.inner_loop_compensation=true"]):
        assert isinstance(comp.inner_loop(mission.load(ATTITUDE, overrides), gains, False), comp.InnerLoop)
    with pytest.raises(BadInput, match="motor_time_constant_s"):
        comp.inner_loop(mission.load(ATTITUDE, ["vehicle.motor_time_constant_s=0"]), gains, False)


def test_check_refuses_a_zero_rotor_lag_where_the_attitude_carries_the_rates_law() -> None:
    """``slungload check`` says so before the law does: the compensated attitude output with a zero believed rotor
    lag is an error naming the key; uncompensated, the rate loop is not believed and nothing is refused."""
    from offboard import preflight

    keys = {f.key for f in preflight.check(mission.load(ATTITUDE, ["vehicle.motor_time_constant_s=0"])).errors}
    assert "vehicle.motor_time_constant_s" in keys
    uncompensated = ["vehicle.motor_time_constant_s=0", "controller.inner_loop_compensation=false"]
    assert "vehicle.motor_time_constant_s" not in {f.key for f in preflight.check(mission.load(ATTITUDE,
                                                                                               uncompensated)).errors}
    assert not preflight.check(mission.load(ATTITUDE)).errors


def test_inverted_attitude_on_the_wire_goes_into_the_bridges_attitude_loop() -> None:
    """A period of the attitude mission's law at a tilted, turning attitude: its demand carries the inverted
    attitude; the output's bytes are SET_ATTITUDE_TARGET with type mask 7 (body rates ignored: no yaw-rate
    feed-forward), that quaternion (float32) and the rates law's thrust over F_max; the bridge's autopilot takes
    them as an attitude setpoint with no yaw rate, and its PX4 attitude controller, at the attitude the law
    predicted for the period's mean run, asks for the law's rate setpoint (to float32)."""
    from sim_bridge import scenario
    from sim_bridge.vehicle import px4_params

    m = mission.load(ATTITUDE)
    ctrl = Controller.from_mission(m, compiled_law=False)
    law = comp.inner_loop(m, ctrl.gains, compiled_law=False)
    assert isinstance(law, comp.RateLoop)
    jet = np.zeros((8, 3))
    jet[0] = [7.0, 7.0, 7.0]   # hovering above the target, tilted and turning
    z = np.array([7.0, 7.0, 7.0, 7.0, 7.0, 8.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    q, omega = pc.quat_from_euler(0.2, -0.1, 0.3), np.array([0.3, -0.2, 0.1])
    demand, _ = law(0.0, z, np.zeros(12), jet, np.array([0.4, -0.3, 14.8]), 0.004, attitude=q, rates=omega)
    assert demand.attitude_frd_to_ned is not None and demand.body_rates_frd_rad_s is not None
    q_sp, rates_sp, thrust = demand.attitude_frd_to_ned, demand.body_rates_frd_rad_s, demand.collective_thrust_n
    assert thrust is not None
    output = setpoints.output_mode(m)
    assert isinstance(output, setpoints.AttitudeOutput)
    f_max = inner_loop.belief(m).max_collective_thrust_n
    app = Codec(m.link.system_id, m.link.component_id)
    msg, sent = output.setpoint(demand, 4242, (m.link.target_system, m.link.target_component))
    [decoded] = parse_datagram(Codec(255, 0), app.frame(msg)).messages
    assert decoded.get_type() == "SET_ATTITUDE_TARGET" and decoded.type_mask == setpoints.ATTITUDE_THRUST_MASK == 7
    assert not decoded.type_mask & mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
    np.testing.assert_allclose(decoded.q, q_sp, atol=1e-7)
    assert decoded.thrust == pytest.approx(thrust / f_max, rel=1e-6)
    np.testing.assert_allclose(sent.setpoint_ned, frames.enu_to_ned(demand.command_enu_n))
    autopilot = scenario.autopilot(m)
    autopilot.handle(decoded)
    command = autopilot.command
    assert command.q_wxyz is not None and command.rates_frd_rad_s is None and command.yaw_rate_rad_s == 0.0
    np.testing.assert_allclose(command.q_wxyz, q_sp, atol=1e-7)
    np.testing.assert_allclose(command.thrust_body, [0.0, 0.0, -thrust / f_max], rtol=1e-6)
    J = np.array(law.belief.inertia_kg_m2)
    omega_dot = -np.cross(omega, J * omega) / J   # the believed torque of the first period is zero
    q_mid = comp.predicted_attitude(q, omega, omega_dot, attitude_loop.mean_run_time(0.004))
    asked = pc.attitude_control(q_mid, command.q_wxyz, px4_params(m), command.yaw_rate_rad_s)
    np.testing.assert_allclose(asked, rates_sp, atol=1e-5)


def test_attitude_guard_checks_the_attitude_sent() -> None:
    """The setpoint guard on the inverted attitude: the collective thrust within F_max, and the thrust axis of the
    attitude sent (not the commanded force's) within vehicle.max_tilt_deg of the vertical."""
    m = mission.load(ATTITUDE)
    output = setpoints.output_mode(m)
    guard = SetpointGuard(m, output)
    f_max = inner_loop.belief(m).max_collective_thrust_n
    target = (m.link.target_system, m.link.target_component)
    force = np.array([0.0, 0.0, 15.0])

    def demand(roll_deg: float, thrust: float) -> setpoints.Demand:
        q_sp = pc.quat_from_euler(math.radians(roll_deg), 0.0, 0.0)
        return setpoints.Demand(force, np.zeros(3), thrust * force / 15.0, np.zeros(3), thrust, q_sp)

    sent = guard.setpoint(demand(20.0, 15.0), 1, target)
    assert not isinstance(sent, str)
    assert np.asarray(sent[0].q) == pytest.approx(pc.quat_from_euler(math.radians(20.0), 0.0, 0.0), abs=1e-7)
    tilted = m.vehicle.max_tilt_deg + 1.0
    assert "max_tilt_deg" in str(guard.setpoint(demand(tilted, 15.0), 1, target))
    assert "hover_thrust" in str(guard.setpoint(demand(0.0, f_max * 1.01), 1, target))


# ---- in flight ----------------------------------------------------------------------------------------------------

def test_px4s_rate_setpoint_over_a_period_is_the_rates_laws(monkeypatch: pytest.MonkeyPatch) -> None:
    """The first 1.5 s of the attitude baseline, sampled at 250 Hz on the bridge's emulated quadrotor (the 10 m
    initial offset: rates up to 220 deg/s): over each period the mean of PX4's rate setpoint, as the bridge's
    attitude controller computes it at each of its four 1 kHz runs while the attitude moves, is the rates law's
    omega_sp to 2e-4 rad/s, and to 1e-4 after the first 0.1 s (measured: 9.8e-5 while the rates fall from the
    limit, 5e-5 after 0.1 s, 3e-6 after 2 s). The residual is of second order in the period: the rate setpoint's
    curvature in time, about MC_ROLL_P |omega_dot|, times half the variance of the runs' times (1.25e-6 s^2):
    4e-4 rad/s at the 100 rad/s^2 of the first periods. Within a period the setpoint moves by up to 3e-2 rad/s;
    inverted at the period's start the mean misses by 1.4e-2, at its middle (2 ms, not the runs' 1.5 ms) by
    4.8e-3. Periods where a run reaches MC_*RATE_MAX are left out: PX4 clamps it, and the mean of clamped runs is
    not the law's."""
    from offboard.sim import closed_loop
    from sim_bridge import vehicle

    m = mission.load(ATTITUDE)
    wanted: list[np.ndarray] = []
    runs: list[np.ndarray] = []
    pairs: list[tuple[np.ndarray, np.ndarray]] = []
    law_call, attitude_control, step = comp.RateLoop.__call__, pc.attitude_control, vehicle.Quadrotor._step

    def law(self: comp.RateLoop, *args: object, **kwargs: object) -> object:
        out = law_call(self, *args, **kwargs)   # type: ignore[arg-type]
        wanted.append(self.rates_sp.copy())
        return out

    def controller(*args: object, **kwargs: object) -> np.ndarray:
        rates = attitude_control(*args, **kwargs)   # type: ignore[arg-type]
        runs.append(rates)
        return rates

    def flown(self: vehicle.Quadrotor, *args: object, **kwargs: object) -> None:
        runs.clear()
        step(self, *args, **kwargs)   # type: ignore[arg-type]
        if wanted:
            pairs.append((wanted.pop(0), np.array(runs)))

    monkeypatch.setattr(comp.RateLoop, "__call__", law)
    monkeypatch.setattr(pc, "attitude_control", controller)
    monkeypatch.setattr(vehicle.Quadrotor, "_step", flown)
    closed_loop.simulate_sampled(m, 250.0, duration_s=1.5)
    limits = np.radians([m.autopilot.mc_rollrate_max, m.autopilot.mc_pitchrate_max, m.autopilot.mc_yawrate_max])
    assert len(pairs) == 375 and all(r.shape == (4, 3) for _, r in pairs)
    free = [(k, w, r) for k, (w, r) in enumerate(pairs) if np.all(np.abs(r) < limits - 1e-12)]
    assert len(free) > 360
    errors = np.array([np.abs(r.mean(axis=0) - w).max() for _, w, r in free])
    after = np.array([k * 0.004 >= 0.1 for k, _, _ in free])
    assert errors.max() < 2e-4 and errors[after].max() < 1e-4
    assert max(np.ptp(r, axis=0).max() for _, _, r in free) > 100 * 2e-4


@pytest.mark.slow
def test_attitude_baseline_tracks_the_paper_target() -> None:
    """The paper's baseline on the quadrotor behind PX4's attitude loop, `paper` gains, 60 s sampled at 250 Hz on
    the bridge's emulated vehicle: the RMS error over the last 20 s is below 0.03 m (measured 0.0214 m, the rates
    output's figure) and the cable stays taut (measured lowest true tension 3.72 N)."""
    from offboard.sim import closed_loop

    result = closed_loop.simulate_sampled(mission.load(ATTITUDE), 250.0)
    error = np.linalg.norm(result.z[:, 0:3] - result.desired_m, axis=1)
    window = result.t_s >= result.t_s[-1] - 20.0
    assert result.t_s[-1] == pytest.approx(60.0)
    assert float(np.sqrt(np.mean(error[window] ** 2))) < 0.03
    assert float(np.min(result.tension_n)) > 3.0 and not np.any(result.slack)
