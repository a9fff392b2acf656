"""The controller on a multirotor (docs/inner_loop.md): the ``attitude`` output on the wire, u_dot of (82) by AD,
and step 7, the law's force through the inverse of the believed inner loop."""

from __future__ import annotations

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from offboard.control import compensation as comp
from offboard.control import law
from offboard.control.controller import Controller, Gains
from offboard.control.flatness import equilibrium
from offboard.control.period import ControlPeriod
from offboard.kernel import frames, inner_loop, mission, trajectory
from offboard.kernel.mavlink import px4, setpoints
from offboard.kernel.mavlink.codec import Codec, parse_datagram
from offboard.kernel.model import Params, disturbances, dynamics

PHYSICAL = Params(1.1, 0.4, 1.1)
BASELINE = "missions/paper/baseline.toml"


def unit(rng: np.random.Generator) -> np.ndarray:
    x = rng.normal(size=3)
    return x / np.linalg.norm(x)


def in_ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    return radius * rng.uniform() ** (1 / 3) * unit(rng)


def gains() -> Gains:
    return Gains(**mission.PAPER_GAINS, M=PHYSICAL.M, m=PHYSICAL.m, l=PHYSICAL.l)


def baseline_trajectory() -> trajectory.Trajectory:
    return trajectory.from_mission(mission.load(BASELINE).trajectory)


def random_point(rng: np.random.Generator, g: Gains, traj: trajectory.Trajectory,
                 scales: tuple[float, ...] = (0.01, 0.3, 2.0)) -> tuple[float, np.ndarray, np.ndarray]:
    """(t, z, xi): a state on (3a) near the desired path (errors of several scales), estimates in their balls."""
    t = float(rng.uniform(0, 12))
    jet = traj.jet(t, 1)
    n = unit(rng)
    n[2] = abs(n[2]) + 0.5
    n /= np.linalg.norm(n)
    p = jet[0] + rng.normal(size=3) * rng.choice(scales)
    v = jet[1] + rng.normal(size=3) * rng.choice(scales) / 2
    z = np.concatenate([p, p + PHYSICAL.l * n, v, v + PHYSICAL.l * np.cross(rng.normal(size=3) * 0.5, n)])
    xi = np.concatenate([in_ball(rng, g.d_bound), in_ball(rng, g.D_bound), in_ball(rng, g.d_hat_bound),
                         in_ball(rng, g.D_hat_bound)])
    return t, z, xi


def near_equilibrium(rng: np.random.Generator, g: Gains, traj: trajectory.Trajectory,
                     scale: float = 0.03) -> tuple[float, np.ndarray, np.ndarray]:
    """(t, z, xi): the equilibrium z_{*+}(t) of (7a) for the winds the estimates stand for, moved by up to a few
    centimetres (both bodies together: still on (3a)); the estimates in their balls."""
    t = float(rng.uniform(0, 12))
    xi = np.concatenate([in_ball(rng, g.d_bound), in_ball(rng, g.D_bound), in_ball(rng, g.d_hat_bound),
                         in_ball(rng, g.D_hat_bound)])
    z = equilibrium(traj, PHYSICAL, *comp.estimated_winds(xi, PHYSICAL), t)[0]
    shift, speed = rng.normal(size=3) * scale, rng.normal(size=3) * scale
    return t, z + np.concatenate([shift, shift, speed, speed]), xi


def inner(g: Gains, step: comp.Step7, compensate: bool = True) -> comp.InnerLoop:
    """An interpreted step 7 whose z_dot takes the winds the estimates stand for (no observer)."""
    return comp.InnerLoop(g, step, compensate, (g.M + g.m) * g.g, 0.0, compiled_law=False)


# ---- the attitude of a force, and its rate ----------------------------------------------------------------------

