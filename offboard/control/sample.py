"""One control sample as one compiled function: the trajectory's jet, the domain check, the law (82) and the
estimators' step, so that Python only copies numbers in and out.

:func:`sample_function` is a CasADi Function per trajectory kind (the kind's symbolic form with its parameters as
inputs, :func:`offboard.kernel.trajectory.jet_function`, so one library serves every mission of that kind):

    (t, z[12], xi[12], dt, q, prm, radii[4]) -> (u[3], xi_next[12], jet[15], code)

u is u_cl(t, z, xi) of (82), xi_next the estimate at t + dt (one explicit Euler step of xi_dot, then each estimate
put back radially into its ball, as :meth:`offboard.control.controller.Controller.step`), jet the rows 0..4 of
p_*'s jet at t (rows of 3, flattened), and code says why (z, xi) is outside the law's domain (0: inside), in the
order of :func:`offboard.control.period.domain_reason`: 1 a value not finite, 2 ||P - p|| < 1e-9, 3 + k the k-th
estimate (d_T, D_T, d_tau, D_tau) outside its ball beyond :data:`BALL_TOLERANCE` (checked when the estimators are on).
:class:`Sample` calls it through preallocated buffers.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from offboard.control import law
from offboard.kernel import compiled
from offboard.control.controller import Controller
from offboard.kernel import trajectory

Array = NDArray[np.float64]
# Relative slack on the estimates' balls before a state is declared out of the domain: the projection keeps the
# closed balls invariant in continuous time, and the sampled step clips onto them, so only rounding remains.
BALL_TOLERANCE = 1e-6
ESTIMATE_NAMES = ("d_T", "D_T", "d_tau", "D_tau")
# The smallest ||P - p|| (m) at which the cable direction n is defined, for the law.
MIN_CABLE_M = 1e-9
IN_DOMAIN, NOT_FINITE, NO_DIRECTION, FIRST_BALL = 0, 1, 2, 3


def _all_finite(x: ca.SX) -> ca.SX:
    """1 where every entry of x is finite (|x| < inf is false for inf and NaN alike), else 0."""
    out = ca.SX(1)
    for i in range(x.numel()):
        out = ca.logic_and(out, ca.fabs(x[i]) < ca.inf)
    return out


def _domain_code(z: ca.SX, xi: ca.SX, prm: ca.SX, radii: ca.SX) -> ca.SX:
    """The domain code of the module's docstring, the first failing check winning."""
    code = ca.SX(IN_DOMAIN)
    on = law.SymbolicParams(prm).estimators > 0
    for k in range(3, -1, -1):
        outside = ca.norm_2(xi[3 * k: 3 * k + 3]) > radii[k] * (1 + BALL_TOLERANCE)
        code = ca.if_else(ca.logic_and(on, outside), FIRST_BALL + k, code)
    code = ca.if_else(ca.norm_2(z[3:6] - z[0:3]) < MIN_CABLE_M, NO_DIRECTION, code)
    return ca.if_else(_all_finite(ca.vertcat(z, xi)), code, NOT_FINITE)


def euler_clip(xi: ca.SX, xi_dot: ca.SX, dt: ca.SX, radii: ca.SX) -> ca.SX:
    """xi + dt xi_dot with each estimate scaled back onto its ball where it left it (the discrete-time counterpart
    of the projection's invariance, see :meth:`Controller.step`)."""
    nxt = xi + dt * xi_dot
    parts = []
    for k in range(4):
        part = nxt[3 * k: 3 * k + 3]
        size = ca.norm_2(part)
        parts.append(part * ca.if_else(size > radii[k], radii[k] / size, 1.0))
    return ca.vertcat(*parts)


