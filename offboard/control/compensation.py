"""Step 7: the law's force through the vehicle's inner loop (docs/inner_loop.md).

The law u_cl of (82) is designed for a force that appears at once (footnote 1 of the paper). A multirotor
delivers f = s b: the collective thrust s along its body's -z axis b, each lagging its command through the inner
loop that :mod:`offboard.kernel.inner_loop` describes (the controller's belief: per channel the coefficients of
1/H(s) ~ 1 + a1 s + a2 s^2 + a3 s^3; tau_a = a1 of the tilt, tau_s = a1 of the thrust). Remark 7.19 asks for
more backstepping steps through the attitude dynamics; this module takes one such step on the delivered force:
with e = f - u and a first-order inner loop (tau_a: b turns toward b_c along the great circle at the rate
angle / tau_a; tau_s: tau_s s_dot = s_c - s),

    V_7 = V_6 + gamma_f / 2 ||e||^2,
    f_dot = v := u_dot - k_s <e, b> b - k_a Pi(b) e - gamma_f^-1 B(z)^T grad_z V_6,
    W_7 = W_6 - gamma_f (k_s <e, b>^2 + k_a ||Pi(b) e||^2) <= 0,

where u_dot is the derivative of (82) along the closed loop (exact, by AD: du/dt = du/dt|_z,xi + du/dz z_dot +
du/dxi xi_dot, z_dot of the model (4) with the controller's belief, the delivered force and the winds),
B(z) = dz_dot/du of (4)-(5), and (k_a, k_s) the rates at which the force error decays. The command (b_c, s_c)
that makes the believed first-order inner loop deliver f_dot = v exactly is its inverse (:func:`invert`). With
gamma_f = inf (the default) the cross term vanishes and e obeys e_dot = -K e: from a matched start the delivered
force is u at every instant, and the paper's analysis (Theorem 7.20, the taut cable (83)) applies unchanged;
with the defaults k_a = 1/tau_a, k_s = 1/tau_s the command does not depend on the estimate of the delivered
force to first order (it reduces to f_c = u + tau u_dot on each channel).

u_dot must be taken along the loop the vehicle flies, with the delivered force in z_dot: along the ideal loop
(f = u) the force error feeds back through du/dz B with a gain tau ||du/dV|| / M of about 2, and the closed loop
linearised at hover has an eigenvalue of +4.7 /s (docs/inner_loop.md).

A higher-order belief (a2 or a3 set: PX4's attitude and rate loops, relative degree 3; the quadrotor's
``acceleration`` output) is inverted by feed-forward instead: the command is u's direction turned by
a1 b_u' + a2 b_u'' + a3 b_u''' (tangent part) and its size ||u|| + a1 s_u' + a2 s_u'' + a3 s_u''',
b_u = u / ||u||, s_u = ||u||, their rates exact by AD along the closed loop with f = u (:func:`lead_function`;
p_* up to its 7th derivative). The loop's own derivatives would need the chain's inner states (f, f_dot,
f_ddot); this inverse is approximate and has no W_7 (docs/inner_loop.md: linearised at hover it is stable where
the first-order inverse is not).

The winds in z_dot: the law's estimates do not determine them (Remark 7.14; D_T learns D only along the cable),
and u is steep in the vehicle's velocity, so z_dot is taken with the winds an :class:`AccelerationObserver`
fits to the measured accelerations (``controller.acceleration_observer_rate_1_s``; 0: the winds the estimates
d_T, D_T stand for). The delivered force is estimated from the measured attitude where the caller passes it
(the direction b) and from the believed thrust response run on the commands sent (s); without an attitude the
believed tilt response is run too. The vehicle starts level at hover (the bridge's vehicles do, and a
multirotor waits level for OFFBOARD).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from offboard.control import law
from offboard.kernel import compiled
from offboard.control.controller import Gains
from offboard.kernel import frames
from offboard.kernel import inner_loop as belief_mod
from offboard.kernel.attitude_loop import attitude_within_tilt, mean_run_time
from offboard.kernel.errors import BadInput
from offboard.kernel.mavlink.setpoints import Demand
from offboard.kernel.mission import Mission
from offboard.kernel.model import E3, Params, dynamics

Array = NDArray[np.float64]
# The lead turns the commanded direction at most this far from the delivered one (the model's domain: a
# geodesic first-order response is defined for angles below pi; beyond a right angle no multirotor follows it).
MAX_LEAD_RAD = math.pi / 4
JET_ROWS = 8  # p_*, .., p_*^(7): the lead's third rate of u needs them


def estimated_winds(xi: Array, belief: Params) -> tuple[Array, Array]:
    """The winds (w on the load, W on the vehicle) that the estimates d_T, D_T stand for: (11) inverted with the
    controller's (M, m): w = m d_T, W = M ((M + m)/M D_T + d_T) (as the app's predicted tension (5) does)."""
    M, m = belief.M, belief.m
    d_T, D_T = np.asarray(xi[0:3], dtype=float), np.asarray(xi[3:6], dtype=float)
    return m * d_T, M * ((M + m) / M * D_T + d_T)


class AccelerationObserver:
    """The winds (w, W) of (4) fitted to the bodies' measured accelerations: the estimator u_dot needs.

    The law's own estimates do not determine the winds: d_T learns d only as far as tracking needs it and D_T only
    along the cable (Remark 7.14, errata 13), and u_cl (82) is steep in the vehicle's velocity (the cable's angular
    velocity loop (73a)), so z_dot with their winds makes u_dot wrong by several N/s (docs/inner_loop.md). Over
    each sample interval the mean acceleration of load and vehicle is measured as the change of their velocities,
    and the winds theta = (w, W) are corrected so that the model's acceleration at the interval's midpoint with
    the interval's delivered force moves toward it at ``rate_1_s``: theta += min(1, rate dt) G^+ (a_measured -
    a_model(theta)), G = d a_model / d theta (the model (4) is affine in the winds; G^+ its pseudo-inverse:
    along the cable only w + W is seen, the rest is left as it is). The fitted acceleration error decays as
    exp(-rate t); with constant winds the estimate converges where the cable turns.
    """

    def __init__(self, belief: Params, rate_1_s: float) -> None:
        self.belief, self.rate = belief, rate_1_s
        self.theta = np.zeros(6)
        self._previous: tuple[float, Array] | None = None   # (t, z) of the last sample

    def accelerations(self, z: Array, f: Array, theta: Array) -> Array:
        """(v_dot, V_dot) of (4) with the controller's belief for the force f and the winds theta = (w, W)."""
        return dynamics(self.belief, z, f, theta[0:3], theta[3:6])[6:12]

    def update(self, t: float, z: Array, f_interval: Array | None) -> None:
        """The sample z at t; f_interval the mean delivered force over the interval since the previous sample
        (None at the first)."""
        if self._previous is not None and f_interval is not None and self.rate > 0:
            t0, z0 = self._previous
            dt = t - t0
            if dt > 0:
                mid = 0.5 * (z0 + z)
                measured = (z[6:12] - z0[6:12]) / dt
                base = self.accelerations(mid, f_interval, np.zeros(6))
                g = np.column_stack([self.accelerations(mid, f_interval, unit) - base for unit in np.eye(6)])
                residual = measured - (base + g @ self.theta)
                self.theta = self.theta + min(1.0, self.rate * dt) * (np.linalg.pinv(g, rcond=1e-6) @ residual)
        self._previous = (t, np.array(z, dtype=float))

    @property
    def winds(self) -> tuple[Array, Array]:
        return self.theta[0:3].copy(), self.theta[3:6].copy()