def test_tilt_body_rates_are_the_attitudes_derivative(rng: np.random.Generator) -> None:
    """omega of R_dot = R S(omega) along F + h F_dot, against a central difference of the tilt matrix."""
    for _ in range(300):
        force, rate, yaw, h = rng.normal(size=3) * 10, rng.normal(size=3) * 5, rng.uniform(-4, 4), 1e-6
        omega = setpoints.tilt_body_rates(force, rate, yaw)
        R = setpoints.tilt_matrix(force, yaw)
        ahead, behind = setpoints.tilt_matrix(force + h * rate, yaw), setpoints.tilt_matrix(force - h * rate, yaw)
        skew = R.T @ (ahead - behind) / (2 * h)
        np.testing.assert_allclose(omega, [skew[2, 1], skew[0, 2], skew[1, 0]], atol=1e-6 * (1 + np.abs(omega).max()))


# ---- u_dot by AD ------------------------------------------------------------------------------------------------

def test_model_field_is_offboard_models_dynamics(rng: np.random.Generator) -> None:
    z, u, w, W = (ca.SX.sym(n, k) for n, k in (("z", 12), ("u", 3), ("w", 3), ("W", 3)))
    prm = ca.SX.sym("prm", len(law.PARAM_NAMES))
    field = ca.Function("f", [z, u, w, W, prm], [comp.model_field(z, u, w, W, prm)])
    g = gains()
    for _ in range(50):
        zz, uu, ww, WW = rng.normal(size=12), rng.normal(size=3) * 10, rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(np.asarray(field(zz, uu, ww, WW, g.vector())).ravel(),
                                   dynamics(PHYSICAL, zz, uu, ww, WW), rtol=1e-12, atol=1e-12)


def closed_loop(ctrl: Controller, traj: trajectory.Trajectory):  # type: ignore[no-untyped-def]
    """y = (z, xi) under f = u, on (4) with the winds the estimates stand for at each instant (their rate is what
    u_dot's z_dot takes)."""
    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        u, xi_dot = ctrl.evaluate(y[:12], y[12:], traj.jet(t, 4))
        w, W = comp.estimated_winds(y[12:], PHYSICAL)
        return np.concatenate([dynamics(PHYSICAL, y[:12], u, w, W), xi_dot])
    return rhs


def test_u_dot_is_the_derivative_of_u_along_the_closed_loop(rng: np.random.Generator) -> None:
    """du/dt of (82) by AD (du/dt|_z,xi + du/dz z_dot + du/dxi xi_dot, z_dot of (4) with the belief and the
    estimates' winds) equals a central difference of u along the simulated closed-loop trajectory."""
    g, traj = gains(), baseline_trajectory()
    ctrl = Controller(g, compiled_law=False)
    step7 = inner(g, comp.Step7((0.2, 0.0, 0.0), (0.0, 0.0, 0.0), 5.0, 0.0, 0.0), compensate=False)
    rhs = closed_loop(ctrl, traj)
    h = 1e-4
    for _ in range(12):
        t, z, xi = random_point(rng, g, traj)
        y0 = np.concatenate([z, xi])
        sides = []
        for end in (t - h, t + h):
            sol = solve_ivp(rhs, (t, end), y0, method="DOP853", rtol=1e-12, atol=1e-12)
            y = sol.y[:, -1]
            sides.append(ctrl.evaluate(y[:12], y[12:], traj.jet(end, 4))[0])
        fd = (sides[1] - sides[0]) / (2 * h)
        u = ctrl.evaluate(z, xi, traj.jet(t, 4))[0]
        u_dot = step7.rate(z, xi, traj.jet(t, 5), u, *comp.estimated_winds(xi, PHYSICAL))[0]
        np.testing.assert_allclose(u_dot, fd, rtol=1e-5, atol=1e-5 * (1 + np.abs(fd).max()))


