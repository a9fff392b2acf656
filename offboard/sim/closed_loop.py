"""The offline closed loop of `slungload sim`: the plant with the mission's winds, closed by the controller
u_cl of (82) with its estimator state xi (Theorem 7.20, (84)).

Two closed loops, two functions:
- :func:`simulate_continuous`: the paper's continuous-time law on the paper's rigid plant (4); (z, xi) in
  R^24 integrated by one of scipy's solvers (LSODA by default, given the exact Jacobian of the closed-loop field
  from CasADi's AD) stepped by :func:`integrate`, which gives solve_ivp's numbers at a fraction of its per-step
  cost, sampled at ``sim.sample_hz``. The field is one compiled function of (t, y) with the trajectory's
  symbolic form inside (:func:`closed_loop_functions`), and the force, desired position and tension at the
  samples are filled in for all samples at once. Taut, (4) is exactly the bridge's physics; a tension <= 0 there
  is where a real cable would go slack, and counts as slack;
- :func:`simulate_sampled`: the app's loop, one :class:`offboard.control.period.ControlPeriod` per period
  (u = u_cl(t_k, z_k, xi_k) held, xi integrated over the period), flown by the SITL bridge's own emulated
  autopilot, sans-IO (:class:`sim_bridge.autopilot.Autopilot`): each period the app's output mode turns u into
  the mission's setpoint, the autopilot takes it as MAVLink bytes and steps once, so the vehicle
  (``vehicle.kind``: the fully actuated one, or the quadrotor behind the emulated PX4 chain) and the bridge's
  plant (slack-capable with ``plant.cable_model = "hybrid"``, the default; (4) with ``"rigid"``) are those
  ``fly`` flies, one implementation. Samples at the rate.

Winds and plant: the bridge's (:mod:`sim_bridge.scenario`): constant winds, the paper's sinusoidal winds of
simulation (5), Dryden turbulence.

The law is undefined outside its domain (an estimate out of its ball, ||P - p|| = 0, a non-finite value):
the run then stops with :class:`ControllerDomainError`, which carries the samples so far.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Callable

import casadi as ca
import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink

if TYPE_CHECKING:
    from scipy.integrate import OdeSolver

from offboard.control import law
from offboard.kernel import compiled
from offboard.control.compensation import inner_loop
from offboard.control.controller import Controller
from offboard.control.period import BALL_TOLERANCE, ControlPeriod, OutOfDomain, domain_reason
from offboard.control.sample import Schedule, evaluate_many
from offboard.kernel import mission as mission_mod
from offboard.kernel import trajectory
from offboard.kernel.mavlink.codec import Codec, Fields
from offboard.kernel.mavlink.setpoints import Demand, ThrustBodyOutput, output_mode
from offboard.kernel.model import disturbances, tension
from sim_bridge import scenario
from sim_bridge.autopilot import LOAD_STREAMS, MODE_OFFBOARD, VEHICLE_STREAMS
from sim_bridge.plant import Plant, PlantError

Array = NDArray[np.float64]
EPS = float(np.finfo(float).eps)
Progress = Callable[[float, float], None]


@dataclass(frozen=True)
class ClosedLoopResult:
    """Samples of a closed-loop run (N samples; SI units, ENU).

    Attributes
    ----------
    t_s : (N,) sample times, s.
    z : (N, 12) plant state (p, P, v, V), m and m/s.
    xi : (N, 12) estimator state (d_T, D_T, d_tau, D_tau), m/s**2.
    u : (N, 3) the vehicle's force, N.
    tension_n : (N,) true cable tension (5) of the plant, N.
    desired_m : (N, 3) p_*(t), m.
    w_n, W_n : (N, 3) the winds on the load and on the vehicle, N.
    d_true, D_true : (3,) the true disturbances (11) for constant winds, else None.
    wall_s : wall-clock seconds of the run.
    slack : (N,) True where the bridge's plant had a slack cable (sampled mode on it), else None (slack is
        then tension <= 0).
    rhs_evaluations : evaluations of the closed-loop field (continuous) or control periods (sampled).
    """

    t_s: Array
    z: Array
    xi: Array
    u: Array
    tension_n: Array
    desired_m: Array
    w_n: Array
    W_n: Array  # noqa: N815 - the paper's symbol
    d_true: Array | None
    D_true: Array | None  # noqa: N815
    wall_s: float
    rhs_evaluations: int
    slack: NDArray[np.bool_] | None = None

    @property
    def error_m(self) -> Array:
        """||p - p_*|| at each sample, m."""
        return np.linalg.norm(self.z[:, 0:3] - self.desired_m, axis=1)


class LoopAborted(RuntimeError):
    """The run stopped at time ``t_s`` for ``reason``; ``result`` has the samples so far."""

    def __init__(self, reason: str, t_s: float, result: ClosedLoopResult) -> None:
        super().__init__(f"t = {t_s:.3f} s: {reason}")
        self.reason, self.t_s, self.result = reason, t_s, result


class ControllerDomainError(LoopAborted):
    """The state or an estimate left the controller's domain (the law is undefined there), or diverged."""