def model_field(z: ca.SX, u: ca.SX, w: ca.SX, W: ca.SX, prm: ca.SX) -> ca.SX:
    """The vector field (4) with the tension (5) (errata 9 layout) and the controller's (M, m, l, g): z_dot for the
    vehicle's force u and the winds (w, W), N. The same equations as offboard.kernel.model.dynamics (tested)."""
    p = law.SymbolicParams(prm)
    M, m, l, g = p.M, p.m, p.l, p.g
    r, dv = z[3:6] - z[0:3], z[9:12] - z[6:9]
    n = r / l
    T = ca.dot((m * u + m * W - M * w) / (m + M), n) + m * M * ca.sumsqr(dv) / ((m + M) * l)
    e3 = ca.DM([0.0, 0.0, 1.0])
    return ca.vertcat(z[6:9], z[9:12], T / m * n - g * e3 + w / m, u / M - T / M * n - g * e3 + W / M)


def v6_of_state(z: ca.SX, xi: ca.SX, jet: ca.SX, d: ca.SX, D: ca.SX, prm: ca.SX) -> ca.SX:
    """V_6 of (80) at x6 = f_{6,t}(z, xi) of (81) for the disturbances (d, D); jet = (p_*, .., p_*'''') (15)."""
    s = law.build()
    args = {**law.canonical_from_physical(z, jet, prm), "d_T": xi[0:3], "D_T": xi[3:6], "d_tau": xi[6:9],
            "D_tau": xi[9:12]}
    inner = ca.Function("v6_inner", [s.x[b] for b in law.X6_BLOCKS] + [s.d, s.D, s.prm], [s.V[6]])
    return inner(*(args[b] for b in law.X6_BLOCKS), d, D, prm)


def _symbols() -> tuple[ca.SX, ...]:
    return (ca.SX.sym("z", 12), ca.SX.sym("xi", 12), ca.SX.sym("jet", 3 * JET_ROWS),
            ca.SX.sym("prm", len(law.PARAM_NAMES)), ca.SX.sym("w", 3), ca.SX.sym("W", 3))


