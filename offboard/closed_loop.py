"""The offline closed loop of `slungload sim`: the plant with the mission's winds, closed by the controller
u_cl of (82) with its estimator state xi (Theorem 7.20, (84)).

Two modes:
- continuous (``rate_hz=None``): the paper's continuous-time law on the paper's rigid plant (4); (z, xi) in
  R^24 integrated by scipy's solve_ivp (LSODA by default, given the exact Jacobian of the closed-loop field from
  CasADi's AD), sampled at ``sim.sample_hz``. Taut, (4) is exactly the bridge's physics; a tension <= 0 there
  is where a real cable would go slack, and counts as slack;
- sampled (``rate_hz`` given): as the app does, u = u_cl(t_k, z_k, xi_k) held over each period and xi
  integrated over the period by one Euler step (Controller.step, as the app calls it); the plant stepped over
  each period with the force and the winds held, as the SITL bridge steps it: the bridge's own slack-capable
  :class:`sim_bridge.plant.Plant` (``plant.cable_model = "hybrid"``, the default), or classical Runge-Kutta
  on (4) (``substeps`` steps per period, compiled; ``"rigid"``). Samples at the rate.

Winds: the bridge's models (:mod:`sim_bridge.wind`): constant, the paper's sinusoidal winds of simulation
(5), Dryden turbulence.

The law is undefined outside its domain (an estimate out of its ball, ||P - p|| = 0, a non-finite value):
the run then stops with :class:`ControllerDomainError`, which carries the samples so far.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import casadi as ca
import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from offboard import mission as mission_mod
from offboard import preflight, trajectory
from offboard.control import compiled, law
from offboard.control.controller import Controller
from offboard.model import disturbances, tension
from sim_bridge import wind as wind_mod
from sim_bridge.plant import Plant, PlantError, PlantParams

Array = NDArray[np.float64]
Progress = Callable[[float, float], None]
# Relative slack on the estimates' balls before the run is declared out of the domain (the projection keeps
# the closed balls invariant in continuous time; the sampled mode's Euler step may overshoot by O(dt^2)).
BALL_TOLERANCE = 1e-6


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
    """The rigid plant (4) with the tension (5) (ERRATA 9 layout) as a CasADi expression; plant = (M, m, l, g).
    The same equations as offboard.model.dynamics (a test checks they agree)."""
    M, m, l, g = plant[0], plant[1], plant[2], plant[3]
    p, P, v, V = z[0:3], z[3:6], z[6:9], z[9:12]
    n = (P - p) / l
    T = ca.dot((m * u + m * W - M * w) / (m + M), n) + m * M * ca.sumsqr(V - v) / ((m + M) * l)
    e3 = ca.DM([0.0, 0.0, 1.0])
    return ca.vertcat(v, V, T / m * n - g * e3 + w / m, u / M - T / M * n - g * e3 + W / M)


@lru_cache(maxsize=1)
def closed_loop_functions() -> tuple[ca.Function, ca.Function]:
    """The closed-loop field (84) F(y, jet, w, W, prm, plant) -> y_dot with y = (z, xi), and its Jacobian
    in y, both exact (AD)."""
    y, jet = ca.SX.sym("y", 24), ca.SX.sym("jet", 15)
    w, W = ca.SX.sym("w", 3), ca.SX.sym("W", 3)
    prm, plant = ca.SX.sym("prm", len(law.PARAM_NAMES)), ca.SX.sym("plant", 4)
    u, xi_dot = law.law_function()(y[0:12], y[12:24], jet, prm)
    y_dot = ca.vertcat(plant_field(y[0:12], u, w, W, plant), xi_dot)
    args, names = [y, jet, w, W, prm, plant], ["y", "jet", "w", "W", "prm", "plant"]
    field = ca.Function("closed_loop", args, [y_dot], names, ["y_dot"])
    jac = ca.Function("closed_loop_jac", args, [ca.densify(ca.jacobian(y_dot, y))], names, ["jac"])
    return field, jac


def domain_reason(ctrl: Controller, y: Array) -> str | None:
    """Why (z, xi) is outside the law's domain, or None."""
    if not np.all(np.isfinite(y)):
        return "the state or an estimate is not finite"
    g = ctrl.gains
    if np.linalg.norm(y[3:6] - y[0:3]) < 1e-9:
        return "||P - p|| = 0: the cable direction n is undefined"
    if not ctrl.gains.estimators:
        return None
    for name, block, radius in (("d_T", 12, g.d_hat_bound), ("D_T", 15, g.D_hat_bound),
                                ("d_tau", 18, g.d_hat_bound), ("D_tau", 21, g.D_hat_bound)):
        size = float(np.linalg.norm(y[block:block + 3]))
        if size > radius * (1 + BALL_TOLERANCE):
            return f"||{name}|| = {size:.6f} left its ball of radius {radius}"
    return None


