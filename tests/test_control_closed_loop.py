"""The offline closed loop (84) on the paper's missions: the load tracks, the cable stays taut, the estimates
stay in their balls; without estimators it does not track; mismatch and turning winds still track; the
sampled (zero-order-hold) loop agrees with the continuous one; leaving the domain is a typed error."""

from __future__ import annotations

import bisect
import dataclasses
from collections.abc import Callable

import casadi as ca
from functools import partial

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import OptimizeResult

from offboard.control.controller import Controller, Gains
from offboard.sim import closed_loop
from offboard.kernel import mission, trajectory
from offboard.kernel.model import Params, dynamics, tension
from sim_bridge import scenario
from tests.conftest import random_state
from tests.test_sample import random_trajectory

BASELINE = "missions/paper/baseline.toml"


def rms_last(result: closed_loop.ClosedLoopResult, window_s: float = 20.0) -> float:
    keep = result.t_s >= result.t_s[-1] - window_s
    return float(np.sqrt(np.mean(result.error_m[keep] ** 2)))


def assert_in_balls(result: closed_loop.ClosedLoopResult, c: mission.ControllerConfig) -> None:
    for block, radius in enumerate((c.d_hat_bound, c.D_hat_bound, c.d_hat_bound, c.D_hat_bound)):
        assert np.linalg.norm(result.xi[:, 3 * block: 3 * block + 3], axis=1).max() <= radius * (1 + 1e-12)


@pytest.fixture(scope="module")
def baseline_120() -> closed_loop.ClosedLoopResult:
    seen: list[tuple[float, float]] = []
    result = closed_loop.simulate_continuous(mission.load(BASELINE), duration_s=120.0,
                                             progress=lambda t, err: seen.append((t, err)))
    assert [t for t, _ in seen] == pytest.approx(np.arange(1.0, 121.0))
    return result


def test_baseline_converges(baseline_120: closed_loop.ClosedLoopResult) -> None:
    r = baseline_120
    at_60 = r.t_s <= 60.0 + 1e-9
    sixty = dataclasses.replace(r, t_s=r.t_s[at_60], z=r.z[at_60], desired_m=r.desired_m[at_60])
    assert r.t_s.size == 12001 and r.t_s[1] == pytest.approx(0.01)
    assert rms_last(sixty) < 0.03 and sixty.error_m[-1] < 0.03
    assert r.error_m[-1] < sixty.error_m[-1]                      # still shrinking
    assert r.error_m[0] == pytest.approx(np.linalg.norm(r.z[0, :3] - r.desired_m[0]))
    assert r.tension_n.min() > 0.0
    assert_in_balls(r, mission.load(BASELINE).controller)
    np.testing.assert_allclose(r.d_true, np.array([0.2774687, 0.0, -0.2774687]) / 0.4)


def test_estimators_off_does_not_track(baseline_120: closed_loop.ClosedLoopResult) -> None:
    off = closed_loop.simulate_continuous(mission.load(BASELINE, ["controller.estimators=false"]))
    assert np.all(off.xi == 0.0)
    on_rms = rms_last(dataclasses.replace(baseline_120, t_s=baseline_120.t_s[:6001], z=baseline_120.z[:6001],
                                          desired_m=baseline_120.desired_m[:6001]))
    assert rms_last(off) >= 10 * on_rms and rms_last(off) > 1.0


@pytest.mark.parametrize("name", ["model_mismatch", "time_varying_wind"])
def test_robust_missions_still_track(name: str) -> None:
    m = mission.load(f"missions/paper/{name}.toml")
    r = closed_loop.simulate_continuous(m)
    assert rms_last(r) < 0.05
    assert r.tension_n.min() > 0.0
    assert_in_balls(r, m.controller)
    if name == "time_varying_wind":
        assert r.d_true is None
        assert np.ptp(np.linalg.norm(r.W_n, axis=1)) < 1e-12 and np.ptp(r.W_n[:, 0]) > 1e-3