@lru_cache(maxsize=1)
@compiled.stored
def rate_function() -> ca.Function:
    """(z[12], xi[12], jet[24], prm, f[3], w[3], W[3]) -> (u_dot[3], cross[3]): the derivative of u_cl (82) along
    the closed loop with the delivered force f and the winds (w, W) (z_dot of (4) with the controller's belief,
    xi_dot of the law, the jet (p_*, .., p_*^(7); rows 0..5 used) advancing in time), and B(z)^T grad_z V_6 with
    B = dz_dot/du.

    grad_z V_6 does not depend on the true (d, D): they enter V_6 only through the estimators' error terms
    ||d - d_T||^2 etc., which are free of z (V_3, V_4, V_6 of (56), (66), (80)); zeros are passed for them.
    """
    z, xi, jet, prm, w, W = _symbols()
    f = ca.SX.sym("f", 3)
    u, xi_dot = law.law_function()(z, xi, jet[0:15], prm)
    z_dot = model_field(z, f, w, W, prm)
    u_dot = ca.jtimes(u, ca.vertcat(z, xi, jet[0:15]), ca.vertcat(z_dot, xi_dot, jet[3:18]))
    v6 = v6_of_state(z, xi, jet[0:15], ca.SX.zeros(3), ca.SX.zeros(3), prm)
    cross = ca.mtimes(ca.jacobian(z_dot, f).T, ca.gradient(v6, z))
    return ca.Function("u_rate", [z, xi, jet, prm, f, w, W], [u_dot, cross],
                       ["z", "xi", "jet", "prm", "f", "w", "W"], ["u_dot", "cross"])


@lru_cache(maxsize=1)
@compiled.stored
def lead_function() -> ca.Function:
    """(z, xi, jet[24], prm, w, W) -> (b_ddot[3], b_dddot[3], s_ddot, s_dddot): the second and third rates of
    u's direction b_u = u/||u|| and size s_u = ||u|| along the closed loop with f = u (Lie derivatives of the
    closed-loop field (4), xi_dot, with the jet advancing: p_* up to its 7th derivative), exact by AD."""
    z, xi, jet, prm, w, W = _symbols()
    u, xi_dot = law.law_function()(z, xi, jet[0:15], prm)
    state = ca.vertcat(z, xi, jet[0:21])
    rate = ca.vertcat(model_field(z, u, w, W, prm), xi_dot, jet[3:24])

    def lie(e: ca.SX) -> ca.SX:
        return ca.jtimes(e, state, rate)

    s = ca.norm_2(u)
    b = u / s
    b2, s2 = lie(lie(b)), lie(lie(s))
    return ca.Function("u_lead", [z, xi, jet, prm, w, W], [b2, lie(b2), s2, lie(s2)],
                       ["z", "xi", "jet", "prm", "w", "W"], ["b_ddot", "b_dddot", "s_ddot", "s_dddot"])


@dataclass(frozen=True)
class Step7:
    """Step 7's constants: the inner loop's coefficients per channel (a1 = tau: 0 is a channel that follows its
    command at once), the decay rates of the force error (1/s) and 1/gamma_f (0: no cross term)."""

    tilt: tuple[float, float, float]
    thrust: tuple[float, float, float]
    k_a: float
    k_s: float
    inv_gamma_f: float

    @property
    def tau_a(self) -> float:
        return self.tilt[0]

    @property
    def tau_s(self) -> float:
        return self.thrust[0]

    @property
    def higher_order(self) -> bool:
        return any(c != 0.0 for c in (*self.tilt[1:], *self.thrust[1:]))

    @classmethod
    def from_mission(cls, m: Mission) -> Step7:
        b = belief_mod.belief(m)
        c = m.controller
        tau_a, tau_s = b.attitude_time_constant_s, b.thrust_time_constant_s
        k_a = c.k_f if c.k_f is not None else (1.0 / tau_a if tau_a > 0 else 0.0)
        k_s = c.k_f if c.k_f is not None else (1.0 / tau_s if tau_s > 0 else 0.0)
        return cls(b.tilt_inverse_s, b.thrust_inverse_s, k_a, k_s, 0.0 if math.isinf(c.gamma_f) else 1.0 / c.gamma_f)


@dataclass(frozen=True)
class Lead:
    """u's second and third rates along the closed loop, per channel (see :func:`lead_function`)."""

    b_ddot: Array
    b_dddot: Array
    s_ddot: float
    s_dddot: float


@dataclass(frozen=True)
class Inverse:
    """What :func:`invert` found: the delivered force's direction b and thrust s it started from, the wanted
    rate v of the delivered force (N/s), the commanded direction b_c and thrust s_c (N), all ENU."""

    b: Array
    s: float
    v: Array
    b_c: Array
    s_c: float

    @property
    def command(self) -> Array:
        """The commanded force s_c b_c, N."""
        return self.s_c * self.b_c


def delivered_parts(u: Array, b_hat: Array, s_hat: float, step: Step7) -> tuple[Array, float]:
    """(b, s) of the delivered force as step 7 sees it: a channel with a zero time constant is not a state but set
    by the command, so b = u / ||u|| when tau_a = 0 and s = <u, b> (u's part along the vehicle's axis) when
    tau_s = 0."""
    size = float(np.linalg.norm(u))
    b = np.asarray(b_hat, dtype=float) if step.tau_a > 0 else np.asarray(u, dtype=float) / size
    s = float(s_hat) if step.tau_s > 0 else max(float(u @ b), 1e-9 * size)
    return b, s