class _Run:
    """What one run needs: the mission's trajectory, winds, plant and controller."""

    def __init__(self, m: mission_mod.Mission, ctrl: Controller | None, xi0: Array) -> None:
        self.traj = trajectory.from_mission(m.trajectory)
        self.wind = wind_mod.from_mission(m)
        self.constant_wind = m.wind.model == "constant"
        self.mission = m
        self.plant = preflight.plant_params(m)
        self.ctrl = ctrl or Controller.from_mission(m)
        self.z0 = preflight.initial_state(m, self.traj)
        self.xi0 = xi0 if self.ctrl.gains.estimators else np.zeros(12)

    def result(self, t: Array, z: Array, xi: Array, u: Array | None, wall: float, count: int) -> ClosedLoopResult:
        """Fill in the force (recomputed where not given), tension, desired position and winds at the samples."""
        n = t.size
        us, tens, ws, Ws = np.zeros((n, 3)), np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3))
        jets = self.traj.jet(t, 4) if n else np.zeros((5, 0, 3))
        for k in range(n):
            ws[k], Ws[k] = self.wind.forces(float(t[k]))
            us[k] = u[k] if u is not None else self.ctrl.evaluate_into(z[k], xi[k], jets[:, k])[0]
            tens[k] = float(tension(self.plant, z[k], us[k], ws[k], Ws[k]))
        d_true = D_true = None
        if self.constant_wind:
            d_true, D_true = disturbances(self.plant, *self.wind.forces(0.0))
        return ClosedLoopResult(t_s=t, z=z, xi=xi, u=us, tension_n=tens, desired_m=jets[0].reshape(n, 3),
                                w_n=ws, W_n=Ws, d_true=d_true, D_true=D_true, wall_s=wall, rhs_evaluations=count)


def simulate(m: mission_mod.Mission, *, duration_s: float | None = None, rate_hz: float | None = None,
             progress: Progress | None = None, controller: Controller | None = None, rtol: float = 1e-8,
             atol: float = 1e-9, method: str = "LSODA", substeps: int = 2, progress_every_s: float = 1.0,
             xi0: Array | None = None) -> ClosedLoopResult:
    """Run the closed loop (84) of a mission from t = 0 for ``duration_s`` (default sim.duration_s).

    Parameters
    ----------
    m : the mission (plant, winds, trajectory, initial state, controller).
    duration_s : simulated seconds; default ``m.sim.duration_s``.
    rate_hz : None: the continuous-time law, samples at ``m.sim.sample_hz``; a rate: the zero-order-hold
        loop of the app at that rate, samples at the rate.
    progress : ``progress(t_sim: float, error_m: float) -> None``, called every ``progress_every_s`` of
        simulated time with the load's position error at about that time.
    controller : a prebuilt Controller (default: ``Controller.from_mission(m)``, compiled when possible).
    rtol, atol, method : solve_ivp's tolerances and method (continuous mode).
    substeps : Runge-Kutta steps per control period (sampled mode).
    progress_every_s : simulated seconds between progress reports.
    xi0 : the estimator state at t = 0 (default zeros, as in the paper's simulations).

    Raises ControllerDomainError (with the samples so far) when the law's domain is left.
    """
    run = _Run(m, controller, np.zeros(12) if xi0 is None else np.asarray(xi0, dtype=float))
    duration = m.sim.duration_s if duration_s is None else duration_s
    if rate_hz is not None:
        return _simulate_sampled(run, duration, rate_hz, substeps, progress, progress_every_s)
    return _simulate_continuous(run, duration, m.sim.sample_hz, progress, rtol, atol, method, progress_every_s)