class CableSlackError(LoopAborted):
    """The bridge's plant had a slack cable for longer in all than ``sim.max_slack_s``."""


def plant_field(z: ca.SX, u: ca.SX, w: ca.SX, W: ca.SX, plant: ca.SX) -> ca.SX:
    """The rigid plant (4) with the tension (5) (errata 9 layout) as a CasADi expression; plant = (M, m, l, g).
    The same equations as offboard.model.dynamics (a test checks they agree)."""
    M, m, l, g = plant[0], plant[1], plant[2], plant[3]
    p, P, v, V = z[0:3], z[3:6], z[6:9], z[9:12]
    n = (P - p) / l
    T = ca.dot((m * u + m * W - M * w) / (m + M), n) + m * M * ca.sumsqr(V - v) / ((m + M) * l)
    e3 = ca.DM([0.0, 0.0, 1.0])
    return ca.vertcat(v, V, T / m * n - g * e3 + w / m, u / M - T / M * n - g * e3 + W / M)


@lru_cache(maxsize=None)
def closed_loop_functions(kind: str = "lemniscate") -> tuple[ca.Function, ca.Function]:
    """The closed-loop field (84) F(t, y, q, w, W, prm, plant) -> y_dot with y = (z, xi), the desired trajectory
    the symbolic form of ``kind`` (default the paper's) with parameters q
    (:func:`offboard.kernel.trajectory.jet_function`), and its Jacobian in y, both exact (AD)."""
    t, y = ca.SX.sym("t"), ca.SX.sym("y", 24)
    q = ca.SX.sym("q", trajectory.PARAMETER_COUNTS[kind])
    w, W = ca.SX.sym("w", 3), ca.SX.sym("W", 3)
    prm, plant = ca.SX.sym("prm", len(law.PARAM_NAMES)), ca.SX.sym("plant", 4)
    jet = ca.vec(trajectory.jet_function(kind, 4)(t, q))
    u, xi_dot = law.law_function()(y[0:12], y[12:24], jet, prm)
    y_dot = ca.vertcat(plant_field(y[0:12], u, w, W, plant), xi_dot)
    args, names = [t, y, q, w, W, prm, plant], ["t", "y", "q", "w", "W", "prm", "plant"]
    field = ca.Function(f"closed_loop_{kind}", args, [y_dot], names, ["y_dot"])
    jac = ca.Function(f"closed_loop_jac_{kind}", args, [ca.densify(ca.jacobian(y_dot, y))], names, ["jac"])
    return field, jac


