"""The six backstepping steps of Section VII and the complete law u_cl(t, z, xi) of (82), as CasADi graphs.

The canonical state x6 of (81) is kept as eleven 3-vectors of pure symbols (e, nu, g0, n, g1, d_T, D_T,
omega, g2, d_tau, D_tau); each step's law is an expression in them, and every derivative the paper asks for
(the feed-forward terms (46b) and (73b), the gradients of V_1 and V_2, the projection's derivative inside
d omega_2 / dt) is taken by CasADi's AD on that graph. The gains, bounds and the controller's belief of
(M, m, l) enter as one parameter vector (PARAM_NAMES), so one compiled library serves every mission.

Choices where the paper is ambiguous or misprinted (see docs/estimators.md and docs/errata.md):
- (73c) carries +gamma_omega^-1 S(n)^T log'(V_2) grad_n V_2 (errata 1); ``printed_73c=True`` builds the
  printed sign, for the negative test only.
- omega_2 uses d_hat_T_dot = Q_{delta,T} (errata 5); the step-6 gains are k_dtau, k_Dtau (errata 6).
- All four estimates are projected, D_hat_T included, as (67) does (errata 8).
- E_delta = -Pi(n) J and E_Delta = Pi(n) (Phi(n) - J n n^T), J = d omega_2 / d nu (the gap of (79)).
- Physical to canonical: n = (P - p) / ||P - p||, omega = S(n) (V - v) / ||P - p|| (errata 14, and (9) with
  errata 10); the input map (10) uses the controller's (M, m, l).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca

from offboard.control.double_integrator import u_di, v_di, w_di
from offboard.control.projection import dlog_vbar, log_vbar, project
from offboard.kernel.compiled import GRAPH_OPTIONS, stored

PARAM_NAMES: tuple[str, ...] = (
    "d_bound", "d_hat_bound", "D_bound", "D_hat_bound", "inv_V_bar_1", "inv_V_bar_2",
    "kp", "sigma_p", "kd", "sigma_d", "beta", "k_theta", "gamma_theta", "k_omega", "gamma_omega",
    "k_dT", "k_DT", "k_dtau", "k_Dtau", "proj_delta", "M", "m", "l", "g", "estimators",
)
# The canonical state x6 of (81), in this order; each block is a 3-vector.
X6_BLOCKS: tuple[str, ...] = ("e", "nu", "g0", "n", "g1", "d_T", "D_T", "omega", "g2", "d_tau", "D_tau")
# Which blocks make up x_k of step k (with the order above).
STEP_BLOCKS: dict[int, tuple[str, ...]] = {
    1: ("e", "nu", "g0"),
    2: ("e", "nu", "g0", "n", "g1"),
    3: ("e", "nu", "g0", "n", "g1", "d_T"),
    4: ("e", "nu", "g0", "n", "g1", "d_T", "D_T"),
    5: ("e", "nu", "g0", "n", "g1", "d_T", "D_T", "omega", "g2"),
    6: X6_BLOCKS,
}


def skew(x: ca.SX) -> ca.SX:
    """S(x) of the notation: S(x) y = x cross y."""
    return ca.vertcat(ca.horzcat(0, -x[2], x[1]), ca.horzcat(x[2], 0, -x[0]), ca.horzcat(-x[1], x[0], 0))


def proj_perp(n: ca.SX) -> ca.SX:
    """Pi(n) = I - n n^T of the notation."""
    return ca.SX.eye(3) - ca.mtimes(n, n.T)


@dataclass(frozen=True)
class SymbolicParams:
    """The parameter vector's entries as symbols, by name."""

    vector: ca.SX

    def __getattr__(self, name: str) -> ca.SX:
        if name in PARAM_NAMES:
            return self.vector[PARAM_NAMES.index(name)]
        raise AttributeError(name)

    def phi(self, n: ca.SX) -> ca.SX:
        """Phi(n) of (12) with the controller's (M, m, l)."""
        return (self.M + self.m) / (self.M * self.l) * skew(n)