@lru_cache(maxsize=None)
@compiled.stored
def sample_function(kind: str) -> ca.Function:
    """The whole control sample for trajectories of ``kind`` (see the module's docstring)."""
    t, dt = ca.SX.sym("t"), ca.SX.sym("dt")
    z, xi = ca.SX.sym("z", 12), ca.SX.sym("xi", 12)
    q = ca.SX.sym("q", trajectory.PARAMETER_COUNTS[kind])
    prm, radii = ca.SX.sym("prm", len(law.PARAM_NAMES)), ca.SX.sym("radii", 4)
    jet = ca.vec(trajectory.jet_function(kind, 4)(t, q))
    u, xi_dot = law.law_function()(z, xi, jet, prm)
    return ca.Function(f"sample_{kind}", [t, z, xi, dt, q, prm, radii],
                       [u, euler_clip(xi, xi_dot, dt, radii), jet, _domain_code(z, xi, prm, radii)],
                       ["t", "z", "xi", "dt", "q", "prm", "radii"], ["u", "xi_next", "jet", "code"],
                       compiled.GRAPH_OPTIONS)


@lru_cache(maxsize=None)
def compiled_sample_function(kind: str) -> tuple[ca.Function, bool]:
    """:func:`sample_function` compiled (cached by its source's hash), or interpreted without a C compiler."""
    return compiled.compile_function(sample_function(kind))


@lru_cache(maxsize=None)
def compiled_jet_function(kind: str, order: int) -> ca.Function:
    """:func:`offboard.kernel.trajectory.jet_function` compiled (interpreted without a C compiler): for many times
    at once, as preflight's grid of 20,001 (a :data:`offboard.kernel.trajectory.JetFunctions`)."""
    return compiled.compile_function(trajectory.jet_function(kind, order))[0]


def reason(code: float, gains_radii: tuple[float, ...], xi: Array) -> str:
    """The text :func:`offboard.control.period.domain_reason` gives for a nonzero domain code."""
    if code == NOT_FINITE:
        return "the state or an estimate is not finite"
    if code == NO_DIRECTION:
        return "||P - p|| = 0: the cable direction n is undefined"
    k = int(code) - FIRST_BALL
    size = float(np.linalg.norm(xi[3 * k: 3 * k + 3]))
    return f"||{ESTIMATE_NAMES[k]}|| = {size:.6f} left its ball of radius {gains_radii[k]}"


class Schedule:
    """Keeps trajectory parameters q current in arrays a compiled function reads (``targets``): ``schedule(t)``
    copies the row of t's segment into them when the segment changes (:func:`offboard.kernel.trajectory.symbolic_form`
    gives (kind, knots, rows)); the targets start with rows[0]."""

    def __init__(self, form: tuple[str, tuple[float, ...], list[Array]], targets: list[Array]) -> None:
        _, self._knots, self._rows = form
        self._targets, self._segment = targets, 0
        for target in targets:
            target[:] = self._rows[0]

    def __call__(self, t: float) -> None:
        segment = bisect.bisect_right(self._knots, t)
        if segment != self._segment:
            self._segment = segment
            for target in self._targets:
                target[:] = self._rows[segment]