@pytest.mark.slow
def test_sampled_loop_converges_to_the_continuous_one() -> None:
    """The zero-order hold delays the force by half a period on average: the gap to the continuous loop is
    millimetres at 250 Hz and shrinks in proportion to the period."""
    m = mission.load(BASELINE)
    cont = closed_loop.simulate_continuous(m, duration_s=8.0)
    gaps = []
    for rate in (250.0, 1000.0):
        zoh = closed_loop.simulate_sampled(m, rate, duration_s=8.0)
        assert zoh.t_s.size == int(8 * rate) + 1 and zoh.t_s[1] == pytest.approx(1 / rate)
        on_grid = np.searchsorted(zoh.t_s, cont.t_s - 1e-9)
        gaps.append(max(np.max(np.abs(zoh.z[on_grid] - cont.z)), np.max(np.abs(zoh.xi[on_grid] - cont.xi))))
        np.testing.assert_allclose(zoh.u[0], cont.u[0], rtol=1e-9)
    assert gaps[0] < 1e-2 and gaps[1] < gaps[0] / 3


def test_estimate_out_of_its_ball_is_a_domain_error() -> None:
    m = mission.load(BASELINE)
    xi0 = np.zeros(12)
    xi0[0] = 1.6                                                  # ||d_T|| > d_hat_bound = 1.5
    for simulate in (closed_loop.simulate_continuous, partial(closed_loop.simulate_sampled, rate_hz=100.0)):
        with pytest.raises(closed_loop.ControllerDomainError, match="d_T") as info:
            simulate(m, duration_s=1.0, xi0=xi0)
        assert info.value.t_s == 0.0 and info.value.result.t_s.size == 0


def test_divergent_sampled_loop_stops_with_the_samples_so_far() -> None:
    """At 1 Hz the held force destabilises the loop; the run ends with a typed error and the samples so far, not
    a traceback: the cable goes slack (the hybrid model), or its tension negative (the rigid model (4)), for
    longer than sim.max_slack_s, before the state diverges."""
    for cable in ("hybrid", "rigid"):
        with pytest.raises(closed_loop.CableSlackError) as slack:
            closed_loop.simulate_sampled(mission.load(BASELINE, [f"plant.cable_model={cable}"]), 1.0,
                                         duration_s=60.0)
        result = slack.value.result
        assert "slack" in slack.value.reason and slack.value.t_s < 60 and result.slack is not None
        assert 0 < result.t_s.size < 60 and result.t_s[-1] < slack.value.t_s


def test_plant_field_matches_offboard_model(rng: np.random.Generator) -> None:
    z, u, w, W, pl = (ca.SX.sym(n, k) for n, k in (("z", 12), ("u", 3), ("w", 3), ("W", 3), ("pl", 4)))
    f = ca.Function("f", [z, u, w, W, pl], [closed_loop.plant_field(z, u, w, W, pl)])
    params = Params(1.3, 0.5, 0.9)
    for _ in range(100):
        p, n = rng.normal(size=3), rng.normal(size=3)
        n /= np.linalg.norm(n)
        zz = np.concatenate([p, p + params.l * n, rng.normal(size=3), rng.normal(size=3)])
        uu, ww, WW = rng.normal(size=3) * 10, rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(np.asarray(f(zz, uu, ww, WW, [params.M, params.m, params.l, params.g])).ravel(),
                                   dynamics(params, zz, uu, ww, WW), atol=1e-12)


def test_sinusoidal_winds_follow_the_contract() -> None:
    m = mission.load("missions/paper/time_varying_wind.toml")
    winds, cfg = scenario.wind(m), m.wind
    for t in (0.0, 1.0, 2.5):
        w, W = winds.forces(t)
        s = np.array([2.0 + 0.1 * np.cos(t), 2.0 + 0.1 * np.sin(t), 1.0])
        np.testing.assert_allclose(W, np.linalg.norm(cfg.vehicle_force_n) * s / np.linalg.norm(s), rtol=1e-12)
        s = np.array([1.0 + 0.1 * np.cos(t), 0.1 * np.sin(t), -1.0])
        np.testing.assert_allclose(w, np.linalg.norm(cfg.load_force_n) * s / np.linalg.norm(s), rtol=1e-12)


@pytest.mark.parametrize("rate_hz", [None, pytest.param(250.0, marks=pytest.mark.slow)])
def test_fast_gain_set_tracks_to_millimetres(rate_hz: float | None) -> None:
    """The 'fast' set (every constraint of the paper kept, `slungload check` passes) brings the baseline's
    RMS error over the last 20 s below 5 mm, in continuous time and sampled at 250 Hz as the app runs."""
    m = mission.load(BASELINE, ["controller.gain_set=fast"])
    assert m.controller.k_dT == mission.GAIN_SETS["fast"]["k_dT"]
    r = closed_loop.simulate_continuous(m) if rate_hz is None else closed_loop.simulate_sampled(m, rate_hz)
    assert rms_last(r) < 0.005 and r.error_m[-1] < 0.005
    assert r.tension_n.min() > 0.0
    assert_in_balls(r, m.controller)


