"""The smooth projection operator of Remark 6.1 (with errata 2) and the function log_Vbar of the notation.

Everything here builds CasADi expressions (SX or MX), so that the law's exact derivatives, including the
projection's inside d omega_cl/dt (Remark 7.8), come from automatic differentiation.

The operator kept here is

    Proj(y, q_hat) = y - f(s) (a + sqrt(a^2 + delta^2)) / 2 * q_hat / q_tilde^2,
    a = <q_hat, y>,  s = (||q_hat||^2 - q_bar^2) / (q_tilde^2 - q_bar^2),

with f(x) = exp((x - 1) / x) for x > 0 and 0 otherwise: it leaves y alone inside the ball of radius q_bar
and, since f(1) = 1, points strictly inwards on the sphere of radius q_tilde, so that the closed ball of
radius q_tilde is invariant (errata 2: the printed argument of f and the last factor are misprints).
"""

from __future__ import annotations

from typing import TypeVar

import casadi as ca

Expr = TypeVar("Expr", ca.SX, ca.MX)


def smooth_step(x: Expr) -> Expr:
    """f of Remark 6.1: 0 for x <= 0 and exp((x - 1) / x) for x > 0, a C-infinity function.

    The exponent's argument is replaced by a safe value where x <= 0, so that the AD derivatives of the
    unused branch are never NaN (both branches of an if_else are evaluated)."""
    safe = ca.if_else(x > 0, x, 1.0)
    return ca.if_else(x > 0, ca.exp((safe - 1.0) / safe), 0.0)


def project(y: Expr, q_hat: Expr, q_bar: Expr, q_tilde: Expr, delta: Expr) -> Expr:
    """Proj_{q_bar, q_tilde}(y, q_hat) of (28a), Remark 6.1 with errata 2; y is the unprojected update."""
    a = ca.dot(q_hat, y)
    s = (ca.dot(q_hat, q_hat) - q_bar**2) / (q_tilde**2 - q_bar**2)
    return y - smooth_step(s) * (a + ca.sqrt(a**2 + delta**2)) / 2.0 * q_hat / q_tilde**2


def log_vbar(v: Expr, inv_vbar: Expr) -> Expr:
    """log_Vbar(v) = Vbar log(1 + v / Vbar) of the notation, parametrised by 1 / Vbar (0: Vbar = inf,
    log = identity), so that Vbar = inf is an ordinary parameter value."""
    safe = ca.if_else(inv_vbar > 0, inv_vbar, 1.0)
    return ca.if_else(inv_vbar > 0, ca.log1p(safe * v) / safe, v)


def dlog_vbar(v: Expr, inv_vbar: Expr) -> Expr:
    """log'_Vbar(v) = 1 / (1 + v / Vbar) (errata 3: not v / (1 + v / Vbar)); 1 when Vbar = inf."""
    return 1.0 / (1.0 + inv_vbar * v)
