"""The bounded double-integrator law u_di and its Lyapunov function V_di of Remark 7.2 (Assumption 7.1).

u_di(e, nu) = -kp sat_sigma_p(e) - kd sat_sigma_d(nu), with sat_sigma(x) = sigma x / sqrt(sigma^2 + ||x||^2),
lies in the open ball of radius u_bar = kp sigma_p + kd sigma_d; V_di has compact sub-level sets and
W_di = d_1 V_di nu + d_2 V_di u_di < 0 away from the origin when 0 < beta < kd / (1 + kd^2 / (4 kp)).
"""

from __future__ import annotations

from typing import TypeVar

import casadi as ca

Expr = TypeVar("Expr", ca.SX, ca.MX)


def sat(x: Expr, sigma: Expr) -> Expr:
    """sat_sigma(x) = sigma (sigma^2 + ||x||^2)^(-1/2) x of Remark 7.2: smooth, ||sat_sigma(x)|| < sigma."""
    return sigma * x / ca.sqrt(sigma**2 + ca.dot(x, x))


def u_di(e: Expr, nu: Expr, kp: Expr, sigma_p: Expr, kd: Expr, sigma_d: Expr) -> Expr:
    """The bounded acceleration law of Remark 7.2 (35a), m/s^2."""
    return -kp * sat(e, sigma_p) - kd * sat(nu, sigma_d)


def v_di(e: Expr, nu: Expr, kp: Expr, sigma_p: Expr, sigma_d: Expr, beta: Expr) -> Expr:
    """The Lyapunov function V_di of Remark 7.2 (35b)."""
    return (kp * sigma_p * (ca.sqrt(ca.dot(e, e) + sigma_p**2) - sigma_p)
            + beta * ca.dot(sat(e, sigma_p), sat(nu, sigma_d)) + ca.dot(nu, nu) / 2.0)


def w_di(e: ca.SX, nu: ca.SX, kp: ca.SX, sigma_p: ca.SX, kd: ca.SX, sigma_d: ca.SX, beta: ca.SX) -> ca.SX:
    """W_di = d_1 V_di nu + d_2 V_di u_di of Assumption 7.1 (4), by AD; e and nu must be pure symbols."""
    v = v_di(e, nu, kp, sigma_p, sigma_d, beta)
    return ca.dot(ca.gradient(v, e), nu) + ca.dot(ca.gradient(v, nu), u_di(e, nu, kp, sigma_p, kd, sigma_d))


def u_bar(kp: float, sigma_p: float, kd: float, sigma_d: float) -> float:
    """u_bar = kp sigma_p + kd sigma_d, the bound on ||u_di|| (Remark 7.2)."""
    return kp * sigma_p + kd * sigma_d


def beta_bound(kp: float, kd: float) -> float:
    """The supremum kd / (1 + kd^2 / (4 kp)) of the admissible beta of Remark 7.2."""
    return kd / (1.0 + kd**2 / (4.0 * kp))