class _Run:
    """What one run needs: the mission's trajectory, winds, plant and controller."""

    def __init__(self, m: mission_mod.Mission, ctrl: Controller | None, xi0: Array) -> None:
        self.traj = trajectory.from_mission(m.trajectory)
        self.wind = scenario.wind(m)
        self.constant_wind = m.wind.model == "constant"
        self.mission = m
        self.plant = mission_mod.plant_params(m)
        self.ctrl = ctrl or Controller.from_mission(m)
        self.z0 = mission_mod.initial_state(m, self.traj)
        self.xi0 = xi0 if self.ctrl.gains.estimators else np.zeros(12)

    def result(self, t: Array, z: Array, xi: Array, u: Array | None, desired: Array | None, wall: float,
               count: int) -> ClosedLoopResult:
        """Fill in the force and the desired position (recomputed where not given: all samples in one call of the
        compiled sample), the tension and the winds at the samples."""
        n = t.size
        if u is None or desired is None:
            u, jets = evaluate_many(self.ctrl, self.traj, t, z, xi)
            desired = jets[0]
        ws, Ws = self.winds(t)
        tens = tension(self.plant, z, u, ws, Ws) if n else np.zeros(0)
        d_true = D_true = None
        if self.constant_wind:
            d_true, D_true = disturbances(self.plant, *self.wind.forces(0.0))
        return ClosedLoopResult(t_s=t, z=z, xi=xi, u=u.reshape(n, 3), tension_n=tens, desired_m=desired.reshape(n, 3),
                                w_n=ws, W_n=Ws, d_true=d_true, D_true=D_true, wall_s=wall, rhs_evaluations=count)

    def winds(self, t: Array) -> tuple[Array, Array]:
        """(w, W) at the times t, shapes (N, 3)."""
        if self.constant_wind:
            w, W = self.wind.forces(0.0)
            return np.tile(w, (t.size, 1)), np.tile(W, (t.size, 1))
        pairs = [self.wind.forces(float(tk)) for tk in t]
        return np.array([p[0] for p in pairs]).reshape(t.size, 3), np.array([p[1] for p in pairs]).reshape(t.size, 3)


def simulate_continuous(m: mission_mod.Mission, *, duration_s: float | None = None,
                        progress: Progress | None = None, controller: Controller | None = None, rtol: float = 1e-8,
                        atol: float = 1e-9, method: str = "LSODA", progress_every_s: float = 1.0,
                        xi0: Array | None = None) -> ClosedLoopResult:
    """The continuous-time closed loop (84) of a mission on the rigid plant (4), from t = 0, samples at
    ``sim.sample_hz``.

    Parameters
    ----------
    m : the mission (plant, winds, trajectory, initial state, controller).
    duration_s : simulated seconds; default ``m.sim.duration_s``.
    progress : ``progress(t_sim: float, error_m: float) -> None``, called every ``progress_every_s`` of
        simulated time with the load's position error at about that time.
    controller : a prebuilt Controller (default: ``Controller.from_mission(m)``, compiled when possible).
    rtol, atol, method : the solver's tolerances and its name (scipy's: LSODA, BDF, Radau, RK45, RK23, DOP853).
    progress_every_s : simulated seconds between progress reports.
    xi0 : the estimator state at t = 0 (default zeros, as in the paper's simulations).

    Raises ControllerDomainError (with the samples so far) when the law's domain is left.
    """
    run = _Run(m, controller, np.zeros(12) if xi0 is None else np.asarray(xi0, dtype=float))
    duration = m.sim.duration_s if duration_s is None else duration_s
    return _simulate_continuous(run, duration, m.sim.sample_hz, progress, rtol, atol, method, progress_every_s)


def simulate_sampled(m: mission_mod.Mission, rate_hz: float, *, duration_s: float | None = None,
                     progress: Progress | None = None, controller: Controller | None = None,
                     progress_every_s: float = 1.0, xi0: Array | None = None) -> ClosedLoopResult:
    """The app's sampled loop at ``rate_hz`` on the bridge's plant, from t = 0, samples at the rate.

    Parameters as :func:`simulate_continuous`. Raises ControllerDomainError when the law's domain is left (or
    the plant diverges) and CableSlackError when the cable is slack for longer than ``sim.max_slack_s``.
    """
    run = _Run(m, controller, np.zeros(12) if xi0 is None else np.asarray(xi0, dtype=float))
    duration = m.sim.duration_s if duration_s is None else duration_s
    return _simulate_sampled(run, duration, rate_hz, progress, progress_every_s)


