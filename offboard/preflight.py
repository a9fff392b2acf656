"""Preflight: what makes a mission flyable, beyond the types and ranges :mod:`offboard.mission` checks.

Errors (the law would be undefined or the mission impossible; exit 2 everywhere):
- the initial state is off the cable constraint (2) by more than 1e-6 (m, and m/s for its second component);
- the load is buoyant (Remark 3.1), or the trajectory fails (6a);
- the controller's constants are undefined: epsilon <= 0 of (36) (which also breaks (16c)), beta at or above its
  bound of Remark 7.2, projection radii not ordered (d_bound < d_hat_bound, D_bound < D_hat_bound; Definition 2);
- a trajectory that cannot be built (waypoints).
Warnings (assumptions a mission may knowingly break; errors under ``check --strict``):
- the simulated winds exceed the controller's bounds: sup ||d|| > d_bound or sup ||D|| > D_bound, with (d, D) of (11)
  from the plant's true parameters;
- time-varying or turbulent winds (the law assumes constant winds), estimators off.

The simulated winds are the mission's constant forces unless the caller samples a time-varying model (the
models live with the simulated world, :func:`offboard.sim.world.wind_samples`; preflight stays free of it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from offboard.kernel import mission as mission_mod
from offboard.control import double_integrator
from offboard.control.flatness import Feasibility, feasibility
from offboard.kernel.model import Params, constraint, disturbances, is_buoyant
from offboard.kernel.trajectory import TrajectoryError, from_mission

Array = NDArray[np.float64]
CONSTRAINT_TOL = 1e-6


@dataclass(frozen=True)
class Finding:
    """One error or warning: the mission key it concerns and why."""

    key: str
    reason: str


@dataclass
class Report:
    """The verdict on a mission and the figures behind it."""

    errors: list[Finding] = field(default_factory=list)
    warnings: list[Finding] = field(default_factory=list)
    figures: dict[str, float | list[float] | str] = field(default_factory=dict)

    def verdict(self, strict: bool = False) -> bool:
        """True when the mission may fly (no errors; and no warnings when strict)."""
        return not self.errors and not (strict and self.warnings)


def constant_winds(m: mission_mod.Mission, count: int = 2) -> tuple[Array, Array]:
    """The mission's constant winds (w on the load, W on the vehicle), N, as samples of shape (count, 3)."""
    w = np.tile(np.asarray(m.wind.load_force_n, dtype=float), (count, 1))
    W = np.tile(np.asarray(m.wind.vehicle_force_n, dtype=float), (count, 1))
    return w, W


def _controller_constants(m: mission_mod.Mission, feas: Feasibility, report: Report) -> None:
    c = m.controller
    u_bar = double_integrator.u_bar(c.kp, c.sigma_p, c.kd, c.sigma_d)
    beta_bound = double_integrator.beta_bound(c.kp, c.kd)
    epsilon = feas.inf_gravity_m_s2 - (u_bar + c.d_hat_bound)
    report.figures.update(
        u_bar_m_s2=u_bar, beta_bound=beta_bound, epsilon_m_s2=epsilon,
        margin_16c_m_s2=feas.margin_16c(c.d_bound),
    )
    if epsilon <= 0:
        report.errors.append(Finding("controller.d_hat_bound",
                                     f"epsilon of (36) = inf ||g(t)|| - (u_bar + d_hat_bound) "
                                     f"= {feas.inf_gravity_m_s2:.3f} - ({u_bar:.3f} + {c.d_hat_bound:.3f}) = "
                                     f"{epsilon:.3f} <= 0: the thrust direction n_cl (38a) is undefined"))
    if c.beta >= beta_bound:
        report.errors.append(Finding("controller.beta", f"beta = {c.beta} must be < kd / (1 + kd^2 / (4 kp)) = "
                                     f"{beta_bound:.4f} (Remark 7.2)"))
    for bound, hat in (("d_bound", "d_hat_bound"), ("D_bound", "D_hat_bound")):
        if getattr(c, bound) >= getattr(c, hat):
            report.errors.append(Finding(f"controller.{hat}", f"{hat} = {getattr(c, hat)} must exceed {bound} = "
                                         f"{getattr(c, bound)} (projection radii, Definition 2)"))