@dataclass(frozen=True)
class Steps:
    """Every quantity of steps 1..6 as expressions in the pure symbols of x6, the true disturbances (d, D),
    g3 and the parameters. ``field[k]`` is the closed-loop field of x_k built from the canonical field (13)
    with that step's controls; ``V[k]``, ``W[k]`` the step's Lyapunov function and its claimed derivative."""

    x: dict[str, ca.SX]
    d: ca.SX
    D: ca.SX
    g3: ca.SX
    prm: ca.SX
    T_3: ca.SX
    tau_2: ca.SX
    xi_dot: ca.SX
    omega_2: ca.SX
    E_delta: ca.SX
    E_Delta: ca.SX
    V: dict[int, ca.SX]
    W: dict[int, ca.SX]
    field: dict[int, ca.SX]

    def state(self, k: int) -> ca.SX:
        """x_k as one column."""
        return ca.vertcat(*(self.x[b] for b in STEP_BLOCKS[k]))


def _step2(x: dict[str, ca.SX], p: SymbolicParams) -> ca.Function:
    """Steps 1-2 with a generic d and d_dot: T3d (36), n_cl (38a), omega_1 (46), V_2 (48), W_2 (49) and
    the gradients of V_2, as one Function of (x2, d, d_dot, D) so that later steps can substitute."""
    e, nu, g0, n, g1 = (x[b] for b in STEP_BLOCKS[2])
    d, d_dot = ca.SX.sym("d", 3), ca.SX.sym("d_dot", 3)
    x1 = ca.vertcat(e, nu, g0)
    ud = u_di(e, nu, p.kp, p.sigma_p, p.kd, p.sigma_d)
    v1 = v_di(e, nu, p.kp, p.sigma_p, p.sigma_d, p.beta)
    w1 = w_di(e, nu, p.kp, p.sigma_p, p.kd, p.sigma_d, p.beta)
    t3d = ud + g0 - d                                                       # (36)
    norm_t3d = ca.norm_2(t3d)
    n_cl = t3d / norm_t3d                                                   # (38a)
    x1_tilde = ca.vertcat(nu, ud - ca.mtimes(proj_perp(n), t3d), g1)        # (44)
    feed = (ca.jtimes(t3d, x1, x1_tilde) + ca.jtimes(t3d, d, d_dot)) / norm_t3d
    dlog1 = dlog_vbar(v1, p.inv_V_bar_1)
    omega_1 = (-p.k_theta * ca.mtimes(skew(n_cl), n)                        # (46a)
               + ca.mtimes(proj_perp(n), ca.mtimes(skew(n_cl), feed))       # (46b)
               + norm_t3d / p.gamma_theta * dlog1 * ca.mtimes(skew(n).T, ca.gradient(v1, nu)))  # (46c)
    v2 = log_vbar(v1, p.inv_V_bar_1) + p.gamma_theta * (1.0 - ca.dot(n, n_cl))       # (48)
    w2 = dlog1 * w1 - p.k_theta * p.gamma_theta * ca.sumsqr(ca.mtimes(skew(n), n_cl))  # (49)
    outputs = {"omega_1": omega_1, "V_1": v1, "V_2": v2, "W_2": w2, "grad_nu_V2": ca.gradient(v2, nu),
               "grad_n_V2": ca.gradient(v2, n), "T3d": t3d, "n_cl": n_cl}
    return ca.Function("step2", [e, nu, g0, n, g1, d, d_dot, p.vector], list(outputs.values()),
                       ["e", "nu", "g0", "n", "g1", "d", "d_dot", "prm"], list(outputs.keys()))


def _canonical(x: dict[str, ca.SX], T: ca.SX, d: ca.SX, D: ca.SX) -> tuple[ca.SX, ca.SX]:
    """e_dot and nu_dot of the canonical field (13) (the first rows, shared by every step)."""
    n = x["n"]
    return x["nu"], (T + ca.dot(n, D)) * n - x["g0"] + d


