"""The canonical form: phi_t is a bijection between (3a) and (8), and (13) is the plant (4) in those coordinates."""

import casadi as ca
import numpy as np

from offboard.control.canonical import canonical_field, gravity_jet, input_transform, phi, phi_inv
from offboard.kernel.model import disturbances, dynamics
from tests.conftest import random_params, random_state, random_unit


def random_x(rng):
    n = random_unit(rng)
    omega = rng.normal(size=3)
    omega -= (omega @ n) * n
    return np.concatenate([rng.normal(size=3), rng.normal(size=3), n, omega])


def test_phi_and_its_inverse_are_inverse(rng):
    for _ in range(300):
        params = random_params(rng)
        p0, p1 = rng.normal(size=3), rng.normal(size=3)
        z = random_state(rng, params)
        assert np.allclose(phi_inv(params, phi(z, p0, p1), p0, p1), z, atol=1e-12)
        x = random_x(rng)
        assert np.allclose(phi(phi_inv(params, x, p0, p1), p0, p1), x, atol=1e-12)
        y = phi(z, p0, p1)
        assert abs(np.linalg.norm(y[6:9]) - 1) < 1e-12 and abs(y[6:9] @ y[9:12]) < 1e-12  # (8)


def _phi_time_derivative():
    """d/dt phi_t(z(t)) along any motion, by AD of (9) in z and in the trajectory's (p0, p1): independent of (13)."""
    z, p0, p1 = ca.SX.sym("z", 12), ca.SX.sym("p0", 3), ca.SX.sym("p1", 3)
    zdot, p2 = ca.SX.sym("zdot", 12), ca.SX.sym("p2", 3)
    r = z[3:6] - z[0:3]
    length = ca.norm_2(r)
    n = r / length
    x = ca.vertcat(z[0:3] - p0, z[6:9] - p1, n, ca.cross(n, z[9:12] - z[6:9]) / length)
    rate = ca.jtimes(x, ca.vertcat(z, p0, p1), ca.vertcat(zdot, p1, p2))
    return ca.Function("phi_dot", [z, zdot, p0, p1, p2], [rate])


def test_canonical_field_is_the_plant_pushed_through_phi(rng):
    phi_dot = _phi_time_derivative()
    for _ in range(300):
        params = random_params(rng)
        x = random_x(rng)
        jet = rng.normal(size=(3, 3))  # p_*, p_*', p_*''
        T, tau = rng.normal(scale=5), rng.normal(size=3)
        w, W = rng.normal(size=3), rng.normal(size=3)
        d, D = disturbances(params, w, W)
        z = phi_inv(params, x, jet[0], jet[1])
        u = input_transform(params, x, T, tau)
        pushed = np.asarray(phi_dot(z, dynamics(params, z, u, w, W), jet[0], jet[1], jet[2])).ravel()
        g0 = gravity_jet(np.vstack([jet, np.zeros((1, 3))]), params.g)[0]
        expected = canonical_field(params, x, T, tau, g0, d, D)
        # omega' of (13) lies in T_n S^2: compare on the tangent directions that the field defines
        assert np.allclose(pushed, expected, atol=1e-9), (pushed - expected)


def test_gravity_jet_of_eq_14():
    jet = np.arange(18.0).reshape(6, 3)
    g = gravity_jet(jet, 9.81)
    assert np.allclose(g[0], jet[2] + [0, 0, 9.81]) and np.allclose(g[1:], jet[3:])