class ClosedLoopField:
    """The closed-loop field (84) of a run and its exact Jacobian as a solver's callbacks ``rhs(t, y)`` and
    ``jacobian(t, y)`` (y = (z, xi); the field compiled when the controller is), the initial state ``y0``, and the
    balls' event ``leaves_a_ball(t, y)``; ``evaluations`` counts the field's evaluations."""

    def __init__(self, run: _Run) -> None:
        form = trajectory.symbolic_form(run.traj)
        assert form is not None, "a mission's trajectory has a symbolic form (trajectory.from_mission)"
        field_fn, jac_fn = closed_loop_functions(form[0])
        self._field = compiled.BufferedFunction(compiled.compile_function(field_fn)[0] if run.ctrl.compiled
                                                else field_fn)
        # LSODA asks for the Jacobian a few hundred times per run: interpreted it costs about 0.5 ms a call,
        # while compiling its ~56,000 instructions would take gcc half a minute.
        self._jac = compiled.BufferedFunction(jac_fn)
        plant = np.array([run.plant.M, run.plant.m, run.plant.l, run.plant.g])
        w0, W0 = run.wind.forces(0.0)
        for f in (self._field, self._jac):
            f.inputs[3][:], f.inputs[4][:], f.inputs[5][:], f.inputs[6][:] = w0, W0, run.ctrl.gains.vector(), plant
        every = Schedule(form, [self._field.inputs[2], self._jac.inputs[2]])  # sets q
        self._schedule = every if form[1] else None  # None: q is the same for all t
        self._wind = None if run.constant_wind else run.wind
        self._radii = [r * (1 + BALL_TOLERANCE) for r in run.ctrl.gains.ball_radii]
        self._estimators = run.ctrl.gains.estimators
        self.y0 = np.concatenate([run.z0, run.xi0])
        self.evaluations = 0

    @classmethod
    def from_mission(cls, m: mission_mod.Mission, controller: Controller | None = None) -> ClosedLoopField:
        """The field of a mission (its controller by default), from xi = 0."""
        return cls(_Run(m, controller, np.zeros(12)))

    def _load(self, t: float, f: compiled.BufferedFunction, y: Array) -> None:
        """t, y, the trajectory's segment and (unless constant) the winds at t into f's inputs."""
        if self._schedule is not None:
            self._schedule(t)
        if self._wind is not None:
            f.inputs[3][:], f.inputs[4][:] = self._wind.forces(t)
        f.inputs[0][0] = t
        f.inputs[1][:] = y

    def rhs(self, t: float, y: Array) -> Array:
        """(z, xi)' at (t, y)."""
        self.evaluations += 1
        self._load(t, self._field, y)
        return self._field.evaluate()[0].copy()

    def jacobian(self, t: float, y: Array) -> Array:
        """d(z, xi)'/dy at (t, y), 24 x 24."""
        self._load(t, self._jac, y)
        return self._jac.evaluate()[0].reshape(24, 24, order="F").copy()

    def leaves_a_ball(self, t: float, y: Array) -> float:
        """min over the estimates of (radius - norm) (the radii with the domain's tolerance): it crosses 0
        downwards where an estimate leaves its ball; 1 without estimators."""
        if not self._estimators:
            return 1.0
        r = self._radii
        a0, a1, a2, b0, b1, b2, c0, c1, c2, d0, d1, d2 = y[12:24].tolist()  # the norms as np.linalg.norm's
        return min(r[0] - math.sqrt(a0 * a0 + a1 * a1 + a2 * a2), r[1] - math.sqrt(b0 * b0 + b1 * b1 + b2 * b2),
                   r[2] - math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), r[3] - math.sqrt(d0 * d0 + d1 * d1 + d2 * d2))

    def solver(self, duration: float, rtol: float, atol: float, method: str) -> OdeSolver:
        """scipy's solver ``method`` over [0, duration] from y0 (with the Jacobian where the method uses one)."""
        options = {"jac": self.jacobian} if method in ("LSODA", "BDF", "Radau") else {}
        return solver_class(method)(self.rhs, 0.0, self.y0, duration, rtol=rtol, atol=atol, **options)