def _simulate_continuous(run: _Run, duration: float, sample_hz: float, progress: Progress | None, rtol: float,
                         atol: float, method: str, progress_every_s: float) -> ClosedLoopResult:
    """One solve_ivp call over the whole run (restarts would cost LSODA its step size and order): progress
    is reported from the field's evaluations as simulated time advances, the balls are watched by a
    terminal event, a non-finite state makes the integrator fail."""
    start = time.perf_counter()
    field_fn, jac_fn = closed_loop_functions()
    field = compiled.BufferedFunction(compiled.compile_function(field_fn)[0] if run.ctrl.compiled else field_fn)
    # LSODA asks for the Jacobian a few hundred times per run: interpreted it costs about 0.5 ms a call,
    # while compiling its ~56,000 instructions would take gcc half a minute.
    jac = compiled.BufferedFunction(jac_fn)
    prm = run.ctrl.gains.vector()
    plant = np.array([run.plant.M, run.plant.m, run.plant.l, run.plant.g])
    for f in (field, jac):
        f.inputs[4][:], f.inputs[5][:] = prm, plant
    count, next_report = 0, progress_every_s

    def load(f: compiled.BufferedFunction, t: float, y: Array) -> None:
        w, W = run.wind.forces(t)
        f(y, run.traj.jet(t, 4).ravel(), w, W)

    def rhs(t: float, y: Array) -> Array:
        nonlocal count, next_report
        count += 1
        if progress is not None and t >= next_report:
            progress(float(next_report), float(np.linalg.norm(y[0:3] - run.traj.jet(t, 0)[0])))
            next_report += progress_every_s * max(1.0, math.floor((t - next_report) / progress_every_s) + 1)
        load(field, t, y)
        return field.outputs[0].copy()

    def jacobian(t: float, y: Array) -> Array:
        load(jac, t, y)
        return jac.outputs[0].reshape(24, 24, order="F").copy()

    g = run.ctrl.gains
    radii = np.array([g.d_hat_bound, g.D_hat_bound, g.d_hat_bound, g.D_hat_bound]) * (1 + BALL_TOLERANCE)

    def leaves_a_ball(t: float, y: Array) -> float:
        if not g.estimators:
            return 1.0
        return float(np.min(radii - np.linalg.norm(y[12:24].reshape(4, 3), axis=1)))

    leaves_a_ball.terminal = True  # type: ignore[attr-defined]
    leaves_a_ball.direction = -1  # type: ignore[attr-defined]

    n_samples = int(math.floor(duration * sample_hz + 1e-9)) + 1
    t_eval = np.arange(n_samples) / sample_hz
    y0 = np.concatenate([run.z0, run.xi0])
    reason = domain_reason(run.ctrl, y0)
    if reason is not None:
        raise ControllerDomainError(reason, 0.0, _finish(run, [t_eval[:0]], [np.zeros((0, 24))], start, 0))
    kwargs = {"jac": jacobian} if method in ("LSODA", "BDF", "Radau") else {}
    with np.errstate(over="ignore", invalid="ignore"):
        sol = solve_ivp(rhs, (0.0, duration), y0, method=method, t_eval=t_eval, rtol=rtol, atol=atol,
                        events=leaves_a_ball, **kwargs)
    states = sol.y.T
    finite = np.all(np.isfinite(states), axis=1)
    good = int(np.argmin(finite)) if not np.all(finite) else states.shape[0]
    if sol.status == 1 and sol.t_events[0].size:
        t_bad = float(sol.t_events[0][0])
        reason = domain_reason(run.ctrl, sol.y_events[0][0]) or "an estimate left its ball"
    elif sol.status != 0 or good < states.shape[0]:
        t_bad = float(sol.t[good]) if good < sol.t.size else float(sol.t[-1]) if sol.t.size else 0.0
        reason = f"the state or an estimate is not finite ({sol.message})"
    if reason is not None:
        raise ControllerDomainError(reason, t_bad, _finish(run, [sol.t[:good]], [states[:good]], start, count))
    return _finish(run, [sol.t], [states], start, count)


def _finish(run: _Run, ts: list[Array], ys: list[Array], start: float, count: int,
            us: list[Array] | None = None) -> ClosedLoopResult:
    t = np.concatenate(ts)
    y = np.concatenate(ys) if ys else np.zeros((0, 24))
    u = np.concatenate(us) if us else None
    return run.result(t, y[:, :12], y[:, 12:], u, time.perf_counter() - start, count)


@lru_cache(maxsize=4)
def plant_step_function(substeps: int) -> ca.Function:
    """The plant (4) over one control period with the force held: ``substeps`` classical Runge-Kutta steps.
    Inputs (z, u, w[3 x (2 substeps + 1)], W[same], plant, period): the winds at the stage times
    t + j period / (2 substeps), j = 0 .. 2 substeps."""
    z, u, plant, period = ca.SX.sym("z", 12), ca.SX.sym("u", 3), ca.SX.sym("plant", 4), ca.SX.sym("period")
    stages = 2 * substeps + 1
    w, W = ca.SX.sym("w", 3, stages), ca.SX.sym("W", 3, stages)
    h = period / substeps
    x = z
    for j in range(substeps):
        def f(zz: ca.SX, k: int) -> ca.SX:
            return plant_field(zz, u, w[:, 2 * j + k], W[:, 2 * j + k], plant)

        k1 = f(x, 0)
        k2 = f(x + h / 2 * k1, 1)
        k3 = f(x + h / 2 * k2, 1)
        k4 = f(x + h * k3, 2)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(f"plant_rk4_{substeps}", [z, u, w, W, plant, period], [x],
                       ["z", "u", "w", "W", "plant", "period"], ["z_next"])


