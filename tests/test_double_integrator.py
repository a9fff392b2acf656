"""Remark 7.2: u_di stays in the ball of radius u_bar, V_di is positive definite with bounded sub-level
sets, W_di < 0 away from the origin, for beta below its bound."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from offboard.control.double_integrator import beta_bound, u_bar, u_di, v_di, w_di

e_sym, nu_sym = ca.SX.sym("e", 3), ca.SX.sym("nu", 3)
g_sym = ca.SX.sym("gains", 5)      # kp, sigma_p, kd, sigma_d, beta
kp, sp, kd, sd, beta = (g_sym[i] for i in range(5))
DI = ca.Function("di", [e_sym, nu_sym, g_sym],
                 [u_di(e_sym, nu_sym, kp, sp, kd, sd), v_di(e_sym, nu_sym, kp, sp, sd, beta),
                  w_di(e_sym, nu_sym, kp, sp, kd, sd, beta)])
GAIN_SETS = [(0.1, 4.0, 0.64, 0.5), (1.0, 1.0, 1.0, 1.0), (0.05, 10.0, 2.0, 0.2), (3.0, 0.2, 0.3, 2.0)]


def random_state(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    scale_e, scale_nu = rng.choice([1e-3, 0.1, 1.0, 10.0, 1e3], size=2)
    return rng.normal(size=3) * scale_e, rng.normal(size=3) * scale_nu


@pytest.mark.parametrize("gains", GAIN_SETS)
@pytest.mark.parametrize("beta_fraction", [0.05, 0.5, 0.99])
def test_lyapunov_properties(gains: tuple[float, float, float, float], beta_fraction: float) -> None:
    k_p, s_p, k_d, s_d = gains
    b = beta_fraction * beta_bound(k_p, k_d)
    bound = u_bar(k_p, s_p, k_d, s_d)
    rng = np.random.default_rng(7)
    for _ in range(2000):
        e, nu = random_state(rng)
        u, v, w = (np.asarray(o).ravel() for o in DI(e, nu, [k_p, s_p, k_d, s_d, b]))
        assert np.linalg.norm(u) < bound
        assert v[0] > 0.0 and w[0] < 0.0
        # V_di >= kp sp (sqrt(|e|^2 + sp^2) - sp) + |nu|^2 / 2 - beta sp sd: radially unbounded, so every
        # sub-level set is bounded.
        floor = k_p * s_p * (np.sqrt(e @ e + s_p**2) - s_p) + nu @ nu / 2 - b * s_p * s_d
        assert v[0] >= floor - 1e-12 * (1 + abs(floor))


def test_zero_at_the_origin() -> None:
    u, v, w = (np.asarray(o).ravel() for o in DI(np.zeros(3), np.zeros(3), [0.1, 4.0, 0.64, 0.5, 0.25]))
    assert np.all(u == 0) and v[0] == 0 and w[0] == 0


def test_sub_level_set_stays_inside_the_bound() -> None:
    """Every sampled state with V_di <= c lies within the radius the floor above gives."""
    k_p, s_p, k_d, s_d = GAIN_SETS[0]
    b, c = 0.25, 3.0
    radius_e = np.sqrt(((c + b * s_p * s_d) / (k_p * s_p) + s_p) ** 2 - s_p**2)
    radius_nu = np.sqrt(2 * (c + b * s_p * s_d))
    rng = np.random.default_rng(8)
    inside = 0
    for _ in range(5000):
        e = rng.uniform(0, 1.5) * radius_e * rng.normal(size=3) / np.sqrt(3)
        nu = rng.uniform(0, 1.5) * radius_nu * rng.normal(size=3) / np.sqrt(3)
        if float(DI(e, nu, [k_p, s_p, k_d, s_d, b])[1]) <= c:
            inside += 1
            assert np.linalg.norm(e) <= radius_e and np.linalg.norm(nu) <= radius_nu
    assert inside > 50