def _simulate_continuous(run: _Run, duration: float, sample_hz: float, progress: Progress | None, rtol: float,
                         atol: float, method: str, progress_every_s: float) -> ClosedLoopResult:
    """One solver over the whole run (restarts would cost LSODA its step size and order), stepped by
    :func:`integrate`: progress is reported as simulated time advances, the balls are watched by a terminal event,
    a non-finite state makes the integrator fail."""
    solver_class(method)  # importing scipy.integrate (~0.6 s) is the command's start-up, not the run's time
    start = time.perf_counter()
    field = ClosedLoopField(run)
    g = run.ctrl.gains
    n_samples = int(math.floor(duration * sample_hz + 1e-9)) + 1
    t_eval = np.arange(n_samples) / sample_hz
    y0 = field.y0
    reason = domain_reason(g, y0[:12], y0[12:])
    if reason is not None:
        raise ControllerDomainError(reason, 0.0, _finish(run, t_eval[:0], np.zeros((0, 24)), start, 0))
    reporter = None if progress is None else _Reporter(progress, progress_every_s, run.traj)
    with np.errstate(over="ignore", invalid="ignore"):
        sol = integrate(field.solver(duration, rtol, atol, method), t_eval, field.leaves_a_ball, reporter)
    states = sol.y
    finite = np.all(np.isfinite(states), axis=1)
    good = int(np.argmin(finite)) if not np.all(finite) else states.shape[0]
    if sol.t_event is not None and sol.y_event is not None:
        t_bad, y_bad = sol.t_event, sol.y_event
        reason = domain_reason(g, y_bad[:12], y_bad[12:]) or "an estimate left its ball"
    elif sol.failure is not None or good < states.shape[0]:
        t_bad = float(sol.t[good]) if good < sol.t.size else float(sol.t[-1]) if sol.t.size else 0.0
        reason = "the state or an estimate is not finite" + (f" ({sol.failure})" if sol.failure else "")
    if reason is not None:
        raise ControllerDomainError(reason, t_bad, _finish(run, sol.t[:good], states[:good], start,
                                                           field.evaluations))
    return _finish(run, sol.t, states, start, field.evaluations)


SOLVERS = ("LSODA", "BDF", "Radau", "RK45", "RK23", "DOP853")   # scipy.integrate's, by name


def solver_class(method: str) -> type[OdeSolver]:
    """scipy's solver class of that name (one of :data:`SOLVERS`), imported here: scipy.integrate costs a command
    about half a second to import, and only the continuous loop needs it."""
    import scipy.integrate

    if method not in SOLVERS:
        raise ValueError(f"unknown solver {method!r}: one of {', '.join(SOLVERS)}")
    solver: type[OdeSolver] = getattr(scipy.integrate, method)
    return solver


@dataclass(frozen=True)
class Solution:
    """What :func:`integrate` returns: the samples reached (t, and y of shape (N, n)), the first root of the event
    (t_event, y_event; None when none was met) and the solver's failure message (None when it did not fail)."""

    t: Array
    y: Array
    t_event: float | None
    y_event: Array | None
    failure: str | None


class _Reporter:
    """Calls ``progress(t, error)`` each ``every_s`` of simulated time, from the solver's accepted steps."""

    def __init__(self, progress: Progress, every_s: float, traj: trajectory.Trajectory) -> None:
        self.progress, self.every_s, self.traj, self.next_s = progress, every_s, traj, every_s

    def __call__(self, t: float, y: Array) -> None:
        if t >= self.next_s:
            self.progress(float(self.next_s), float(np.linalg.norm(y[0:3] - self.traj.jet(t, 0)[0])))
            self.next_s += self.every_s * max(1.0, math.floor((t - self.next_s) / self.every_s) + 1)