@lru_cache(maxsize=4)
def build(printed_73c: bool = False) -> Steps:
    """Build the whole backstepping graph once (cached). ``printed_73c`` flips (73c) to the paper's printed
    sign, for the negative test only."""
    x = {b: ca.SX.sym(b, 3) for b in X6_BLOCKS}
    d, D, g3 = ca.SX.sym("d", 3), ca.SX.sym("D", 3), ca.SX.sym("g3", 3)
    prm = ca.SX.sym("prm", len(PARAM_NAMES))
    p = SymbolicParams(prm)
    e, nu, g0, n, g1 = (x[b] for b in STEP_BLOCKS[2])
    d_T, D_T, omega, g2, d_tau, D_tau = (x[b] for b in X6_BLOCKS[5:])
    step2 = _step2(x, p)
    zero = ca.SX.zeros(3)
    pi_n = proj_perp(n)
    V: dict[int, ca.SX] = {}
    W: dict[int, ca.SX] = {}
    field: dict[int, ca.SX] = {}

    # Step 1 (39): V_1 = V_di, W_1 = W_di, closed with T^cl, n^cl (the x1 part only).
    V[1] = v_di(e, nu, p.kp, p.sigma_p, p.sigma_d, p.beta)
    W[1] = w_di(e, nu, p.kp, p.sigma_p, p.kd, p.sigma_d, p.beta)
    field[1] = ca.vertcat(nu, u_di(e, nu, p.kp, p.sigma_p, p.kd, p.sigma_d), g1)

    # Step 2 (47): d, D known; T_1 (42b), omega_1(x2, d, 0).
    s2 = step2(e=e, nu=nu, g0=g0, n=n, g1=g1, d=d, d_dot=zero, prm=prm)
    T_1 = ca.dot(n, s2["T3d"] - D)
    V[2], W[2] = s2["V_2"], s2["W_2"]
    field[2] = ca.vertcat(*_canonical(x, T_1, d, D), g1, ca.cross(s2["omega_1"], n), g2)

    # Step 3 (53), (56): d replaced by d_T, updated by Q_{delta,T} of (30) with Vbar = V_bar_2.
    h = step2(e=e, nu=nu, g0=g0, n=n, g1=g1, d=d_T, d_dot=zero, prm=prm)
    dlog2 = dlog_vbar(h["V_2"], p.inv_V_bar_2)
    q_dT_raw = p.k_dT * dlog2 * h["grad_nu_V2"]
    q_dT = project(q_dT_raw, d_T, p.d_bound, p.d_hat_bound, p.proj_delta)
    omega_2 = step2(e=e, nu=nu, g0=g0, n=n, g1=g1, d=d_T, d_dot=q_dT, prm=prm)["omega_1"]   # (53b)
    T_2 = ca.dot(n, h["T3d"] - D)                                                            # (53a)
    V[3] = log_vbar(h["V_2"], p.inv_V_bar_2) + ca.sumsqr(d - d_T) / (2 * p.k_dT)
    W[3] = dlog2 * h["W_2"] - ca.dot(d - d_T, q_dT - q_dT_raw) / p.k_dT
    field[3] = ca.vertcat(*_canonical(x, T_2, d, D), g1, ca.cross(omega_2, n), g2, q_dT)

    # Step 4 (62), (67): D replaced by D_T, updated by Q_{Delta,T} with Vbar = inf, projected (errata 8).
    q_DT_raw = p.k_DT * ca.dot(n, dlog2 * h["grad_nu_V2"]) * n
    q_DT = project(q_DT_raw, D_T, p.D_bound, p.D_hat_bound, p.proj_delta)
    T_3 = ca.dot(n, h["T3d"] - D_T)                                                          # (62)
    V[4] = V[3] + ca.sumsqr(D - D_T) / (2 * p.k_DT)
    W[4] = W[3] - ca.dot(D - D_T, q_DT - q_DT_raw) / p.k_DT
    field[4] = ca.vertcat(*_canonical(x, T_3, d, D), g1, ca.cross(omega_2, n), g2, q_dT, q_DT)

    # Step 5 (73): angular acceleration law tau_1(x5, d, D), affine in (d, D).
    x3 = ca.vertcat(e, nu, g0, n, g1, d_T)
    sign = -1.0 if printed_73c else 1.0

    def tau_1(d_: ca.SX, D_: ca.SX) -> ca.SX:
        x3_dot = ca.vertcat(*_canonical(x, T_3, d_, D_), g1, ca.cross(omega, n), g2, q_dT)
        return (-p.k_omega * (omega - omega_2)                                               # (73a)
                + ca.mtimes(pi_n, ca.jtimes(omega_2, x3, x3_dot))                            # (73b)
                + sign / p.gamma_omega * dlog2 * ca.mtimes(pi_n, ca.mtimes(skew(n).T, h["grad_n_V2"]))  # (73c)
                - ca.mtimes(pi_n, ca.mtimes(p.phi(n), D_)))                                  # (73d)

    def omega_dot(tau: ca.SX) -> ca.SX:
        return ca.mtimes(pi_n, tau + ca.mtimes(p.phi(n), D))                                 # (13)

    base5 = ca.vertcat(*_canonical(x, T_3, d, D), g1, ca.cross(omega, n), g2, q_dT, q_DT)
    V[5] = V[4] + p.gamma_omega / 2 * ca.sumsqr(omega - omega_2)                             # (75a)
    W[5] = W[4] - p.k_omega * p.gamma_omega * ca.sumsqr(omega - omega_2)                     # (75b)
    field[5] = ca.vertcat(base5, omega_dot(tau_1(d, D)), g3)

    # Step 6 (78)-(80): (d, D) in tau_1 replaced by (d_tau, D_tau); E_delta, E_Delta of (79).
    tau_2 = tau_1(d_tau, D_tau)                                                              # (78)
    jac = ca.jacobian(omega_2, nu)
    E_delta = -ca.mtimes(pi_n, jac)
    E_Delta = ca.mtimes(pi_n, p.phi(n) - ca.mtimes(jac, ca.mtimes(n, n.T)))
    grad_omega = p.gamma_omega * (omega - omega_2)
    q_dtau_raw = p.k_dtau * ca.mtimes(E_delta.T, grad_omega)
    q_Dtau_raw = p.k_Dtau * ca.mtimes(E_Delta.T, grad_omega)
    q_dtau = project(q_dtau_raw, d_tau, p.d_bound, p.d_hat_bound, p.proj_delta)             # (80)
    q_Dtau = project(q_Dtau_raw, D_tau, p.D_bound, p.D_hat_bound, p.proj_delta)
    V[6] = V[5] + ca.sumsqr(d - d_tau) / (2 * p.k_dtau) + ca.sumsqr(D - D_tau) / (2 * p.k_Dtau)
    W[6] = (W[5] - ca.dot(d - d_tau, q_dtau - q_dtau_raw) / p.k_dtau
            - ca.dot(D - D_tau, q_Dtau - q_Dtau_raw) / p.k_Dtau)
    field[6] = ca.vertcat(base5, omega_dot(tau_2), g3, q_dtau, q_Dtau)

    xi_dot = p.estimators * ca.vertcat(q_dT, q_DT, q_dtau, q_Dtau)
    return Steps(x=x, d=d, D=D, g3=g3, prm=prm, T_3=T_3, tau_2=tau_2, xi_dot=xi_dot, omega_2=omega_2,
                 E_delta=E_delta, E_Delta=E_Delta, V=V, W=W, field=field)


