"""The canonical form of Section IV-B: coordinates x = (e, nu, n, omega) of (8), the change of coordinates
phi_t (9) and its inverse, the input transformation nu_x (10), the canonical vector field X_{d,D} (13), and the
time-varying gravity g(t) of (14).

The unit vector is built as n = (P - p)/||P - p|| and omega = S(n)(V - v)/||P - p||; on the state space (3a),
||P - p|| = l and both equal (9), and off it (a controller whose l differs from the plant's) n stays a unit
vector (errata 14).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from offboard.kernel.model import E3, Params, split

Array = NDArray[np.float64]


def skew(x: Array) -> Array:
    """S(x): the matrix with S(x) y = x cross y (notation, footnote 2)."""
    return np.array([[0.0, -x[2], x[1]], [x[2], 0.0, -x[0]], [-x[1], x[0], 0.0]])


def perp(n: Array) -> Array:
    """Pi(n) = I - n n^T: the projection onto the plane orthogonal to the unit vector n."""
    return np.eye(3) - np.outer(n, n)


def gravity_jet(p_jet: Array, g: float) -> Array:
    """g(t) of (14) and its derivatives from the trajectory's jet (p_*, p_*', ...): rows g^(0), g^(1), ...,
    g^(k-2) with g^(i) = p_*^(i+2) + g e3 [i = 0]. Shape (k-1, 3) for a jet of k+1 rows (or (k-1, N, 3))."""
    out = np.array(p_jet[2:], dtype=float, copy=True)
    out[0] = out[0] + g * E3
    return out


def phi(z: Array, p0: Array, p1: Array) -> Array:
    """phi_t(z) of (9): the canonical state x = (e, nu, n, omega) for p_*(t) = p0 and p_*'(t) = p1."""
    p, P, v, V = split(z)
    r = P - p
    length = np.linalg.norm(r)
    n = r / length
    return np.concatenate([p - p0, v - p1, n, np.cross(n, V - v) / length])


def phi_inv(params: Params, x: Array, p0: Array, p1: Array) -> Array:
    """phi_t^-1(x) of (9) (as errata 10 corrects it): the physical state z = (p, P, v, V)."""
    e, nu, n, omega = x[0:3], x[3:6], x[6:9], x[9:12]
    p, v = e + p0, nu + p1
    return np.concatenate([p, p + params.l * n, v, v + params.l * np.cross(omega, n)])


def input_transform(params: Params, x: Array, T: float, tau: Array) -> Array:
    """nu_x(T, tau) of (10): the force u on the vehicle that realises the canonical inputs (T, tau).

    T has the units of an acceleration: the cable tension is m (T + <n, D>) (see (83))."""
    n, omega = x[6:9], x[9:12]
    M, m, l = params.M, params.m, params.l
    return ((m + M) * T - M * l * omega @ omega) * n - M * l * np.cross(n, tau)


def Phi(params: Params, n: Array) -> Array:  # noqa: N802 - the paper's symbol
    """Phi(n) of (12) = (M + m)/(M l) S(n)."""
    return (params.M + params.m) / (params.M * params.l) * skew(n)


def canonical_field(params: Params, x: Array, T: float, tau: Array, g0: Array, d: Array, D: Array) -> Array:
    """X_{d,D}(t, x, (T, tau)) of (13), with g0 = g(t) of (14) and the disturbances (d, D) of (11)."""
    nu, n, omega = x[3:6], x[6:9], x[9:12]
    nu_dot = (T + n @ D) * n - g0 + d
    omega_dot = perp(n) @ (tau + Phi(params, n) @ D)
    return np.concatenate([nu, nu_dot, np.cross(omega, n), omega_dot])