def invert(u: Array, u_dot: Array, cross: Array, b_hat: Array, s_hat: float, step: Step7,
           lead: Lead | None = None) -> Inverse:
    """The command that makes the believed first-order inner loop deliver f_dot = v (module docstring): the
    direction turned from b toward Pi(b) v by the angle tau_a ||Pi(b) v|| / s (at most :data:`MAX_LEAD_RAD`), the
    thrust s_c = s + tau_s <v, b>; a channel with a zero time constant is commanded u's own value. ``lead`` adds
    the higher-order terms: a2 b_u'' + a3 b_u''' to the turn (tangent part), a2 s_u'' + a3 s_u''' to the thrust."""
    b, s = delivered_parts(u, b_hat, s_hat, step)
    e = s * b - u
    e_r = float(e @ b)
    v = np.asarray(u_dot, dtype=float) - step.k_s * e_r * b - step.k_a * (e - e_r * b) \
        - step.inv_gamma_f * np.asarray(cross, dtype=float)
    turn = step.tau_a * (v - float(v @ b) * b) / s if step.tau_a > 0 else np.zeros(3)
    s_c = s + step.tau_s * float(v @ b) if step.tau_s > 0 else s
    if lead is not None:
        extra = step.tilt[1] * lead.b_ddot + step.tilt[2] * lead.b_dddot
        turn = turn + extra - float(extra @ b) * b
        s_c += step.thrust[1] * lead.s_ddot + step.thrust[2] * lead.s_dddot
    size = float(np.linalg.norm(turn))
    angle = min(size, MAX_LEAD_RAD)
    b_c = b if size == 0.0 else math.cos(angle) * b + math.sin(angle) * turn / size
    return Inverse(b, s, v, b_c, max(0.0, s_c))


def respond(b: Array, s: float, b_c: Array, s_c: float, dt: float, step: Step7) -> tuple[Array, float]:
    """The believed first-order inner loop over dt with the command (b_c, s_c) held: b along the great circle
    toward b_c, its angle shrinking by exp(-dt / tau_a); s toward s_c by exp(-dt / tau_s) (at once for a zero time
    constant)."""
    if step.tau_a > 0:
        cos = min(1.0, max(-1.0, float(b @ b_c)))
        angle = math.acos(cos)
        if angle > 1e-12:
            left = angle * math.exp(-dt / step.tau_a)
            b = (math.sin(left) * b + math.sin(angle - left) * b_c) / math.sin(angle)
            b = b / np.linalg.norm(b)
        else:
            b = np.asarray(b_c, dtype=float).copy()
    else:
        b = np.asarray(b_c, dtype=float).copy()
    s = s_c + (s - s_c) * math.exp(-dt / step.tau_s) if step.tau_s > 0 else s_c
    return b, s


def thrust_axis(q_wxyz: Array) -> Array:
    """The direction (ENU) of a vehicle's thrust, its body -z axis, at the attitude q (body FRD -> NED)."""
    return frames.ned_to_enu(frames.quaternion_to_matrix(q_wxyz) @ np.array([0.0, 0.0, -1.0]))