def test_higher_rates_of_u_are_its_derivatives_along_the_closed_loop(rng: np.random.Generator) -> None:
    """The second and third rates of u's direction and size (the lead of a higher-order inner loop), by AD along
    the closed loop with constant winds, against finite differences along the simulated trajectory."""
    g, traj = gains(), baseline_trajectory()
    ctrl = Controller(g, compiled_law=False)
    lead = ca.Function.deserialize(comp.lead_function().serialize())
    w, W = np.array([0.2774687, 0.0, -0.2774687]), np.array([0.7194, 0.7194, 0.3597])

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        u, xi_dot = ctrl.evaluate(y[:12], y[12:], traj.jet(t, 4))
        return np.concatenate([dynamics(PHYSICAL, y[:12], u, w, W), xi_dot])

    def parts(t: float, y: np.ndarray) -> np.ndarray:
        u = ctrl.evaluate(y[:12], y[12:], traj.jet(t, 4))[0]
        return np.concatenate([u / np.linalg.norm(u), [np.linalg.norm(u)]])

    h = 2.5e-4
    for _ in range(4):
        t, z, xi = random_point(rng, g, traj, (0.01, 0.1))
        y0 = np.concatenate([z, xi])
        offsets = np.arange(-3, 4) * h
        sol = solve_ivp(rhs, (t, t - 3 * h), y0, method="DOP853", rtol=1e-13, atol=1e-13, dense_output=True)
        ahead = solve_ivp(rhs, (t, t + 3 * h), y0, method="DOP853", rtol=1e-13, atol=1e-13, dense_output=True)
        f = np.array([parts(t + d, (sol if d < 0 else ahead).sol(t + d)) for d in offsets])  # f[3] at t
        second = (-f[1] + 16 * f[2] - 30 * f[3] + 16 * f[4] - f[5]) / (12 * h**2)           # O(h^4) stencils
        third = (f[0] - 8 * f[1] + 13 * f[2] - 13 * f[4] + 8 * f[5] - f[6]) / (8 * h**3)
        b2, b3, s2, s3 = (np.asarray(o).ravel() for o in lead(z, xi, traj.jet(t, 7).ravel(), g.vector(), w, W))
        for ad, fd in ((np.r_[b2, s2], second), (np.r_[b3, s3], third)):
            np.testing.assert_allclose(ad, fd, rtol=2e-3, atol=2e-3 * (1 + np.abs(fd).max()))


# ---- the attitude output on the wire ---------------------------------------------------------------------------

@pytest.mark.parametrize("compensate", [False, True])
def test_attitude_setpoint_on_the_wire(compensate: bool, rng: np.random.Generator) -> None:
    """vehicle.output = "attitude": SET_ATTITUDE_TARGET with mask 0, decoded by the codec from its bytes: the
    attitude's body -z axis along the commanded force at the mission's heading, the collective thrust ||force||
    over the believed largest collective thrust, and the body rates of u's attitude along u_dot."""
    m = mission.load(BASELINE, ["vehicle.output=attitude", "vehicle.yaw_deg=30",
                                f"controller.inner_loop_compensation={str(compensate).lower()}",
                                "plant.attitude_time_constant_s=0.15"])
    output = setpoints.output_mode(m)
    belief = inner_loop.belief(m)
    assert isinstance(output, setpoints.AttitudeOutput) and belief.max_collective_thrust_n == pytest.approx(40.0)
    ctrl = Controller.from_mission(m, compiled_law=False)
    traj = trajectory.from_mission(m.trajectory)
    app, bridge = Codec(m.link.system_id, m.link.component_id), Codec(255, 0)
    yaw_ned = frames.yaw_enu_to_ned(math.radians(30.0))
    for _ in range(40):
        t, z, xi = random_point(rng, ctrl.gains, traj)
        step7 = comp.InnerLoop.from_mission(m, ctrl.gains, compiled_law=False)
        period = ControlPeriod(ctrl, traj, xi, inner_loop=step7)(t, z, 0.004)
        d = period.demand
        assert np.any(d.command_enu_n != d.force_enu_n) == compensate
        msg, sent = output.setpoint(d, 123456 + int(1000 * t), (m.link.target_system, m.link.target_component))
        [decoded] = parse_datagram(bridge, app.frame(msg)).messages
        assert decoded.get_type() == "SET_ATTITUDE_TARGET" and decoded.type_mask == px4.ATTITUDE_RATES_THRUST_MASK == 0
        assert (decoded.target_system, decoded.target_component) == (m.link.target_system, m.link.target_component)
        q = np.array(decoded.q)
        direction = frames.ned_to_enu(frames.quaternion_to_matrix(q) @ np.array([0.0, 0.0, -1.0]))
        np.testing.assert_allclose(direction, d.command_enu_n / np.linalg.norm(d.command_enu_n), atol=1e-6)
        expected_q = setpoints.tilt_attitude(frames.enu_to_ned(d.command_enu_n), yaw_ned)
        assert min(np.abs(q - expected_q).max(), np.abs(q + expected_q).max()) < 1e-6
        assert decoded.thrust == pytest.approx(min(1.0, np.linalg.norm(d.command_enu_n) / 40.0), rel=1e-6)
        rates = setpoints.tilt_body_rates(frames.enu_to_ned(d.force_enu_n), frames.enu_to_ned(d.rate_enu_n_s), yaw_ned)
        np.testing.assert_allclose([decoded.body_roll_rate, decoded.body_pitch_rate, decoded.body_yaw_rate], rates,
                                   rtol=1e-6, atol=1e-6)
        assert np.any(rates != 0.0)
        np.testing.assert_allclose(sent.setpoint_ned, frames.enu_to_ned(d.command_enu_n))


