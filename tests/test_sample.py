"""The compiled control sample against the composition it replaces (the trajectory's jet, Controller.step,
domain_reason), for every trajectory kind, on random states and random trajectory parameters; its domain codes,
its clip onto the balls, its interpreted fallback and the ControlPeriod built on it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from offboard.control import sample
from offboard.control.controller import Controller, Gains
from offboard.control.period import ControlPeriod, OutOfDomain, domain_reason
from offboard.kernel import mission, trajectory
from tests.conftest import random_state, random_unit

GAINS = Gains.from_mission(mission.load("missions/paper/baseline.toml"))
COMPILED = Controller(GAINS)
INTERPRETED = Controller(GAINS, compiled_law=False)


def random_trajectory(kind: str, rng: np.random.Generator) -> trajectory.Trajectory:
    """A trajectory of ``kind`` with random parameters."""
    center = rng.normal(scale=2.0, size=3)
    tilt = trajectory.rotation(1, rng.uniform(-0.6, 0.6)) @ trajectory.rotation(2, rng.uniform(-0.6, 0.6))
    radius, height, period = rng.uniform(0.5, 2.5), rng.uniform(-1.0, 1.0), rng.uniform(6.0, 20.0)
    if kind == "hover":
        return trajectory.Hover(center)
    if kind == "circle":
        return trajectory.Circle(center, tilt, radius, height, period)
    if kind == "lemniscate":
        return trajectory.Lemniscate(center, tilt, radius, height, period)
    times = np.cumsum(rng.uniform(1.5, 4.0, size=5))
    return trajectory.Waypoints(center + rng.normal(scale=1.5, size=(5, 3)), times)


def random_estimates(rng: np.random.Generator, inside: bool = True) -> np.ndarray:
    """xi with each estimate inside its ball (or anywhere up to twice its radius)."""
    scale = rng.uniform(0.0, 1.0 if inside else 2.0, size=4)
    return np.concatenate([s * r * random_unit(rng) for s, r in zip(scale, GAINS.ball_radii)])


def relative_gap(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


@pytest.mark.parametrize("kind", ["hover", "circle", "lemniscate", "waypoints"])
@pytest.mark.parametrize("ctrl", [COMPILED, INTERPRETED], ids=["compiled", "interpreted"])
def test_the_sample_is_the_composition(kind: str, ctrl: Controller, rng: np.random.Generator) -> None:
    """u, xi at t + dt and the jet equal trajectory.jet + Controller.step to ~1e-12 (the waypoints' segment
    polynomials round differently from the B-spline: ~1e-10), on random states, times and parameters."""
    tolerance = 1e-10 if kind == "waypoints" else 1e-12
    for _ in range(8):
        traj = random_trajectory(kind, rng)
        s = sample.Sample(ctrl, traj)
        assert s.compiled == ctrl.compiled
        for _ in range(25):
            t, dt = rng.uniform(-2.0, 25.0), rng.uniform(1e-3, 0.5)
            z, xi = random_state(rng), random_estimates(rng)
            assert s(t, z, xi, dt) == 0 and domain_reason(GAINS, z, xi) is None
            jet = traj.jet(t, 4)
            u, xi_next = ctrl.step(z, xi, jet, dt)
            assert relative_gap(s.jet, jet) <= 1e-12
            assert relative_gap(s.u, u) <= tolerance, (kind, t)
            assert relative_gap(s.xi_next, xi_next) <= tolerance, (kind, t)


def test_the_clip_keeps_every_estimate_in_its_ball(rng: np.random.Generator) -> None:
    """Large steps from the sphere's neighbourhood: every estimate at t + dt is in its closed ball."""
    s = sample.Sample(COMPILED, random_trajectory("lemniscate", rng))
    radii = np.array(GAINS.ball_radii)
    for _ in range(300):
        xi = np.concatenate([r * rng.uniform(0.9, 1.0) * random_unit(rng) for r in radii])
        assert s(rng.uniform(0, 20), random_state(rng), xi, rng.uniform(0.1, 5.0)) == 0
        assert np.all(np.linalg.norm(s.xi_next.reshape(4, 3), axis=1) <= radii * (1 + 1e-12))


