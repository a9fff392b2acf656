"""Flatness (7): the equilibrium trajectories satisfy (4), and the tension along them is +-||a(t)||."""

import numpy as np
import pytest

from offboard.control.flatness import equilibrium, feasibility
from offboard.kernel.model import E3, constraint, dynamics, tension
from tests.conftest import PAPER, random_params
from tests.test_trajectory import TRAJECTORIES, central_difference


@pytest.mark.parametrize("name", ["lemniscate", "lemniscate_fast", "circle", "waypoints"])
@pytest.mark.parametrize("sign", [+1, -1])
def test_equilibria_satisfy_the_dynamics(name, sign, rng):
    traj = TRAJECTORIES[name]
    for _ in range(10):
        params = random_params(rng)
        w = rng.normal(scale=0.2 * params.m * params.g, size=3)
        W = rng.normal(scale=0.2 * params.M * params.g, size=3)
        t = rng.uniform(0.2, 9.8)
        z, u = equilibrium(traj, params, w, W, t, sign)
        assert np.allclose(constraint(params, z), 0.0, atol=1e-10)
        zdot = central_difference(lambda s: equilibrium(traj, params, w, W, s, sign)[0], t, 1e-3)
        assert np.allclose(dynamics(params, z, u, w, W), zdot, atol=1e-5), (name, sign)
        a = params.m * traj.jet(t, 2)[2] + params.m * params.g * E3 - w
        assert np.isclose(tension(params, z, u, w, W), sign * np.linalg.norm(a), atol=1e-9)


def test_hover_equilibrium_input():
    traj = TRAJECTORIES["circle"].__class__(np.zeros(3), np.eye(3), 0.0, 0.0, 1.0)
    w, W = np.array([0.1, 0.2, -0.1]), np.array([0.3, -0.2, 0.1])
    _, u = equilibrium(traj, PAPER, w, W, 0.3)
    assert np.allclose(u, (PAPER.M + PAPER.m) * PAPER.g * E3 - (W + w))


@pytest.mark.slow
def test_feasibility_of_the_papers_lemniscate():
    feas = feasibility(TRAJECTORIES["lemniscate"], PAPER, np.array([0.2774687, 0, -0.2774687]), 60.0)
    ts = np.linspace(0, 12, 400001)
    brute = np.linalg.norm(TRAJECTORIES["lemniscate"].jet(ts, 2)[2] + PAPER.g * E3, axis=-1).min()
    assert feas.inf_gravity_m_s2 <= brute + 1e-12 and brute - feas.inf_gravity_m_s2 < 1e-6
    assert round(feas.inf_gravity_m_s2, 3) == 8.784
    assert feas.margin_16c(1.2) == pytest.approx(feas.inf_gravity_m_s2 - 1.2)