def integrate(solver: OdeSolver, t_eval: Array, event: Callable[[float, Array], float],
              on_step: Callable[[float, Array], None] | None = None) -> Solution:
    """Step ``solver`` to its end and sample it at the increasing times ``t_eval``, stopping at the first root of
    ``event(t, y)`` where it crosses zero downwards (found by brentq on the step's dense output).

    The numbers are solve_ivp's with ``t_eval`` and one terminal event of direction -1 (the same steps, the same
    interpolants, the same root search), for a fraction of its per-step cost: the event is checked on the step's
    end, and the samples in a step are interpolated all at once from the step's dense output (built only for a
    step that holds a sample or the root)."""
    n = t_eval.size
    ys = np.empty((n, solver.n))
    times = t_eval.tolist()
    done, g_old = 0, event(solver.t, solver.y)
    while solver.status == "running":
        message = solver.step()
        if solver.status == "failed":
            return Solution(t_eval[:done], ys[:done], None, None, message or "the solver failed")
        t, y = solver.t, solver.y
        if on_step is not None:
            on_step(t, y)
        g_new, root = event(t, y), None
        if g_old >= 0 >= g_new:
            from scipy.optimize import brentq   # only where an event is crossed

            sol = solver.dense_output()
            root = float(brentq(lambda s: event(s, sol(s)), solver.t_old, t, xtol=4 * EPS, rtol=4 * EPS))
        g_old = g_new
        reached = bisect.bisect_right(times, t if root is None else root, done)
        if reached > done:
            ys[done:reached] = solver.dense_output()(t_eval[done:reached]).T
            done = reached
        if root is not None:
            return Solution(t_eval[:done], ys[:done], root, solver.dense_output()(root), None)
    return Solution(t_eval[:done], ys[:done], None, None, None)


def _finish(run: _Run, t: Array, y: Array, start: float, count: int, u: Array | None = None,
            desired: Array | None = None) -> ClosedLoopResult:
    return run.result(t, y[:, :12], y[:, 12:], u, desired, time.perf_counter() - start, count)


def _simulate_sampled(run: _Run, duration: float, rate_hz: float, progress: Progress | None,
                      progress_every_s: float) -> ClosedLoopResult:
    start = time.perf_counter()
    plant = _EmulatedAutopilot(run, rate_hz)
    period = plant.dt  # 1/rate_hz to the microsecond, as the bridge's step
    n = int(math.floor(duration * rate_hz + 1e-9)) + 1
    t = np.arange(n, dtype=np.float64) * period
    zs, xis, us, desired = np.zeros((n, 12)), np.zeros((n, 12)), np.zeros((n, 3)), np.zeros((n, 3))
    zs[0] = plant.plant.z  # then each period's state is written here by the plant, and the period reads it there
    control = ControlPeriod(run.ctrl, run.traj, run.xi0,
                            inner_loop=inner_loop(run.mission, run.ctrl.gains, run.ctrl.compiled))
    next_report = progress_every_s
    max_slack_s = run.mission.sim.max_slack_s
    bridge_plant = plant.plant

    def so_far(count: int) -> ClosedLoopResult:
        return plant.truth(_finish(run, t[:count], np.hstack([zs[:count], xis[:count]]), start, count,
                                   us[:count], desired[:count]))

    times = t.tolist()
    measured = control.inner_loop is not None  # only an inner loop reads the vehicle's attitude and rates
    for k, tk in enumerate(times):
        z = zs[k]
        try:
            step = control(tk, z, period, attitude=plant.attitude, rates=plant.rates) if measured \
                else control(tk, z, period)
        except OutOfDomain as exc:
            raise ControllerDomainError(exc.reason, exc.t, so_far(k)) from None
        xis[k], us[k], desired[k] = step.xi, step.u, step.jet[0]
        if k + 1 < n:
            try:
                zs[k + 1] = plant(tk, step.demand)
            except PlantError as exc:
                raise ControllerDomainError(f"the state diverged: {exc}", times[k + 1], so_far(k + 1)) from None
            if bridge_plant.slack_time_s > max_slack_s:
                raise CableSlackError(f"the cable was slack for {bridge_plant.slack_time_s:.3f} s in all, beyond "
                                      f"sim.max_slack_s = {max_slack_s:g} s", times[k + 1], so_far(k + 1))
        if progress is not None and tk >= next_report - 1e-9:
            progress(tk, float(np.linalg.norm(z[0:3] - step.jet[0])))
            next_report += progress_every_s
    return so_far(n)