@pytest.mark.slow
def test_more_excitation_identifies_d_sooner() -> None:
    """Fig. 7i: the faster the figure-eight (period 12 -> 8 -> 6 s), the smaller ||d_T - d|| at 60 s."""
    errors = []
    for period in (12, 8, 6):
        r = closed_loop.simulate_continuous(mission.load(f"missions/paper/excitation_{period}s.toml"), duration_s=60.0)
        errors.append(float(np.linalg.norm(r.xi[-1, 0:3] - r.d_true)))
    assert errors[0] > errors[1] > errors[2]


def test_larger_v_bar_saturates_the_estimates_sooner() -> None:
    """Fig. 7j, large initial offset: with V_bar_1 = V_bar_2 = 200 the estimate d_T reaches 95 % of its ball
    before it does with 20, and with 2 it does not within the first 10 s (log' keeps it still far away)."""
    first = {}
    for v_bar in (2, 20, 200):
        m = mission.load(f"missions/paper/large_offset_vbar_{v_bar}.toml")
        r = closed_loop.simulate_continuous(m, duration_s=10.0)
        hit = np.linalg.norm(r.xi[:, 0:3], axis=1) >= 0.95 * m.controller.d_hat_bound
        first[v_bar] = float(r.t_s[np.argmax(hit)]) if hit.any() else np.inf
    assert first[200] < first[20] < 10.0 and first[2] == np.inf


@pytest.mark.parametrize("kind", ["hover", "circle", "lemniscate", "waypoints"])
def test_the_closed_loop_field_is_the_plant_closed_by_the_law(kind: str, rng: np.random.Generator) -> None:
    """F(t, y, q, ...) with the trajectory inside equals the plant (4) driven by the law at the trajectory's jet,
    and xi_dot, at random states, times and parameters (the waypoints' segment picked by bisection)."""
    gains = Gains.from_mission(mission.load(BASELINE))
    ctrl, params = Controller(gains), Params(1.2, 0.5, 1.1)
    field = closed_loop.closed_loop_functions(kind)[0]
    for _ in range(4):
        traj = random_trajectory(kind, rng)
        _, knots, rows = trajectory.symbolic_form(traj)
        for _ in range(20):
            t, z = rng.uniform(-2.0, 25.0), random_state(rng, Params(gains.M, gains.m, gains.l))
            xi, w, W = rng.uniform(-0.3, 0.3, size=12), rng.normal(size=3), rng.normal(size=3)
            u, xi_dot = ctrl.evaluate(z, xi, traj.jet(t, 4))
            want = np.concatenate([dynamics(params, z, u, w, W), xi_dot])
            got = np.asarray(field(t, np.concatenate([z, xi]), rows[bisect.bisect_right(knots, t)], w, W,
                                   gains.vector(), [params.M, params.m, params.l, params.g])).ravel()
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(want).max()))