def _winds(m: mission_mod.Mission, params: Params, w: Array, W: Array, report: Report) -> None:
    d, D = disturbances(params, w, W)
    sup_d, sup_D = float(np.linalg.norm(d, axis=-1).max()), float(np.linalg.norm(D, axis=-1).max())
    report.figures.update(true_d_norm_m_s2=sup_d, true_D_norm_m_s2=sup_D)
    if m.wind.model == "constant":
        report.figures.update(d_true=d[0].tolist(), D_true=D[0].tolist())
    c = m.controller
    if sup_d > c.d_bound:
        report.warnings.append(Finding("controller.d_bound",
                                       f"the simulated wind gives ||d|| = {sup_d:.3f} m/s^2 above "
                                       f"d_bound = {c.d_bound} (11)"))
    if sup_D > c.D_bound:
        report.warnings.append(Finding("controller.D_bound",
                                       f"the simulated winds give ||D|| = {sup_D:.3f} m/s^2 above "
                                       f"D_bound = {c.D_bound} (11)"))
    if m.wind.model != "constant":
        report.warnings.append(Finding("wind.model", f"{m.wind.model!r} winds vary in time; the law assumes constant "
                                       "winds (Section III)"))


def check(m: mission_mod.Mission, winds: tuple[Array, Array] | None = None) -> Report:
    """Check a validated mission: feasibility, the controller's constants, the winds against the bounds.

    ``winds``: the simulated winds (w, W) sampled over the flight, N, shapes (k, 3); default the mission's
    constant forces (:func:`constant_winds`).
    """
    report = Report()
    params = mission_mod.plant_params(m)
    try:
        traj = from_mission(m.trajectory)
    except TrajectoryError as exc:
        report.errors.append(Finding("trajectory.points_m", str(exc)))
        return report
    z0 = mission_mod.initial_state(m, traj)
    off = np.abs(constraint(params, z0)) * np.array([params.l / 2, params.l / 2])
    report.figures["initial_constraint_error"] = float(off.max())
    if off[0] > CONSTRAINT_TOL:
        report.errors.append(Finding("initial.vehicle_position_m", f"|P - p| = "
                                     f"{np.linalg.norm(z0[3:6] - z0[0:3]):.6f} m is not the cable length "
                                     f"{params.l} m (constraint (2))"))
    elif off[1] > CONSTRAINT_TOL:
        report.errors.append(Finding("initial.vehicle_velocity_m_s", f"<P - p, V - v>/l = {off[1]:.3g} m/s: the "
                                     "cable would stretch (constraint (2), second component)"))
    w, W = constant_winds(m) if winds is None else winds
    if any(is_buoyant(params, wi, atol=1e-6) for wi in w):
        report.errors.append(Finding("wind.load_force_n", f"the load is buoyant: the wind on it cancels its weight "
                                     f"m g e3 = {params.m * params.g:.4f} N (Remark 3.1)"))
    mean_w = np.asarray(m.wind.load_force_n, dtype=float)
    feas = feasibility(traj, params, mean_w, m.sim.duration_s)
    report.figures.update(inf_gravity_m_s2=feas.inf_gravity_m_s2, inf_load_force_n=feas.inf_load_force_n)
    if feas.inf_load_force_n <= 1e-9:
        report.errors.append(Finding("trajectory.kind", "the trajectory fails (6a): m p'' + m g e3 - w vanishes"))
    _controller_constants(m, feas, report)
    _winds(m, params, w, W, report)
    if not m.controller.estimators:
        report.warnings.append(Finding("controller.estimators", "the four estimators are off: the law cannot remove "
                                       "the winds (ablation)"))
    return report