def broken(rng: np.random.Generator, z: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(z, xi) with one way out of the domain chosen at random (or none)."""
    z, xi = z.copy(), xi.copy()
    way = rng.integers(5)
    if way == 0:
        (z if rng.random() < 0.5 else xi)[rng.integers(12)] = rng.choice([np.nan, np.inf, -np.inf])
    elif way == 1:
        z[3:6] = z[0:3] + rng.uniform(0, 1e-9) / np.sqrt(3)
    elif way == 2:
        xi = random_estimates(rng, inside=False)
    elif way == 3:  # just inside / just outside the tolerance of one ball
        k = rng.integers(4)
        xi[3 * k: 3 * k + 3] = random_unit(rng) * GAINS.ball_radii[k] * (1 + rng.choice([0.5e-6, 2e-6]))
    return z, xi


@pytest.mark.parametrize("estimators", [True, False])
def test_domain_codes_agree_with_domain_reason(estimators: bool, rng: np.random.Generator) -> None:
    """The code is nonzero exactly where domain_reason gives a reason, and ControlPeriod's OutOfDomain carries
    domain_reason's text; the estimates then stay as they were."""
    gains = dataclasses.replace(GAINS, estimators=estimators)
    ctrl = Controller(gains)
    traj = random_trajectory("circle", rng)
    s = sample.Sample(ctrl, traj)
    seen = set()
    for _ in range(400):
        z, xi = broken(rng, random_state(rng), random_estimates(rng))
        code, why = s(1.0, z, xi, 0.004), domain_reason(gains, z, xi)
        seen.add(int(code))
        assert (code == 0) == (why is None), (code, why)
        if why is None:
            continue
        assert sample.reason(code, gains.ball_radii, xi) == why
        control = ControlPeriod(ctrl, traj, xi)  # the estimates are zero without estimators
        before, why = control.xi.copy(), domain_reason(gains, z, control.xi)
        if why is None:
            continue
        with pytest.raises(OutOfDomain) as info:
            control(2.5, z, 0.004)
        assert info.value.reason == why and info.value.t == 2.5
        np.testing.assert_array_equal(control.xi, before)
    assert seen == ({0, 1, 2, 3, 4, 5, 6} if estimators else {0, 1, 2})


@pytest.mark.parametrize("kind", ["hover", "waypoints"])
def test_control_periods_equal_the_composition_and_own_their_arrays(kind: str, rng: np.random.Generator) -> None:
    """A run of periods through the compiled sample equals the composition period by period (the estimate
    carried over), and no period's arrays change when the next one runs."""
    traj = random_trajectory(kind, rng)
    control = ControlPeriod(COMPILED, traj)
    xi, kept = np.zeros(12), []
    for k in range(40):
        t, z = 0.25 * k - 1.0, random_state(rng)
        period = control(t, z, 0.05)
        u, xi_next = COMPILED.step(z, xi, traj.jet(t, 4), 0.05)
        np.testing.assert_array_equal(period.xi, xi)
        assert relative_gap(period.u, u) <= 1e-10 and relative_gap(control.xi, xi_next) <= 1e-10
        assert period.demand.command_enu_n is period.u and not period.demand.rate_enu_n_s.any()
        kept.append((period, period.u.copy(), period.xi.copy(), period.jet.copy()))
        xi = control.xi
    for period, u, xi_start, jet in kept:
        np.testing.assert_array_equal(period.u, u)
        np.testing.assert_array_equal(period.xi, xi_start)
        np.testing.assert_array_equal(period.jet, jet)


def test_the_carried_estimate_equals_the_estimate_passed_in(rng: np.random.Generator) -> None:
    """xi=None starts from the previous call's xi_next: a run mixing carried and passed estimates (and calls out
    of the domain) gives the same numbers bit for bit as a twin sample always passed its estimate."""
    traj = random_trajectory("lemniscate", rng)
    carried, passed = sample.Sample(COMPILED, traj), sample.Sample(COMPILED, traj)
    xi = random_estimates(rng)
    for k in range(200):
        t, dt, z = 0.01 * k, rng.choice([0.004, 0.02]), random_state(rng)
        if rng.random() < 0.1:  # a fresh estimate passed in, the state perhaps out of the domain
            z, xi = broken(rng, z, random_estimates(rng))
            given = xi
        else:
            given = None if k and rng.random() < 0.8 else xi
        code = carried(t, z, given, dt)
        assert passed(t, z, xi, dt) == code
        np.testing.assert_array_equal(carried.u, passed.u)
        np.testing.assert_array_equal(carried.xi_next, passed.xi_next)
        np.testing.assert_array_equal(carried.jet, passed.jet)
        xi = passed.xi_next.copy()


def test_a_control_period_takes_an_estimate_assigned_to_it(rng: np.random.Generator) -> None:
    """Assigning control.xi replaces the estimate the next period starts from; after an out-of-domain period
    the next one starts from the estimate kept; each period equals the composition (Controller.step)."""
    traj = random_trajectory("circle", rng)
    control, xi = ControlPeriod(COMPILED, traj), np.zeros(12)
    for k in range(60):
        t, z = 0.1 * k, random_state(rng)
        if k % 7 == 3:
            control.xi = xi = random_estimates(rng)
        if k % 11 == 5:
            bad = z.copy()
            bad[0] = np.nan
            with pytest.raises(OutOfDomain):
                control(t, bad, 0.004)
        period = control(t, z, 0.004)
        u, xi_next = COMPILED.step(z, xi, traj.jet(t, 4), 0.004)
        np.testing.assert_array_equal(period.xi, xi)
        assert relative_gap(period.u, u) <= 1e-10 and relative_gap(control.xi, xi_next) <= 1e-10
        xi = control.xi


def test_without_a_compiler_the_interpreted_sample_is_used(monkeypatch: pytest.MonkeyPatch, tmp_path,
                                                           rng: np.random.Generator) -> None:
    """No C compiler: the controller and its sample are interpreted, nothing is built, and a period still equals
    the composition."""
    monkeypatch.setenv("SLUNGLOAD_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-c-compiler")
    ctrl = Controller(GAINS)
    traj = random_trajectory("lemniscate", rng)
    control = ControlPeriod(ctrl, traj)
    assert not ctrl.compiled and not sample.Sample(ctrl, traj).compiled and not list(tmp_path.glob("*.so"))
    z = random_state(rng)
    period = control(3.0, z, 0.004)
    u, xi_next = ctrl.step(z, np.zeros(12), traj.jet(3.0, 4), 0.004)
    assert relative_gap(period.u, u) <= 1e-12 and relative_gap(control.xi, xi_next) <= 1e-12


@pytest.mark.parametrize("kind", ["hover", "circle", "lemniscate", "waypoints"])
def test_many_samples_at_once_equal_one_at_a_time(kind: str, rng: np.random.Generator) -> None:
    """evaluate_many (the offline loop's result, all samples in one call) gives each sample's u and jet exactly."""
    traj = random_trajectory(kind, rng)
    s = sample.Sample(COMPILED, traj)
    t = np.sort(rng.uniform(-2.0, 25.0, size=300))
    z = np.array([random_state(rng) for _ in t])
    xi = np.array([random_estimates(rng) for _ in t])
    u, jet = sample.evaluate_many(COMPILED, traj, t, z, xi)
    assert u.shape == (300, 3) and jet.shape == (5, 300, 3)
    for k in range(t.size):
        s(float(t[k]), z[k], xi[k], 0.0)
        np.testing.assert_array_equal(u[k], s.u)
        np.testing.assert_array_equal(jet[:, k], s.jet)


def test_the_compiled_jet_equals_the_interpreted_one(rng: np.random.Generator) -> None:
    """Preflight's compiled jet (a lemniscate given compiled_jet_function) is the interpreted one, over a grid as
    preflight's and at single times."""
    for _ in range(3):
        reference = random_trajectory("lemniscate", rng)
        assert isinstance(reference, trajectory.Lemniscate)
        fast = trajectory.Lemniscate(reference.parameters[0:3], reference.parameters[3:12].reshape(3, 3, order="F"),
                                     *reference.parameters[12:15], jet_functions=sample.compiled_jet_function)
        ts = np.linspace(-5.0, 30.0, 2001)
        for order in (0, 2, 4):
            np.testing.assert_allclose(fast.jet(ts, order), reference.jet(ts, order), rtol=1e-13, atol=1e-13)
            np.testing.assert_allclose(fast.jet(float(ts[7]), order), reference.jet(ts[7], order), rtol=1e-13,
                                       atol=1e-13)