def canonical_from_physical(z: ca.SX, jet: ca.SX, prm: ca.SX) -> dict[str, ca.SX]:
    """(e, nu, n, omega) = phi_t(z) of (9) and g^0, g^1, g^2 of (14), from z = (p, P, v, V) and the jet
    (p_*, p_*', p_*'', p_*''', p_*'''') stacked as 15 numbers; n and omega with ||P - p||, not l."""
    p_, P_, v_, V_ = z[0:3], z[3:6], z[6:9], z[9:12]
    jets = [jet[3 * i: 3 * i + 3] for i in range(5)]
    r = P_ - p_
    length = ca.norm_2(r)
    n = r / length
    g = SymbolicParams(prm).g
    return {"e": p_ - jets[0], "nu": v_ - jets[1], "n": n, "omega": ca.cross(n, V_ - v_) / length,
            "g0": jets[2] + g * ca.DM([0, 0, 1]), "g1": jets[3], "g2": jets[4]}


def input_map(n: ca.SX, omega: ca.SX, T: ca.SX, tau: ca.SX, prm: ca.SX) -> ca.SX:
    """nu_x(T, tau) of (10) with the controller's (M, m, l): the vehicle's force, N."""
    p = SymbolicParams(prm)
    return ((p.m + p.M) * T - p.M * p.l * ca.dot(omega, omega)) * n - p.M * p.l * ca.cross(n, tau)