def test_the_result_is_the_samples_recomputed_one_by_one() -> None:
    """The continuous run's u, tension and desired position, filled in for all samples at once, are those of
    the controller and (5) at each sample."""
    m = mission.load(BASELINE)
    r = closed_loop.simulate_continuous(m, duration_s=2.0)
    ctrl, traj, plant = Controller.from_mission(m), trajectory.from_mission(m.trajectory), mission.plant_params(m)
    for k in range(0, r.t_s.size, 7):
        jet = traj.jet(float(r.t_s[k]), 4)
        u, _ = ctrl.evaluate(r.z[k], r.xi[k], jet)
        np.testing.assert_allclose(r.u[k], u, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(r.desired_m[k], jet[0], rtol=1e-13)
        assert r.tension_n[k] == pytest.approx(float(tension(plant, r.z[k], u, r.w_n[k], r.W_n[k])), rel=1e-12)
    np.testing.assert_array_equal(r.w_n, np.tile(m.wind.load_force_n, (r.t_s.size, 1)))


Field = Callable[[float, np.ndarray], np.ndarray]


def _solve_ivp_reference(fun: Field, jac: Field | None, y0: np.ndarray, duration: float, t_eval: np.ndarray,
                         event: Callable[[float, np.ndarray], float], method: str, rtol: float,
                         atol: float) -> OptimizeResult:
    """solve_ivp with t_eval and one terminal event of direction -1: what closed_loop.integrate replaces."""
    def terminal(t: float, y: np.ndarray) -> float:
        return event(t, y)

    terminal.terminal, terminal.direction = True, -1  # type: ignore[attr-defined]
    extra = {"jac": jac} if jac is not None else {}
    return solve_ivp(fun, (0.0, duration), y0, method=method, t_eval=t_eval, events=terminal, rtol=rtol, atol=atol,
                     **extra)


@pytest.mark.parametrize("method", ["LSODA", "DOP853"])
def test_integrate_is_solve_ivp_step_for_step(method: str, rng: np.random.Generator) -> None:
    """On a damped oscillator from random states, with an event that fires (the position rises through a level)
    or not: the same samples, the same root and the state there as solve_ivp's, to the bit."""
    def fun(t: float, y: np.ndarray) -> np.ndarray:
        return np.array([y[1], -y[0] - 0.1 * y[1] + 0.3 * np.sin(2.0 * t)])

    def jac(t: float, y: np.ndarray) -> np.ndarray:
        return np.array([[0.0, 1.0], [-1.0, -0.1]])

    fired = []
    for _ in range(8):
        y0, level = rng.uniform(-1.0, 1.0, size=2), rng.uniform(0.05, 1.5)
        t_eval = np.arange(0.0, 20.0 + 1e-9, rng.uniform(0.01, 0.3))
        rtol, jacobian = 10 ** rng.uniform(-10, -5), jac if method == "LSODA" else None

        def event(t: float, y: np.ndarray, level: float = level) -> float:
            return float(level - y[0])

        want = _solve_ivp_reference(fun, jacobian, y0, 20.0, t_eval, event, method, rtol, 1e-10)
        extra = {} if jacobian is None else {"jac": jacobian}
        solver = closed_loop.solver_class(method)(fun, 0.0, y0, 20.0, rtol=rtol, atol=1e-10, **extra)
        got = closed_loop.integrate(solver, t_eval, event)
        np.testing.assert_array_equal(got.t, want.t)
        np.testing.assert_array_equal(got.y, want.y.T)
        assert got.failure is None
        if want.status == 1:
            assert got.t_event == want.t_events[0][0]
            np.testing.assert_array_equal(got.y_event, want.y_events[0][0])
        else:
            assert got.t_event is None and got.y_event is None and want.status == 0
        fired.append(want.status == 1)
    assert any(fired) and not all(fired), fired


def test_the_baseline_closed_loop_is_solve_ivps() -> None:
    """The continuous run's driver on the baseline's closed loop (LSODA, its Jacobian, the balls' event) gives
    solve_ivp's samples to the bit, and the field was evaluated as often."""
    m = mission.load(BASELINE)
    t_eval = np.arange(0.0, 6.0 + 1e-9, 1.0 / m.sim.sample_hz)
    field = closed_loop.ClosedLoopField.from_mission(m)
    got = closed_loop.integrate(field.solver(6.0, 1e-8, 1e-9, "LSODA"), t_eval, field.leaves_a_ball)
    evaluations = field.evaluations
    reference = closed_loop.ClosedLoopField.from_mission(m)
    want = _solve_ivp_reference(reference.rhs, reference.jacobian, reference.y0, 6.0, t_eval,
                                reference.leaves_a_ball, "LSODA", 1e-8, 1e-9)
    assert want.status == 0 and got.t_event is None and got.failure is None
    np.testing.assert_array_equal(got.t, want.t)
    np.testing.assert_array_equal(got.y, want.y.T)
    assert evaluations == reference.evaluations == want.nfev


def test_the_balls_event_is_the_smallest_margin(rng: np.random.Generator) -> None:
    """leaves_a_ball is min over the four estimates of (radius (1 + tolerance) - norm), the norms numpy's."""
    m = mission.load(BASELINE)
    field = closed_loop.ClosedLoopField.from_mission(m)
    radii = np.array(Gains.from_mission(m).ball_radii) * (1 + closed_loop.BALL_TOLERANCE)
    for _ in range(50):
        y = rng.normal(size=24) * rng.uniform(0.1, 3.0)
        want = float((radii - np.linalg.norm(y[12:24].reshape(4, 3), axis=1)).min())
        assert field.leaves_a_ball(0.0, y) == want