class InnerLoop:
    """Step 7 in the sampled loop: ``demand, delivered = inner(t, z, xi, jet, u, dt, attitude)`` per period, jet the
    rows (p_*, .., p_*^(7)) at t, attitude the vehicle's measured attitude (FRD -> NED quaternion) or None.

    ``compensate``: command through the inverse (else u as it is); u_dot is computed either way (the ``attitude``
    output's body-rate feed-forward needs it). ``delivered`` is the estimate of the force the vehicle delivers at t.
    ``observer_rate_1_s``: the :class:`AccelerationObserver`'s rate; 0 uses the winds the law's estimates d_T, D_T
    stand for (:func:`estimated_winds`) in z_dot.
    """

    def __init__(self, gains: Gains, step: Step7, compensate: bool, hover_n: float, observer_rate_1_s: float,
                 compiled_law: bool = True) -> None:
        self.step, self.compensate = step, compensate
        self.belief = Params(gains.M, gains.m, gains.l, gains.g)

        def load(function: ca.Function) -> compiled.BufferedFunction:
            buffered = compiled.BufferedFunction(compiled.compile_function(function)[0] if compiled_law else function)
            buffered.inputs[3][:] = gains.vector()
            return buffered

        self._rate = load(rate_function())
        self._lead = load(lead_function()) if compensate and step.higher_order else None
        self.observer = AccelerationObserver(self.belief, observer_rate_1_s) if observer_rate_1_s > 0 else None
        self.b, self.s = E3.copy(), float(hover_n)   # the believed response's state: direction, thrust
        self._interval: tuple[Array, float, float] | None = None   # (b, s, s_c) at the last period's start

    @classmethod
    def from_mission(cls, m: Mission, gains: Gains, compiled_law: bool = True) -> InnerLoop | None:
        """The mission's step 7: None where nothing needs it (no compensation, and an output without rates)."""
        compensate = belief_mod.belief(m).compensation
        if not compensate and m.vehicle.output != "attitude":
            return None
        assert m.vehicle.output != "rates", "the rates output has its own law (RateLoop.from_mission)"
        return cls(gains, Step7.from_mission(m), compensate, (gains.M + gains.m) * gains.g,
                   m.controller.acceleration_observer_rate_1_s, compiled_law)

    @property
    def jet_order(self) -> int:
        """The highest derivative of p_* a period needs: 7 for the higher-order lead, else 5 (u_dot)."""
        return JET_ROWS - 1 if self._lead is not None else 5

    def winds(self, xi: Array) -> tuple[Array, Array]:
        """The winds (w, W) z_dot is computed with: the observer's, or those the estimates d_T, D_T stand for."""
        return self.observer.winds if self.observer is not None else estimated_winds(xi, self.belief)

    def _args(self, z: Array, xi: Array, jet: Array) -> tuple[Array, Array, Array]:
        rows = np.zeros((JET_ROWS, 3))
        given = np.asarray(jet, dtype=float)[:JET_ROWS]
        rows[:given.shape[0]] = given
        return np.asarray(z, dtype=float), np.asarray(xi, dtype=float), rows.reshape(3 * JET_ROWS)

    def rate(self, z: Array, xi: Array, jet: Array, f: Array, w: Array, W: Array) -> tuple[Array, Array]:
        """(u_dot, B^T grad_z V_6) at (z, xi), the jet (p_*, .., p_*^(5) used), the delivered force f and the winds
        (w, W) (fresh arrays)."""
        z, xi, rows = self._args(z, xi, jet)
        u_dot, cross = self._rate(z, xi, rows, self._rate.inputs[3], f, w, W)
        return u_dot.copy(), cross.copy()

    def lead(self, z: Array, xi: Array, jet: Array, w: Array, W: Array) -> Lead:
        """u's second and third rates (:func:`lead_function`; the jet up to p_*^(7))."""
        assert self._lead is not None, "built only where a higher-order belief needs it"
        z, xi, rows = self._args(z, xi, jet)
        b2, b3, s2, s3 = self._lead(z, xi, rows, self._lead.inputs[3], w, W)
        return Lead(b2.copy(), b3.copy(), float(s2[0]), float(s3[0]))

    def __call__(self, t: float, z: Array, xi: Array, jet: Array, u: Array, dt: float,
                 attitude: Array | None = None, rates: Array | None = None) -> tuple[Demand, Array]:
        step = self.step
        if attitude is not None and step.tau_a > 0:
            self.b = thrust_axis(attitude)
        b, s = delivered_parts(u, self.b, self.s, step)
        delivered = s * b
        if self.observer is not None:
            interval = None
            if self._interval is not None:  # the thrust moved from s0 to s, or was s_c0 all along (tau_s = 0)
                b0, s0, s_c0 = self._interval
                interval = 0.5 * (s0 * b0 + s * b) if step.tau_s > 0 else 0.5 * s_c0 * (b0 + b)
            self.observer.update(t, z, interval)
        w, W = self.winds(xi)
        if self._lead is not None:  # a higher-order inner loop: feed-forward along the loop with f = u
            size = float(np.linalg.norm(u))
            u_dot = self.rate(z, xi, jet, u, w, W)[0]
            inv = invert(u, u_dot, np.zeros(3), u / size, size, step, self.lead(z, xi, jet, w, W))
            command, b_c, s_c = inv.command, inv.b_c, inv.s_c
        elif self.compensate:
            u_dot, cross = self.rate(z, xi, jet, delivered, w, W)
            inv = invert(u, u_dot, cross, b, s, step)
            command, b_c, s_c = inv.command, inv.b_c, inv.s_c
        else:
            u_dot = self.rate(z, xi, jet, delivered, w, W)[0]
            command, b_c, s_c = np.asarray(u, dtype=float), np.asarray(u, dtype=float) / np.linalg.norm(u), \
                float(np.linalg.norm(u))
        self._interval = (b, s, s_c)
        self.b, self.s = respond(b, s, b_c, s_c, dt, step)
        return Demand(u, u_dot, command), delivered


# ---- the rates output: steps 7 to 9 through the attitude kinematics, the rate loop and the rotors --------------

NED_TO_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# The constants vector of :func:`rates_function`, by name (docs/inner_loop.md, section 9).
RATES_CONSTANTS = ("J_x", "J_y", "J_z", "tau_m", "k_f", "k_w", "k_t", "inv_gamma_f", "r_w", "r_t", "k_psi",
                   "psi_sp")


def _skew(w: ca.SX) -> ca.SX:
    return ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0))