@lru_cache(maxsize=4)
@stored
def law_function(printed_73c: bool = False) -> ca.Function:
    """u_cl(t, z, xi) of (82) and xi_dot (Fig. 6) as one CasADi Function of (z[12], xi[12], jet[15],
    prm[len(PARAM_NAMES)]) -> (u[3], xi_dot[12])."""
    s = build(printed_73c)
    z, xi = ca.SX.sym("z", 12), ca.SX.sym("xi", 12)
    jet, prm = ca.SX.sym("jet", 15), ca.SX.sym("prm", len(PARAM_NAMES))
    canon = canonical_from_physical(z, jet, prm)
    est = {"d_T": xi[0:3], "D_T": xi[3:6], "d_tau": xi[6:9], "D_tau": xi[9:12]}
    inner = ca.Function("inner", [s.x[b] for b in X6_BLOCKS] + [s.prm], [s.T_3, s.tau_2, s.xi_dot])
    args = {**canon, **est}
    T_3, tau_2, xi_dot = inner(*(args[b] for b in X6_BLOCKS), prm)
    u = input_map(canon["n"], canon["omega"], T_3, tau_2, prm)                            # (82)
    return ca.Function("u_cl", [z, xi, jet, prm], [u, xi_dot], ["z", "xi", "jet", "prm"], ["u", "xi_dot"],
                       GRAPH_OPTIONS)


@lru_cache(maxsize=1)
@stored
def lyapunov_function() -> ca.Function:
    """V_6 of (80) at x6 = f_{6,t}(z, xi) of (81) for the true disturbances (d, D): (z[12], xi[12], jet[15],
    d[3], D[3], prm) -> V6. Computable where the truth is known (a simulation, the SITL with constant winds)."""
    s = build(False)
    z, xi = ca.SX.sym("z", 12), ca.SX.sym("xi", 12)
    jet, prm = ca.SX.sym("jet", 15), ca.SX.sym("prm", len(PARAM_NAMES))
    d, D = ca.SX.sym("d", 3), ca.SX.sym("D", 3)
    args = {**canonical_from_physical(z, jet, prm), "d_T": xi[0:3], "D_T": xi[3:6], "d_tau": xi[6:9],
            "D_tau": xi[9:12]}
    inner = ca.Function("inner", [s.x[b] for b in X6_BLOCKS] + [s.d, s.D, s.prm], [s.V[6]])
    return ca.Function("V6", [z, xi, jet, d, D, prm], [inner(*(args[b] for b in X6_BLOCKS), d, D, prm)],
                       ["z", "xi", "jet", "d", "D", "prm"], ["V6"])
