"""One period of the sampled law, the single implementation that ``fly`` and ``sim --rate`` both run.

A period at flight time t with the paired state z = (p, P, v, V) (see :func:`offboard.kernel.frames.slung_state`):
1. the domain check: the law (82) is undefined where a value is not finite, where ||P - p|| = 0 (the cable
   direction n), or where an estimate has left its ball (the projection's domain, Definition 2);
2. the jet of p_* at t (derivatives 0..4, (6b));
3. u = u_cl(t, z, xi) of (82), held over the period (zero-order hold);
4. xi integrated over the period dt (one Euler step and the radial clip, :meth:`Controller.step`);
   without an inner loop steps 1 to 4 are one compiled function (:class:`offboard.control.sample.Sample`), and
   :func:`domain_reason`, the trajectory's jet and :meth:`Controller.step` are the reference it is tested against;
5. with an inner loop (:class:`offboard.control.compensation.InnerLoop`, step 7 of docs/inner_loop.md): u's rate
   along the closed loop (for the ``attitude`` output's body-rate feed-forward) and, with compensation, the force
   to command through the inner loop's inverse; without one the force is commanded as it is.
The result's :class:`offboard.kernel.mavlink.setpoints.Demand` is what the output mode puts on the wire.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from offboard.control.compensation import InnerLoop, RateLoop
from offboard.control.controller import Controller, Gains
from offboard.control.sample import BALL_TOLERANCE, ESTIMATE_NAMES, MIN_CABLE_M, Sample, reason
from offboard.kernel.errors import EXIT_FAILSAFE, SlungloadError
from offboard.kernel.mavlink.setpoints import Demand
from offboard.kernel.trajectory import Trajectory, symbolic_form

Array = NDArray[np.float64]
# The rate of a held force (Demand.held's, shared and read-only: a period builds no array it does not need).
HELD_RATE = np.zeros(3)
HELD_RATE.flags.writeable = False
__all__ = ["BALL_TOLERANCE", "ESTIMATE_NAMES", "ControlPeriod", "OutOfDomain", "Period", "domain_reason"]


class OutOfDomain(SlungloadError):
    """The state or an estimate is outside the law's domain at flight time ``t`` (s) for ``reason``: a failsafe."""

    exit_code = EXIT_FAILSAFE

    def __init__(self, reason: str, t: float) -> None:
        super().__init__(f"t = {t:.3f} s: {reason}")
        self.reason, self.t = reason, t


def domain_reason(gains: Gains, z: Array, xi: Array) -> str | None:
    """Why (z, xi) lies outside the domain of the law (82), or None."""
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(xi))):
        return "the state or an estimate is not finite"
    if np.linalg.norm(z[3:6] - z[0:3]) < MIN_CABLE_M:
        return "||P - p|| = 0: the cable direction n is undefined"
    if not gains.estimators:
        return None
    for k, (name, radius) in enumerate(zip(ESTIMATE_NAMES, gains.ball_radii)):
        size = float(np.linalg.norm(xi[3 * k:3 * k + 3]))
        if size > radius * (1 + BALL_TOLERANCE):
            return f"||{name}|| = {size:.6f} left its ball of radius {radius}"
    return None


@dataclass(slots=True)
class Period:
    """What one period computed: flight time t (s), the state z and the estimates xi it started from, the jet of
    p_* at t (5 x 3), the force u held over it (N, ENU), the demand for the output mode (u, its rate, the force
    to command) and the estimate of the force the vehicle delivers at t (u itself without an inner loop).
    Its arrays but z (the caller's) are its own: the next period does not overwrite them. Without an inner loop
    u, demand.force_enu_n, demand.command_enu_n and delivered are one array. A record: treat it as read-only (it
    is not frozen because a frozen dataclass takes four times as long to build, a sizeable part of a period)."""

    t: float
    z: Array
    xi: Array
    jet: Array
    u: Array
    demand: Demand
    delivered: Array


class ControlPeriod:
    """The sampled law with its estimator state: ``period = control(t, z, dt)``; ``control.xi`` is then the
    estimate at t + dt; assign it a new array to replace the estimate (the compiled sample carries the estimate
    it computed itself, so an edit of ``control.xi`` in place is not seen). Raises :class:`OutOfDomain` (and
    leaves xi as it was) outside the law's domain.
    ``inner_loop``: step 7 or the rates law (:func:`offboard.control.compensation.inner_loop`), None for a force
    commanded as it is. Without an inner loop, for the four kinds of :mod:`offboard.kernel.trajectory`, a period
    is one call of the compiled sample (:class:`offboard.control.sample.Sample`)."""

    def __init__(self, controller: Controller, trajectory: Trajectory, xi0: Array | None = None,
                 inner_loop: InnerLoop | RateLoop | None = None) -> None:
        self.controller, self.trajectory, self.inner_loop = controller, trajectory, inner_loop
        self.xi = np.zeros(12) if xi0 is None or not controller.gains.estimators else np.asarray(xi0, dtype=float)
        self._sample = Sample(controller, trajectory) if inner_loop is None and symbolic_form(trajectory) else None
        self._carried: Array | None = None  # the xi the sample holds as its next input (None: copy xi in)

    def __call__(self, t: float, z: Array, dt: float, attitude: Array | None = None,
                 rates: Array | None = None) -> Period:
        """One period at flight time t (s) from the state z, integrating xi over dt (s); ``attitude``: the vehicle's
        measured attitude (FRD -> NED quaternion), for step 7's estimate of the delivered force (None: believed);
        ``rates``: its measured body rates (FRD, rad/s), for the ``rates`` output's law (None: from two attitudes)."""
        xi = self.xi
        sample = self._sample
        if sample is not None:
            code = sample(t, z, None if xi is self._carried else xi, dt)
            if code:
                self._carried = None
                raise OutOfDomain(reason(code, sample.radii, xi), t)
            u = sample.u.copy()
            self.xi = self._carried = sample.xi_next.copy()
            return Period(t, z, xi, sample.jet.copy(), u, Demand(u, HELD_RATE, u), u)
        why = domain_reason(self.controller.gains, z, xi)
        if why is not None:
            raise OutOfDomain(why, t)
        if self.inner_loop is None:
            jet = self.trajectory.jet(t, 4)
            u, self.xi = self.controller.step(z, xi, jet, dt)
            return Period(t, z, xi, jet, u, Demand.held(u), u)
        rows = self.trajectory.jet(t, self.inner_loop.jet_order)
        jet = rows[:5]
        u, self.xi = self.controller.step(z, xi, jet, dt)
        demand, delivered = self.inner_loop(t, z, xi, rows, u, dt, attitude, rates)
        return Period(t, z, xi, jet, u, demand, delivered)