def rates_graph(cross: bool) -> dict[str, ca.SX]:
    """Steps 7 to 9 of docs/inner_loop.md (section 9) as one CasADi graph, with its symbols and every piece by
    name: the inputs (z, xi, jet[24], prm, w, W, R[9] FRD -> NED column-major, omega[3] FRD, tau[3] N m FRD,
    s N, k[12] :data:`RATES_CONSTANTS`), the believed closed-loop field ``field`` of the state ``x`` (z, xi, jet
    rows 0..6, R, omega, s; the thrust rate s_dot = <v, b> the thrust channel is commanded to), and u, u_dot, e, v,
    s_dot, omega_d, omega_d_dot, eps, tau_d, tau_d_dot, eta, tau_c, omega_dot and the Lyapunov pieces (v6, c,
    g_e). ``cross``: with the cross term gamma_f^-1 B^T grad_z V_6 (its second Lie derivative is large; the
    flight's default gamma_f = inf does not need it)."""
    z, xi, jet, prm, w, W = _symbols()
    R_flat, omega, tau, s, k = (ca.SX.sym("R", 9), ca.SX.sym("omega", 3), ca.SX.sym("tau", 3), ca.SX.sym("s"),
                                ca.SX.sym("k", len(RATES_CONSTANTS)))
    K = {name: k[i] for i, name in enumerate(RATES_CONSTANTS)}
    J = ca.vertcat(K["J_x"], K["J_y"], K["J_z"])
    Rn = ca.reshape(R_flat, 3, 3)
    R = ca.mtimes(ca.DM(NED_TO_ENU), Rn)                  # body FRD -> ENU
    b = -R[:, 2]                                           # the thrust axis, body -z, ENU
    f = s * b
    u, xi_dot = law.law_function()(z, xi, jet[0:15], prm)
    z_dot = model_field(z, f, w, W, prm)
    base = ca.vertcat(z, xi, jet[0:21])
    base_dot = ca.vertcat(z_dot, xi_dot, jet[3:24])
    u_dot = ca.jtimes(u, base, base_dot)
    e = f - u
    v6 = v6_of_state(z, xi, jet[0:15], ca.SX.zeros(3), ca.SX.zeros(3), prm)
    f_sym = ca.SX.sym("f", 3)   # (4) is affine in the force: B = dz_dot/df does not depend on it
    B = ca.jacobian(model_field(z, f_sym, w, W, prm), f_sym)
    c = ca.mtimes(B.T, ca.gradient(v6, z)) if cross else ca.SX.zeros(3)
    v = u_dot - K["k_f"] * e - K["inv_gamma_f"] * c
    s_dot = ca.dot(v, b)
    q = ca.mtimes(R.T, v - s_dot * b) / s                  # s R (-w_y, w_x, 0) = Pi(b) v
    psi = ca.atan2(Rn[1, 0], Rn[0, 0])
    omega_d = ca.vertcat(q[1], -q[0], K["k_psi"] * ca.sin(K["psi_sp"] - psi))
    Re = ca.mtimes(R.T, e)
    g_e = s * ca.vertcat(Re[1], -Re[0], 0)                 # <e, s R(-eps_y, eps_x, 0)> = <g_e, eps>
    omega_dot = (tau - ca.cross(omega, J * omega)) / J
    x = ca.vertcat(base, R_flat, omega, s)
    field = ca.vertcat(base_dot, ca.reshape(ca.mtimes(Rn, _skew(omega)), 9, 1), omega_dot, s_dot)
    omega_d_dot = ca.jtimes(omega_d, x, field)
    eps = omega - omega_d
    tau_d = J * (omega_d_dot - K["k_w"] * eps - K["r_w"] * g_e) + ca.cross(omega, J * omega)
    tau_d_dot = ca.jtimes(tau_d, x, field)
    eta = tau - tau_d
    tau_c = tau + K["tau_m"] * (tau_d_dot - K["k_t"] * eta - K["r_t"] * eps / J)
    return {"z": z, "xi": xi, "jet": jet, "prm": prm, "w": w, "W": W, "R": R_flat, "omega": omega, "tau": tau,
            "s": s, "k": k, "x": x, "field": field, "u": u, "u_dot": u_dot, "e": e, "v": v, "s_dot": s_dot,
            "omega_d": omega_d, "omega_d_dot": omega_d_dot, "eps": eps, "tau_d": tau_d, "tau_d_dot": tau_d_dot,
            "eta": eta, "tau_c": tau_c, "omega_dot": omega_dot, "v6": v6, "c": c, "g_e": g_e, "b": b}


RATES_INPUTS = ("z", "xi", "jet", "prm", "w", "W", "R", "omega", "tau", "s", "k")
RATES_OUTPUTS = ("u", "u_dot", "s_dot", "omega_d", "tau_c", "e", "eps", "eta")


@lru_cache(maxsize=2)
@compiled.stored
def rates_function(cross: bool = False) -> ca.Function:
    """(z, xi, jet[24], prm, w, W, R[9], omega, tau, s, k) -> (u, u_dot, s_dot, omega_d, tau_c, e, eps, eta):
    the rates output's law (:func:`rates_graph`), for the sampled loop."""
    g = rates_graph(cross)
    return ca.Function("u_rates" + ("_cross" if cross else ""), [g[n] for n in RATES_INPUTS],
                       [g[n] for n in RATES_OUTPUTS], list(RATES_INPUTS), list(RATES_OUTPUTS))


def rates_constants(b: belief_mod.RateLoopBelief) -> Array:
    """The constants vector k of :func:`rates_function` (:data:`RATES_CONSTANTS`) of a rate-loop belief."""
    return np.array([*b.inertia_kg_m2, b.motor_time_constant_s, b.k_f, b.k_w, b.k_t, b.inv_gamma_f, 0.0, 0.0,
                     b.k_psi, b.yaw_ned_rad])