class Sample:
    """:func:`sample_function` for one controller and trajectory, through preallocated buffers.

    ``sample(t, z, xi, dt)`` fills the output arrays ``u``, ``xi_next``, ``jet`` (5 x 3, a view) and returns the
    domain code; they are overwritten by the next call (copy what must outlive it). ``xi=None`` starts from the
    previous call's ``xi_next`` where it lies: the estimate is carried from period to period without a copy (two
    buffers whose estimate input and output are swapped, so a call never reads what it writes). Compiled when
    the controller's law is (else interpreted). Not thread-safe. Raises ValueError for a trajectory without a
    symbolic form (:func:`offboard.kernel.trajectory.symbolic_form`)."""

    def __init__(self, controller: Controller, traj: trajectory.Trajectory) -> None:
        form = trajectory.symbolic_form(traj)
        if form is None:
            raise ValueError(f"{type(traj).__name__} has no symbolic form")
        kind = form[0]
        self.radii = controller.gains.ball_radii
        function = compiled_sample_function(kind)[0] if controller.compiled else sample_function(kind)
        self.compiled = controller.compiled and compiled_sample_function(kind)[1]
        self._t, self._z, self._dt = np.zeros(1), np.zeros(12), np.zeros(1)
        self._estimates = (np.zeros(12), np.zeros(12))  # the estimate in and out, swapped by each call
        self._q = form[2][0].copy()
        self._schedule = Schedule(form, [self._q]) if form[1] else None  # None: q is the same for all t
        self.u, self._jet, self._code = np.zeros(3), np.zeros(15), np.zeros(1)
        self.jet = self._jet.reshape(5, 3)
        self._side = 0  # self._estimates[side] is the next call's input, the other its output
        self.xi_next = self._estimates[1]
        # the buffers read these arrays in place: they must live as long as the buffers
        self._shared = (self._t, self._z, self._dt, self._q, controller.gains.vector(), np.array(self.radii))
        self._buffers = [self._bind(function, side) for side in (0, 1)]
        self._triggers = [trigger for _, trigger in self._buffers]

    def _bind(self, function: ca.Function, side: int) -> tuple[Any, Callable[[], None]]:
        """A buffer of ``function`` reading the estimate from _estimates[side] and writing it to the other, and
        its trigger."""
        buffer, trigger = function.buffer()
        t, z, dt, q, prm, radii = self._shared
        inputs = (t, z, self._estimates[side], dt, q, prm, radii)
        for i, arg in enumerate(inputs):
            buffer.set_arg(i, arg.data)  # type: ignore[call-arg]  # casadi stub: size comes from the buffer
        for i, res in enumerate((self.u, self._estimates[1 - side], self._jet, self._code)):
            buffer.set_res(i, res.data)  # type: ignore[call-arg]  # casadi stub: size comes from the buffer
        return buffer, trigger

    def __call__(self, t: float, z: Array, xi: Array | None, dt: float) -> float:
        """Evaluate the sample at flight time t (s) from (z, xi) over dt (s), xi None for the previous call's
        xi_next; the domain code (a whole number)."""
        if self._schedule is not None:
            self._schedule(t)
        side = self._side
        if xi is not None:
            self._estimates[side][:] = xi
        self._t[0] = t
        if dt != self._dt[0]:
            self._dt[0] = dt
        self._z[:] = z
        self._triggers[side]()
        self._side = 1 - side
        self.xi_next = self._estimates[1 - side]
        return self._code[0]  # a numpy float64


def evaluate_many(controller: Controller, traj: trajectory.Trajectory, t: Array, z: Array,
                  xi: Array) -> tuple[Array, Array]:
    """(u, jet) at N samples at once: u of (82) at (t_k, z_k, xi_k), shape (N, 3), and the jet rows 0..4 of p_* at
    t_k, shape (5, N, 3), in one call of the sample's Function over N columns (the numbers one :class:`Sample`
    call gives at each). Raises ValueError for a trajectory without a symbolic form."""
    form = trajectory.symbolic_form(traj)
    if form is None:
        raise ValueError(f"{type(traj).__name__} has no symbolic form")
    kind, knots, rows = form
    n = t.size
    if n == 0:
        return np.zeros((0, 3)), np.zeros((5, 0, 3))
    function = compiled_sample_function(kind)[0] if controller.compiled else sample_function(kind)
    q = np.stack(rows)[np.searchsorted(knots, t, side="right")] if knots else rows[0]
    args = [t.reshape(n, 1), z, xi, np.zeros(1), q, controller.gains.vector(), np.array(controller.gains.ball_radii)]
    u, _, jet, _ = trajectory.evaluate_columns(function, args, (True, True, True, False, bool(knots), False, False), n)
    return u, jet.reshape(n, 5, 3).transpose(1, 0, 2).copy()