class _EmulatedAutopilot:
    """The SITL bridge's emulated autopilot (vehicle, plant and winds), sans-IO, as ``fly`` flies it.

    The autopilot's step is the period (``autopilot.telemetry_hz`` set to the rate; the bridge rounds it to a
    whole microsecond). The flight starts as the app starts it: a setpoint stream, arm, OFFBOARD, then the step of
    t = 0, which has no physics. Each call then sends the force held over the next period in the mission's
    output mode (packed by a codec with the app's ids and taken from those bytes as the bridge takes a datagram)
    and takes one step; the true state is read back from the autopilot's plant (its telemetry streams are switched
    off with SET_MESSAGE_INTERVAL: they would only be dropped). It keeps the slack state of every sample (the
    first: taut at the initial state).
    """

    def __init__(self, run: _Run, rate_hz: float) -> None:
        m = run.mission
        m = dataclasses.replace(m, autopilot=dataclasses.replace(m.autopilot, telemetry_hz=rate_hz))
        self.run, self.autopilot = run, scenario.autopilot(m)
        self.output = output_mode(m)
        self.target = (m.autopilot.system_id, m.autopilot.component_id)
        self.codec, self.parser = Codec(m.link.system_id, m.link.component_id), Codec(255, 0)
        self.slack: list[bool] = [False]
        self._start()

    @property
    def attitude(self) -> Array:
        """The vehicle's attitude (FRD -> NED quaternion), as its telemetry reports it to the app."""
        return self.autopilot.vehicle.q

    @property
    def rates(self) -> Array:
        """The vehicle's body rates (FRD, rad/s), as its telemetry reports them."""
        return self.autopilot.vehicle.rates_frd_rad_s

    @property
    def plant(self) -> Plant:
        return self.autopilot.plant

    @property
    def dt(self) -> float:
        return self.autopilot.dt

    def _send(self, msg: mavlink.MAVLink_message | Fields) -> None:
        """Pack msg as the app does and hand the bytes to the autopilot as the bridge does."""
        self.autopilot.handle_datagram(self.parser, self.codec.frame(msg))

    def _setpoint(self, u: Array | Demand) -> mavlink.MAVLink_message | Fields:
        """The output mode's setpoint of u, as the app builds it (thrust_body: the payload's values, the same
        bytes as the message)."""
        if isinstance(self.output, ThrustBodyOutput):
            return self.output.payload(u, self.autopilot.boot_ms, self.target)
        return self.output.setpoint(u, self.autopilot.boot_ms, self.target)[0]

    def _start(self) -> None:
        ap, hover = self.autopilot, np.array([0.0, 0.0, (self.run.plant.M + self.run.plant.m) * self.run.plant.g])
        streams = [(self.target[1], msg_id) for msg_id in VEHICLE_STREAMS]
        streams += [(self.run.mission.autopilot.load_component_id, msg_id) for msg_id in LOAD_STREAMS]
        for component, msg_id in streams:  # no telemetry: the state is read from the plant
            self._send(mavlink.MAVLink_command_long_message(self.target[0], component,
                                                            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, -1,
                                                            0, 0, 0, 0, 0))
        for _ in range(2):  # the stream OFFBOARD needs (>= 2 Hz), as the app's before arming
            self._send(self._setpoint(hover))
        self._send(mavlink.MAVLink_command_long_message(*self.target, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0,
                                                        0, 0, 0, 0, 0))
        self._send(mavlink.MAVLink_command_long_message(*self.target, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *MODE_OFFBOARD,
                                                        0, 0, 0, 0))
        ap.tick()  # the step of t = 0: the physics starts after it
        if not (ap.armed and ap.mode == MODE_OFFBOARD and ap.flying and ap.time_s == 0.0):
            raise RuntimeError(f"the emulated autopilot did not start the flight (mode {ap.mode_name}, "
                               f"armed {ap.armed})")
        ap.drain()

    def __call__(self, t: float, u: Array | Demand) -> list[float]:
        """Send u's setpoint and take one step; the state then (p, P, v, V), ENU, as floats."""
        ap = self.autopilot
        self._send(self._setpoint(u))
        ap.tick()
        plant = ap.plant
        self.slack.append(plant.slack)
        return plant.state

    def truth(self, result: ClosedLoopResult) -> ClosedLoopResult:
        """The result with the plant's slack flags, and zero tension where the cable was slack (elsewhere (5)
        at the sample, which the taut plant satisfies)."""
        slack = np.array(self.slack[:len(result.t_s)], dtype=bool)
        return dataclasses.replace(result, slack=slack, tension_n=np.where(slack, 0.0, result.tension_n))