def rotation_columns(q_wxyz: Array) -> Array:
    """The rotation (FRD -> NED) of an attitude, column-major (the R input of :func:`rates_function`)."""
    return frames.quaternion_to_matrix(q_wxyz).flatten(order="F")


class RateLoop:
    """The ``rates`` output's law in the sampled loop (docs/inner_loop.md, section 9): per period, from the measured
    attitude and body rates and the believed rotor state, the body-rate setpoint and the collective thrust that
    make the believed inner loop deliver (steps 7 to 9)

        s_dot = <v, b>,  omega -> omega_d,  tau -> tau_d,  tau_c = tau + tau_m (tau_d_dot - k_t eta - ..),

    then PX4's rate PID inverted: the setpoint whose normalised torque P (omega_sp - omega) + I_int - D omega_dot
    + FF omega_sp is tau_c / torque_scale, with omega and omega_dot taken at the period's middle (the PID runs
    inside the held setpoint) and I_int the believed integrator. The believed state (s, tau, I_int) is advanced
    over the period as the rotors and the integrator respond to the command held: the exact first-order step of
    the rotors, one Euler step of the integrator. ``compensate`` false: the rate loop and the rotors are taken
    as instantaneous (omega_sp = omega_d, thrust <u, b>). ``attitude_output``: the quadrotor's ``attitude`` output
    (docs/inner_loop.md, section 10): the body-rate setpoint is sent as the attitude whose PX4 attitude P loop asks
    for it (:func:`offboard.kernel.attitude_loop.attitude_for_rates`), inverted at the attitude predicted for the
    mean time of the loop's passes in the period; the demand carries it."""

    def __init__(self, gains: Gains, belief: belief_mod.RateLoopBelief, compensate: bool, observer_rate_1_s: float,
                 compiled_law: bool = True, attitude_output: bool = False) -> None:
        self.belief, self.compensate, self.attitude_output = belief, compensate, attitude_output
        self.params = Params(gains.M, gains.m, gains.l, gains.g)
        function = rates_function(belief.inv_gamma_f > 0)
        self._f = compiled.BufferedFunction(compiled.compile_function(function)[0] if compiled_law else function)
        self._f.inputs[3][:] = gains.vector()
        self._f.inputs[10][:] = rates_constants(belief)
        self.observer = AccelerationObserver(self.params, observer_rate_1_s) if observer_rate_1_s > 0 else None
        self.s, self.tau, self.integral = (gains.M + gains.m) * gains.g, np.zeros(3), np.zeros(3)
        self._J = np.array(belief.inertia_kg_m2)
        self._previous: tuple[Array, Array] | None = None   # (q, s b) at the last period's start
        self.rates_sp = np.zeros(3)
        self.collective_n = self.s

    @classmethod
    def from_mission(cls, m: Mission, gains: Gains, compiled_law: bool = True) -> RateLoop:
        b = belief_mod.rate_loop_belief(m)
        if b.motor_time_constant_s <= 0:
            raise BadInput(f"{m.source}: vehicle.output = \"{m.vehicle.output}\" through the rate loop needs a rotor "
                           f"lag > 0 (controller.model.motor_time_constant_s or vehicle.motor_time_constant_s)")
        compensate = belief_mod.belief(m).compensation
        return cls(gains, b, compensate, m.controller.acceleration_observer_rate_1_s, compiled_law,
                   m.vehicle.output == "attitude")

    jet_order = JET_ROWS - 1

    def _omega_dot(self, omega: Array) -> Array:
        J = self._J
        return (self.tau - np.cross(omega, J * omega)) / J

    def invert_pid(self, tau_c_n_m: Array, omega: Array, dt: float) -> Array:
        """The body-rate setpoint (FRD, rad/s) whose PX4 rate PID output is the normalised torque tau_c / scale,
        with the body rates and their rate at the middle of the period."""
        b = self.belief
        omega_dot = self._omega_dot(omega)
        mid = omega + 0.5 * dt * omega_dot
        p, i_int, d, ff = (np.array(x) for x in (b.rate_p, self.integral, b.rate_d, b.rate_ff))
        wanted = np.asarray(tau_c_n_m, dtype=float) / np.array(b.torque_scale_n_m)
        return (wanted - i_int + d * omega_dot + p * mid) / (p + ff)

    def torque_of(self, rates_sp: Array, omega: Array, dt: float) -> Array:
        """The torque (N m, FRD) PX4's rate PID asks for at the period's middle for a body-rate setpoint: the
        inverse of :meth:`invert_pid`."""
        b = self.belief
        omega_dot = self._omega_dot(omega)
        mid = omega + 0.5 * dt * omega_dot
        p, d, ff = (np.array(x) for x in (b.rate_p, b.rate_d, b.rate_ff))
        normalised = p * (rates_sp - mid) + self.integral - d * omega_dot + ff * rates_sp
        return normalised * np.array(b.torque_scale_n_m)

    def _advance(self, omega: Array, rates_sp: Array, tau_c: Array, s_c: float, dt: float) -> None:
        """The believed rotors and integrator over dt with the command held."""
        b = self.belief
        decay = math.exp(-dt / b.motor_time_constant_s)
        mid = omega + 0.5 * dt * self._omega_dot(omega)
        error = rates_sp - mid
        factor = np.maximum(0.0, 1.0 - (error / math.radians(400.0)) ** 2)
        limit = np.array(b.integrator_limit)
        self.integral = np.clip(self.integral + factor * np.array(b.rate_i) * error * dt, -limit, limit)
        self.tau = tau_c + (self.tau - tau_c) * decay
        self.s = s_c + (self.s - s_c) * decay

    def __call__(self, t: float, z: Array, xi: Array, jet: Array, u: Array, dt: float,
                 attitude: Array | None = None, rates: Array | None = None) -> tuple[Demand, Array]:
        q = attitude if attitude is not None else np.array([1.0, 0.0, 0.0, 0.0])
        if rates is None:   # the mean rate over the last period from two attitudes
            rates = np.zeros(3) if self._previous is None else _mean_rates(self._previous[0], q, dt)
        omega = np.asarray(rates, dtype=float)
        b_axis = thrust_axis(q)
        delivered = self.s * b_axis
        if self.observer is not None:
            interval = None if self._previous is None else 0.5 * (self._previous[1] + delivered)
            self.observer.update(t, z, interval)
        w, W = self.observer.winds if self.observer is not None else estimated_winds(xi, self.params)
        rows = np.zeros((JET_ROWS, 3))
        given = np.asarray(jet, dtype=float)[:JET_ROWS]
        rows[:given.shape[0]] = given
        out = self._f(np.asarray(z, dtype=float), np.asarray(xi, dtype=float), rows.reshape(3 * JET_ROWS),
                      self._f.inputs[3], w, W, rotation_columns(q), omega, self.tau, np.array([self.s]),
                      self._f.inputs[10])
        u_dot, s_dot, omega_d, tau_c = out[1].copy(), float(out[2][0]), out[3].copy(), out[4].copy()
        b = self.belief
        if self.compensate:
            s_c = self.s + b.motor_time_constant_s * s_dot
            rates_sp = self.invert_pid(tau_c, omega, dt)
        else:
            s_c, rates_sp = float(np.asarray(u) @ b_axis), omega_d
        s_c = min(max(s_c, 0.0), b.max_collective_thrust_n)
        limits = np.array(b.max_rates_rad_s)
        rates_sp = np.clip(rates_sp, -limits, limits)
        q_sp = None
        if self.attitude_output:   # PX4's attitude P loop inverted at the mean time of its runs in the period
            q_mid = predicted_attitude(q, omega, self._omega_dot(omega), mean_run_time(dt))
            q_sp, rates_sp = attitude_within_tilt(q_mid, rates_sp, b.attitude_p, b.yaw_weight, b.max_tilt_rad)
        tau_c = self.torque_of(rates_sp, omega, dt)   # what the PID makes of the setpoint sent (limited)
        self._previous = (np.asarray(q, dtype=float), delivered)
        self._advance(omega, rates_sp, tau_c, s_c, dt)
        self.rates_sp, self.collective_n = rates_sp, s_c
        return Demand(np.asarray(u, dtype=float), u_dot, s_c * b_axis, rates_sp, s_c, q_sp), delivered


