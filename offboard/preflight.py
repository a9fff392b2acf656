"""Preflight: what makes a mission flyable, beyond the types and ranges :mod:`offboard.mission` checks.

Errors (the law would be undefined or the mission impossible; exit 2 everywhere):
- the initial state is off the cable constraint (2) by more than 1e-6 (m, and m/s for its second component);
- the load is buoyant (Remark 3.1), or the trajectory fails (6a);
- the controller's constants are undefined: epsilon <= 0 of (36) (which also breaks (16c)), beta at or above its
  bound of Remark 7.2, projection radii not ordered (d_bound < d_hat_bound, D_bound < D_hat_bound; Definition 2);
- a trajectory that cannot be built (waypoints);
- a figure that comes out NaN or infinite (numbers that overflow): every comparison with it would be vacuous;
- a quadrotor (``vehicle.kind``) whose rotors cannot carry vehicle and load with a margin: hover (in the mission's
  winds) above 80 % of the four rotors' total thrust (``vehicle.max_rotor_thrust_n``), or at or above PX4's
  MPC_THR_MAX; MPC_THR_MIN not below MPC_THR_MAX.
(Non-finite and absurd values of the keys themselves are refused earlier, by :func:`offboard.kernel.mission.sane`.)
Warnings (assumptions a mission may knowingly break; errors under ``check --strict``):
- the simulated winds exceed the controller's bounds: sup ||d|| > d_bound or sup ||D|| > D_bound, with (d, D) of (11)
  from the plant's true parameters;
- time-varying or turbulent winds (the law assumes constant winds), estimators off;
- a quadrotor flown with ``thrust_body`` (only its z component is used: the vehicle cannot tilt), or a PX4 hover
  thrust (``autopilot.mpc_thr_hover``) that is not the true one.

The simulated winds are the mission's constant forces unless the caller samples a time-varying model (the
models live with the simulated world, :func:`offboard.sim.world.wind_samples`; preflight stays free of it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from offboard.kernel import mission as mission_mod
from offboard.kernel import multirotor
from offboard.kernel.inner_loop import through_rate_loop
from offboard.control import double_integrator
from offboard.control.flatness import Feasibility, feasibility
from offboard.control.sample import compiled_jet_function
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


def _quadrotor(m: mission_mod.Mission, params: Params, w: Array, W: Array, report: Report) -> None:
    """The rotors carry vehicle and load with a margin; PX4's thrust limits and hover belief make sense."""
    t_max = multirotor.max_rotor_thrust_n(m)
    total_n = multirotor.NUM_ROTORS * t_max
    weight = (params.M + params.m) * params.g * np.array([0.0, 0.0, 1.0])
    needed_n = float(np.linalg.norm(weight - w - W, axis=-1).max())  # hover in the winds
    hover, true_hover = needed_n / total_n, multirotor.true_hover_fraction(m)
    ap = m.autopilot
    report.figures.update(hover_thrust_fraction=hover, max_rotor_thrust_n=t_max,
                          mpc_thr_hover=multirotor.believed_hover_thrust(m))
    if hover > multirotor.MAX_HOVER_FRACTION:
        report.errors.append(Finding("vehicle.max_rotor_thrust_n", f"hover of vehicle and load ({needed_n:.2f} N with "
                                     f"the winds) takes {100 * hover:.0f} % of the rotors' {total_n:.2f} N; at most "
                                     f"{100 * multirotor.MAX_HOVER_FRACTION:.0f} % leaves a margin to manoeuvre"))
    elif true_hover >= ap.mpc_thr_max:
        report.errors.append(Finding("autopilot.mpc_thr_max", f"hover takes {true_hover:.3f} of the total thrust, "
                                     f"at or above MPC_THR_MAX = {ap.mpc_thr_max}"))
    if ap.mpc_thr_min >= ap.mpc_thr_max:
        report.errors.append(Finding("autopilot.mpc_thr_min", f"MPC_THR_MIN = {ap.mpc_thr_min} must be below "
                                     f"MPC_THR_MAX = {ap.mpc_thr_max}"))
    if m.vehicle.output == "thrust_body":
        report.warnings.append(Finding("vehicle.output", "a quadrotor uses only the z component of thrust_body (as "
                                       "PX4 on a multicopter): it stays level and cannot move sideways"))
    for name in ("attitude_time_constant_s", "actuator_time_constant_s", "max_force_n"):
        if getattr(m.plant, name) != getattr(mission_mod.PlantConfig(), name):
            report.warnings.append(Finding(f"plant.{name}", "the fully actuated vehicle's option: on a quadrotor the "
                                           "rotors and PX4's chain make the force (the attitude response is not "
                                           "used; a lag or a limit would act on the rotors' force once more)"))
    belief = multirotor.believed_hover_thrust(m)
    if abs(belief - true_hover) > 0.01 * true_hover:
        report.warnings.append(Finding("autopilot.mpc_thr_hover", f"PX4 believes hover at {belief:.3f}, the vehicle "
                                       f"hovers at {true_hover:.3f}: the thrust of an acceleration setpoint is "
                                       f"{belief / true_hover:.3f} times what it asks for"))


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
    with np.errstate(all="ignore"):  # an overflow is reported as a figure that is not finite, not as a warning
        return _check(m, winds)


def _check(m: mission_mod.Mission, winds: tuple[Array, Array] | None) -> Report:
    report = Report()
    params = mission_mod.plant_params(m)
    try:
        traj = from_mission(m.trajectory, compiled_jet_function)  # compiled: the feasibility grid has 20,001 times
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
    if m.vehicle.kind == "quadrotor":
        _quadrotor(m, params, w, W, report)
    elif m.vehicle.output == "rates":
        report.errors.append(Finding("vehicle.output", "rates (body rates into PX4's rate loop) needs "
                                     "vehicle.kind = \"quadrotor\": the fully actuated vehicle has no rate loop"))
    if through_rate_loop(m) and (m.controller.model.motor_time_constant_s or m.vehicle.motor_time_constant_s) <= 0:
        report.errors.append(Finding("vehicle.motor_time_constant_s", f"the {m.vehicle.output} output believes a "
                                     "rotor lag > 0 (its step 9 is the inverse of the lag): set it or "
                                     "controller.model.motor_time_constant_s"))
    if not m.controller.estimators:
        report.warnings.append(Finding("controller.estimators", "the four estimators are off: the law cannot remove "
                                       "the winds (ablation)"))
    _undefined_figures(report)
    return report


# The section each figure depends on, named when the figure comes out undefined.
FIGURE_SECTIONS = {"inf_gravity_m_s2": "trajectory", "inf_load_force_n": "trajectory", "margin_16c_m_s2": "trajectory",
                   "epsilon_m_s2": "controller", "u_bar_m_s2": "controller", "beta_bound": "controller",
                   "true_d_norm_m_s2": "wind", "true_D_norm_m_s2": "wind", "d_true": "wind", "D_true": "wind",
                   "initial_constraint_error": "initial"}


def _undefined_figures(report: Report) -> None:
    """A figure that is NaN or infinite (numbers that overflow, or a trajectory that is not defined) makes every
    comparison above vacuous: it is an error of its own, reported first."""
    for name, value in report.figures.items():
        values = value if isinstance(value, list) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            report.errors.insert(0, Finding(FIGURE_SECTIONS.get(name, "mission"), f"{name} = {value} is not finite: "
                                            "the mission's numbers overflow or leave the trajectory undefined"))
            return