def _simulate_sampled(run: _Run, duration: float, rate_hz: float, substeps: int, progress: Progress | None,
                      progress_every_s: float) -> ClosedLoopResult:
    start = time.perf_counter()
    period = 1.0 / rate_hz
    n = int(math.floor(duration * rate_hz + 1e-9)) + 1
    t = np.arange(n) * period
    jets = run.traj.jet(t, 4)
    zs, xis, us = np.zeros((n, 12)), np.zeros((n, 12)), np.zeros((n, 3))
    z, xi = run.z0.copy(), run.xi0.copy()
    hybrid = _BridgePlant(run, period) if run.mission.plant.cable_model == "hybrid" else None
    advance = hybrid or _rigid_plant_step(run, period, substeps)
    next_report = progress_every_s
    for k in range(n):
        reason = domain_reason(run.ctrl, np.concatenate([z, xi]))
        if reason is not None:
            raise ControllerDomainError(reason, float(t[k]), _finish(run, [t[:k]], [np.hstack([zs[:k], xis[:k]])],
                                                                     start, k, [us[:k]]))
        u, xi_next = run.ctrl.step(z, xi, jets[:, k], period)
        zs[k], xis[k], us[k] = z, xi, u
        if k + 1 < n:
            try:
                z = advance(float(t[k]), z, u)
            except PlantError as exc:
                raise ControllerDomainError(f"the state diverged: {exc}", float(t[k + 1]),
                                            _finish(run, [t[:k + 1]], [np.hstack([zs[:k + 1], xis[:k + 1]])],
                                                    start, k + 1, [us[:k + 1]])) from None
            xi = xi_next
            if hybrid is not None and hybrid.plant.slack_time_s > run.mission.sim.max_slack_s:
                result = _finish(run, [t[:k + 1]], [np.hstack([zs[:k + 1], xis[:k + 1]])], start, k + 1, [us[:k + 1]])
                raise CableSlackError(f"the cable was slack for {hybrid.plant.slack_time_s:.3f} s in all, beyond "
                                      f"sim.max_slack_s = {run.mission.sim.max_slack_s:g} s", float(t[k + 1]),
                                      hybrid.truth(result))
        if progress is not None and t[k] >= next_report - 1e-9:
            progress(float(t[k]), float(np.linalg.norm(zs[k, 0:3] - jets[0, k])))
            next_report += progress_every_s
    result = _finish(run, [t], [np.hstack([zs, xis])], start, n, [us])
    return result if hybrid is None else hybrid.truth(result)


class _BridgePlant:
    """The SITL bridge's plant, stepped as the bridge steps it (force and winds held over the period); it keeps
    the true tension and slack state of every sample (the first: taut at the initial state)."""

    def __init__(self, run: _Run, period: float) -> None:
        self.run, self.period = run, period
        self.plant = Plant(PlantParams.from_mission(run.mission))
        z0 = run.z0
        self.plant.reset(z0[0:3], z0[3:6], z0[6:9], z0[9:12])
        self.slack: list[bool] = [False]
        self.tension_n: list[float] = [math.nan]

    def __call__(self, t: float, z: Array, u: Array) -> Array:
        self.plant.step(self.period, u, *self.run.wind.forces(t))
        self.slack.append(bool(self.plant.slack))
        self.tension_n.append(float(self.plant.tension_n))
        return self.plant.z.copy()

    def truth(self, result: ClosedLoopResult) -> ClosedLoopResult:
        """The result with the plant's slack flags, and zero tension where the cable was slack (elsewhere (5)
        at the sample, which the taut plant satisfies)."""
        slack = np.array(self.slack[:len(result.t_s)], dtype=bool)
        return dataclasses.replace(result, slack=slack, tension_n=np.where(slack, 0.0, result.tension_n))


def _rigid_plant_step(run: _Run, period: float, substeps: int) -> Callable[[float, Array, Array], Array]:
    """Classical Runge-Kutta on (4) over one period (compiled), the winds at the stage times."""
    base = plant_step_function(substeps)
    step = compiled.BufferedFunction(compiled.compile_function(base)[0] if run.ctrl.compiled else base)
    step.inputs[4][:] = [run.plant.M, run.plant.m, run.plant.l, run.plant.g]
    step.inputs[5][:] = period
    stage_offsets = np.arange(2 * substeps + 1) * period / (2 * substeps)
    winds_w, winds_W = np.zeros((2 * substeps + 1, 3)), np.zeros((2 * substeps + 1, 3))

    def advance(t: float, z: Array, u: Array) -> Array:
        for j, offset in enumerate(stage_offsets):
            winds_w[j], winds_W[j] = run.wind.forces(t + offset)
        return step(z, u, winds_w.ravel(), winds_W.ravel())[0].copy()   # (3, stages) column-major

    return advance