def predicted_attitude(q_wxyz: Array, omega: Array, omega_dot: Array, t: float) -> Array:
    """The attitude (FRD -> NED quaternion) t seconds on from q with the body rates omega + omega_dot t (FRD):
    q exp(theta / 2), theta = omega t + omega_dot t^2 / 2 (exact to second order in t)."""
    theta = np.asarray(omega, dtype=float) * t + 0.5 * np.asarray(omega_dot, dtype=float) * t * t
    angle = float(np.linalg.norm(theta))
    half = 0.5 if angle < 1e-12 else math.sin(0.5 * angle) / angle
    turn = np.array([math.cos(0.5 * angle), *(half * theta)])
    return frames.quat_multiply(np.asarray(q_wxyz, dtype=float), turn)


def _mean_rates(q0: Array, q1: Array, dt: float) -> Array:
    """The constant body rate (FRD, rad/s) that turns q0 into q1 in dt (about one body axis)."""
    dq = frames.quat_multiply(np.array([q0[0], -q0[1], -q0[2], -q0[3]]), q1)
    if dq[0] < 0:
        dq = -dq
    size = float(np.linalg.norm(dq[1:4]))
    if size < 1e-12 or dt <= 0:
        return 2.0 * dq[1:4] / max(dt, 1e-9)
    return dq[1:4] / size * (2.0 * math.atan2(size, float(dq[0]))) / dt


def inner_loop(m: Mission, gains: Gains, compiled_law: bool = True) -> InnerLoop | RateLoop | None:
    """The mission's law below u: :class:`RateLoop` for the ``rates`` output and for the quadrotor's compensated
    ``attitude`` output (its rate setpoint carried by the attitude, docs/inner_loop.md section 10), else step 7
    (:meth:`InnerLoop.from_mission`, None where nothing needs it)."""
    if belief_mod.through_rate_loop(m):
        return RateLoop.from_mission(m, gains, compiled_law)
    return InnerLoop.from_mission(m, gains, compiled_law)