# ---- step 7 on the known inner loop -----------------------------------------------------------------------------

def model_rate(b: np.ndarray, s: float, b_c: np.ndarray, s_c: float, step: comp.Step7) -> tuple[np.ndarray, float]:
    """The believed first-order inner loop, written out: b turns toward b_c along the great circle at the rate
    angle / tau_a (b_dot = angle / (tau_a sin angle) Pi(b) b_c), tau_s s_dot = s_c - s."""
    cos = float(np.clip(b @ b_c, -1.0, 1.0))
    angle = math.acos(cos)
    scale = 1.0 / step.tau_a if angle < 1e-12 else angle / (step.tau_a * math.sin(angle))
    b_dot = scale * (b_c - cos * b)
    return b_dot, (s_c - s) / step.tau_s if step.tau_s > 0 else 0.0


@pytest.mark.parametrize("tau_s", [0.0, 0.05])
def test_delivered_force_is_u_on_the_known_inner_loop(tau_s: float, rng: np.random.Generator) -> None:
    """Closed loop with the believed inner loop as the vehicle (gamma_f = inf): from a matched start the delivered
    force f = s b equals u to integration tolerance; from an unmatched one, with one decay rate k on both channels,
    the force error is e(0) exp(-k t) (e_dot = v - u_dot = -k e exactly: the inverse is exact)."""
    g, traj = gains(), baseline_trajectory()
    ctrl = Controller(g, compiled_law=False)
    for k, matched in ((None, True), (4.0, False)):
        k_a = 1.0 / 0.15 if k is None else k
        k_s = (1.0 / tau_s if tau_s > 0 else 0.0) if k is None else k
        step = comp.Step7((0.15, 0.0, 0.0), (tau_s, 0.0, 0.0), k_a, k_s, 0.0)
        step7 = inner(g, step)

        def forces(t: float, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
            z, xi, b = y[:12], y[12:24], y[24:27] / np.linalg.norm(y[24:27])
            u, xi_dot = ctrl.evaluate(z, xi, traj.jet(t, 4))
            b, s = comp.delivered_parts(u, b, y[27], step)
            return u, xi_dot, s, b, s * b

        def rhs(t: float, y: np.ndarray) -> np.ndarray:
            u, xi_dot, s, b, f = forces(t, y)
            w, W = comp.estimated_winds(y[12:24], PHYSICAL)
            u_dot, cross = step7.rate(y[:12], y[12:24], traj.jet(t, 5), f, w, W)
            inv = comp.invert(u, u_dot, cross, b, s, step)
            b_dot, s_dot = model_rate(b, s, inv.b_c, inv.s_c, step)
            return np.concatenate([dynamics(PHYSICAL, y[:12], f, w, W), xi_dot, b_dot, [s_dot]])

        t0, z, xi = near_equilibrium(rng, g, traj)   # inside the inverse's domain (lead < MAX_LEAD_RAD)
        u0 = ctrl.evaluate(z, xi, traj.jet(t0, 4))[0]
        b0, s0 = u0 / np.linalg.norm(u0), float(np.linalg.norm(u0))
        if not matched:
            b0 = b0 + 0.05 * np.cross(b0, unit(rng))
            b0, s0 = b0 / np.linalg.norm(b0), s0 * 1.03
        y0 = np.concatenate([z, xi, b0, [s0]])
        e0 = forces(t0, y0)[4] - u0
        times = t0 + np.linspace(0.0, 2.0, 21)
        sol = solve_ivp(rhs, (times[0], times[-1]), y0, method="DOP853", t_eval=times, rtol=1e-10, atol=1e-10)
        assert sol.success
        for t, y in zip(sol.t, sol.y.T):
            u, _, _, _, f = forces(t, y)
            if matched:
                np.testing.assert_allclose(f - u, 0.0, atol=1e-6)
            elif tau_s > 0:
                np.testing.assert_allclose(f - u, e0 * math.exp(-k * (t - t0)), atol=1e-5)  # type: ignore[operator]
            else:  # the thrust is set (s = <u, b>): e = -Pi(b) u is tangent, e_dot = -k e + (radial), so its size
                assert np.linalg.norm(f - u) == pytest.approx(np.linalg.norm(e0) * math.exp(-k * (t - t0)), abs=1e-6)
        assert matched or np.linalg.norm(e0) > 0.1


def step7_lyapunov(tau_s: float) -> ca.Function:
    """(V_7, W_6, grad_z, grad_xi, grad_jet, grad_y) of V_7 = V_6 + gamma_f/2 ||f - u||^2 at x6 = f_{6,t}(z, xi),
    with the delivered force's state y = (b, s) (f = s b) or y = b (tau_s = 0: f = <u, b> b)."""
    s6 = law.build()
    z, xi, jet = ca.SX.sym("z", 12), ca.SX.sym("xi", 12), ca.SX.sym("jet", 15)
    prm, d, D = ca.SX.sym("prm", len(law.PARAM_NAMES)), ca.SX.sym("d", 3), ca.SX.sym("D", 3)
    gamma = ca.SX.sym("gamma")
    y = ca.SX.sym("y", 4 if tau_s > 0 else 3)
    u = law.law_function()(z, xi, jet, prm)[0]
    b = y[0:3]
    f = y[3] * b if tau_s > 0 else ca.dot(u, b) * b
    args = {**law.canonical_from_physical(z, jet, prm), "d_T": xi[0:3], "D_T": xi[3:6], "d_tau": xi[6:9],
            "D_tau": xi[9:12]}
    inner6 = ca.Function("i6", [s6.x[k] for k in law.X6_BLOCKS] + [s6.d, s6.D, s6.prm], [s6.V[6], s6.W[6]])
    v6, w6 = inner6(*(args[k] for k in law.X6_BLOCKS), d, D, prm)
    v7 = v6 + gamma / 2 * ca.sumsqr(f - u)
    grads = [ca.gradient(v7, a) for a in (z, xi, jet, y)]
    return ca.Function("v7", [z, xi, jet, y, d, D, prm, gamma], [v7, w6, *grads])


@pytest.mark.parametrize("tau_s", [0.0, 0.05])
def test_step7_lyapunov_derivative_is_w7_and_non_positive(tau_s: float, rng: np.random.Generator) -> None:
    """On random states (slung load, estimates, delivered force off u), with the winds the estimates stand for
    (d = d_T, D = D_T), the believed inner loop as the vehicle and a finite gamma_f: dV_7/dt, the AD gradient of
    V_7 times the closed-loop field, equals W_7 = W_6 - gamma_f (k_s <e, b>^2 + k_a ||Pi(b) e||^2) <= 0."""
    g, traj = gains(), baseline_trajectory()
    ctrl = Controller(g, compiled_law=False)
    check = step7_lyapunov(tau_s)
    checked = 0
    for _ in range(80):
        gamma = float(rng.choice([0.05, 1.0, 20.0]))
        step = comp.Step7((float(rng.uniform(0.05, 0.3)), 0.0, 0.0), (tau_s, 0.0, 0.0), float(rng.uniform(1, 10)),
                          float(rng.uniform(1, 30)) if tau_s > 0 else 0.0, 1.0 / gamma)
        step7 = inner(g, step)
        t, z, xi = near_equilibrium(rng, g, traj, float(rng.choice([0.01, 0.1, 0.3])))
        d, D = xi[0:3], xi[3:6]   # the winds the estimates stand for are the true ones
        w, W = PHYSICAL.m * d, PHYSICAL.M * ((PHYSICAL.M + PHYSICAL.m) / PHYSICAL.M * D + d)
        np.testing.assert_allclose(disturbances(PHYSICAL, w, W), (d, D), atol=1e-12)
        jet6 = traj.jet(t, 5)
        u, xi_dot = ctrl.evaluate(z, xi, jet6)
        b = u / np.linalg.norm(u) + rng.normal(size=3) * rng.choice([0.01, 0.1])
        b /= np.linalg.norm(b)
        s = float(np.linalg.norm(u)) * rng.uniform(0.9, 1.1)
        b, s = comp.delivered_parts(u, b, s, step)
        f = s * b
        u_dot, cross = step7.rate(z, xi, jet6, f, w, W)
        inv = comp.invert(u, u_dot, cross, b, s, step)
        if step.tau_a * np.linalg.norm(inv.v - (inv.v @ b) * b) / s >= comp.MAX_LEAD_RAD:
            continue  # outside the inverse's domain: the lead is limited, f_dot = v does not hold
        checked += 1
        b_dot, s_dot = model_rate(b, s, inv.b_c, inv.s_c, step)
        y, y_dot = (np.r_[b, s], np.r_[b_dot, s_dot]) if tau_s > 0 else (b, b_dot)
        v7, w6, gz, gxi, gjet, gy = (np.asarray(o).ravel() for o in check(z, xi, jet6[:5].ravel(), y, d, D,
                                                                          g.vector(), gamma))
        dv7 = gz @ dynamics(PHYSICAL, z, f, w, W) + gxi @ xi_dot + gjet @ jet6[1:6].ravel() + gy @ y_dot
        e = f - u
        e_r = float(e @ b)
        w7 = float(w6[0]) - gamma * (step.k_s * e_r**2 + step.k_a * float(np.sum((e - e_r * b) ** 2)))
        assert dv7 == pytest.approx(w7, rel=1e-7, abs=1e-8)
        assert w7 <= 1e-10
    assert checked >= 60


# ---- the belief -------------------------------------------------------------------------------------------------

def test_inner_loop_belief_defaults_are_the_bridges() -> None:
    fully = inner_loop.belief(mission.load(BASELINE, ["plant.attitude_time_constant_s=0.2"]))
    assert not fully.compensation and fully.tilt_inverse_s == (0.2, 0.0, 0.0)
    assert fully.thrust_inverse_s == (0.0, 0.0, 0.0) and fully.max_collective_thrust_n == pytest.approx(40.0)
    quad_m = mission.load(BASELINE, ['vehicle.kind="quadrotor"'])
    quad = inner_loop.belief(quad_m)
    assert quad.compensation and quad.thrust_inverse_s == (0.05, 0.0, 0.0) and quad.hover_thrust == 0.5
    assert quad.max_collective_thrust_n == pytest.approx(1.5 * 9.81 / 0.5)
    # PX4's chain: the first moment is 1 / MC_ROLL_P whatever the rate loop; the band's fit leads a little less
    num, den = inner_loop.px4_tilt_response(quad_m)
    assert (den[-2] - num[-2]) / num[-1] == pytest.approx(1 / 6.5)
    assert quad.tilt_inverse_s == pytest.approx((0.1376, 0.01255, 0.000514), rel=2e-3)
    assert inner_loop.fit_inverse(np.array([1.0]), np.array([0.2, 1.0])) == pytest.approx((0.2, 0.0, 0.0), abs=1e-9)
    off = inner_loop.belief(dataclasses.replace(quad_m, controller=dataclasses.replace(
        quad_m.controller, inner_loop_compensation=False)))
    assert not off.compensation


def test_attitude_output_thrust_uses_the_believed_hover_thrust() -> None:
    m = mission.load(BASELINE, ["vehicle.output=attitude", "controller.model.hover_thrust=0.25"])
    output = setpoints.output_mode(m)
    assert isinstance(output, setpoints.AttitudeOutput)
    assert output.max_collective_thrust_n == pytest.approx(1.5 * 9.81 / 0.25)
