"""The bridge's physics: vehicle and load as two point masses joined by a cable that can go slack.

Derived here from Newton's laws and the cable force (see docs/plant.md), independently of
:mod:`offboard.model`; a test checks that the taut motion equals the paper's (4) with the tension (5).

State layout, as everywhere in the package: ``z = (p, P, v, V)`` in R^12 (load position, vehicle position,
load velocity, vehicle velocity), ENU, SI units. Inputs: ``u`` the force the vehicle applies (N), ``w`` the
wind force on the load (N), ``W`` the wind force on the vehicle (N).

Cable models:

* ``hybrid`` -- taut while the tension is positive: the motion is (4)-(5). When the tension would drop to
  zero or below, both bodies fly freely. When the distance comes back to l with the bodies separating, an
  inelastic jerk (an impulse along the cable, momentum conserved) removes the separating radial velocity and
  the cable is taut again if the tension is positive.
* ``rigid`` -- always (4)-(5), whatever the sign of the tension (the paper's massless rigid link).

The stepping API (:class:`Plant`) is what the bridge calls at a fixed period with zero-order-hold inputs;
:func:`derivative` is the hybrid right-hand side for an offline ODE loop.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence, SupportsFloat, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from offboard.kernel.errors import SlungloadError
from offboard.kernel.model import GRAVITY_M_S2

if TYPE_CHECKING:
    import casadi as ca

    from offboard.kernel.compiled import BufferedFunction

Array = NDArray[np.float64]
CABLE_MODELS = ("hybrid", "rigid")
# A taut step whose tension at either end is below this fraction of the load's weight is re-integrated with
# event detection (a tension that dips below zero and back within one step would need a far larger swing).
EVENT_GUARD_FRACTION = 0.01
# The cable goes slack when its tension drops below -TENSION_TOL_N (rounding-level: T = 0 exactly, as in a
# common free fall, stays taut instead of chattering between the modes).
TENSION_TOL_N = 1e-9
# Transitions (slack/taut) allowed within one step before the rest of it is flown without events (Zeno guard).
MAX_SEGMENTS_PER_STEP = 64
# Right-hand-side evaluations allowed to solve_ivp in one step (a step across a transition takes a few hundred):
# beyond it the state is diverging or stiff beyond use, and the step fails instead of spinning.
MAX_EVALUATIONS_PER_STEP = 200_000
# A taut step is taken by the compiled fixed step (Dormand-Prince 5(4) over the whole step) when the 2-norm of its
# embedded error estimate (m and m/s mixed: the local error of the 4th-order solution, far above that of the
# 5th-order one kept) is at most this; otherwise by solve_ivp. A 4 ms step of the paper's flights estimates
# about 1e-11.
FIXED_STEP_ERROR_TOL = 1e-9


def _solve_ivp(*args: Any, **kwargs: Any) -> Any:
    """scipy's solve_ivp, imported where the event path first needs it: importing scipy.integrate takes about half a
    second, and the taut flight of every step is the compiled step's."""
    from scipy.integrate import solve_ivp

    return solve_ivp(*args, **kwargs)


class PlantError(SlungloadError, ValueError):
    """A parameter, state or input the plant cannot represent."""


@dataclass(frozen=True)
class PlantParams:
    """Physical constants and options of the simulated plant; the defaults are ideal (no lag, no limit).

    Attributes
    ----------
    vehicle_mass_kg : float
        M, kg.
    load_mass_kg : float
        m, kg.
    cable_length_m : float
        l, m.
    gravity_m_s2 : float
        g, m/s**2 (gravity is -g e3).
    max_force_n : float
        Norm limit of the vehicle's applied force, N (inf: none). The command is scaled onto the ball.
    actuator_time_constant_s : float
        First-order lag of the applied force toward the (limited) command, s (0: none).
    cable_model : str
        ``"hybrid"`` (taut or slack) or ``"rigid"`` (always (4), the tension may be negative).
    constraint_rate_1_s : float
        Baumgarte rate alpha of the taut constraint, 1/s: the cable length error e obeys
        e'' + 2 alpha e' + alpha**2 e = 0 instead of e'' = 0; zero effect on the constraint itself.
    rtol, atol : float
        Tolerances of the ODE solvers.
    """

    vehicle_mass_kg: float
    load_mass_kg: float
    cable_length_m: float
    gravity_m_s2: float = GRAVITY_M_S2
    max_force_n: float = math.inf
    actuator_time_constant_s: float = 0.0
    cable_model: str = "hybrid"
    constraint_rate_1_s: float = 10.0
    rtol: float = 1e-10
    atol: float = 1e-12

    def __post_init__(self) -> None:
        for name in ("vehicle_mass_kg", "load_mass_kg", "cable_length_m", "gravity_m_s2", "rtol", "atol"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise PlantError(f"{name} must be a positive finite number, got {value!r}")
        if not (isinstance(self.max_force_n, (int, float)) and self.max_force_n > 0):
            raise PlantError(f"max_force_n must be > 0 (inf: no limit), got {self.max_force_n!r}")
        for name in ("actuator_time_constant_s", "constraint_rate_1_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise PlantError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.cable_model not in CABLE_MODELS:
            raise PlantError(f"cable_model must be one of {CABLE_MODELS}, got {self.cable_model!r}")


# --- the physics, on plain floats (cheap inside the solvers' callbacks) -------------------------------------

def _tension(y: Sequence[float], u: Sequence[float], w: Sequence[float], W: Sequence[float],
             M: float, m: float, l: float, alpha: float) -> float:
    """Cable tension (N) that keeps the taut constraint, derived in docs/plant.md.

    With r = P - p, the cable force T r/|r| on the load and its opposite on the vehicle, Newton gives
    r'' = (u + W)/M - w/m - T (1/m + 1/M) r/|r|. Requiring c = (|r|**2 - l**2)/2 to obey
    c'' + 2 alpha c' + alpha**2 c = 0 (c'' = |r'|**2 + r.r'') fixes T; on c = c' = 0 it is (5).
    """
    rx, ry, rz = y[3] - y[0], y[4] - y[1], y[5] - y[2]
    sx, sy, sz = y[9] - y[6], y[10] - y[7], y[11] - y[8]
    ax, ay, az = (u[0] + W[0]) / M - w[0] / m, (u[1] + W[1]) / M - w[1] / m, (u[2] + W[2]) / M - w[2] / m
    r2 = rx * rx + ry * ry + rz * rz
    c = 0.5 * (r2 - l * l)
    c_dot = rx * sx + ry * sy + rz * sz
    radial = rx * ax + ry * ay + rz * az + sx * sx + sy * sy + sz * sz + 2.0 * alpha * c_dot + alpha * alpha * c
    return m * M / (m + M) * radial / math.sqrt(r2)


def _field(y: Sequence[float], u: Sequence[float], w: Sequence[float], W: Sequence[float], T: float,
           M: float, m: float, g: float) -> list[float]:
    """Newton's second law for both bodies with the cable force T along r/|r| (T = 0: free flight)."""
    rx, ry, rz = y[3] - y[0], y[4] - y[1], y[5] - y[2]
    k = T / math.sqrt(rx * rx + ry * ry + rz * rz) if T != 0.0 else 0.0  # slack: no direction needed
    return [y[6], y[7], y[8], y[9], y[10], y[11],
            (k * rx + w[0]) / m, (k * ry + w[1]) / m, (k * rz + w[2]) / m - g,
            (u[0] - k * rx + W[0]) / M, (u[1] - k * ry + W[1]) / M, (u[2] - k * rz + W[2]) / M - g]


def _project(y: Sequence[float], M: float, m: float, l: float) -> tuple[list[float], float]:
    """Put a state on |P - p| = l, (P - p).(V - v) = 0 keeping the centre of mass and the momentum.

    The velocity part is exactly the inelastic jerk: the impulse J r/|r| on the load and -J r/|r| on the
    vehicle, J = m M/(m + M) (radial relative velocity), removes the radial relative velocity. Returns the
    projected state and J (N s; positive when the bodies were separating).
    """
    a, b = M / (m + M), m / (m + M)  # the load sits a l below the centre of mass along the cable, the vehicle b l above
    rx, ry, rz = y[3] - y[0], y[4] - y[1], y[5] - y[2]
    d = math.sqrt(rx * rx + ry * ry + rz * rz)
    if d == 0.0:
        raise PlantError("the load and the vehicle are at the same point: the cable's direction is undefined")
    nx, ny, nz = rx / d, ry / d, rz / d
    cx, cy, cz = b * y[0] + a * y[3], b * y[1] + a * y[4], b * y[2] + a * y[5]
    sx, sy, sz = y[9] - y[6], y[10] - y[7], y[11] - y[8]
    vcx, vcy, vcz = b * y[6] + a * y[9], b * y[7] + a * y[10], b * y[8] + a * y[11]
    s_n = sx * nx + sy * ny + sz * nz
    sx, sy, sz = sx - s_n * nx, sy - s_n * ny, sz - s_n * nz
    return [cx - a * l * nx, cy - a * l * ny, cz - a * l * nz, cx + b * l * nx, cy + b * l * ny, cz + b * l * nz,
            vcx - a * sx, vcy - a * sy, vcz - a * sz, vcx + b * sx, vcy + b * sy, vcz + b * sz], m * a * s_n


def _vec3(value: ArrayLike, name: str) -> list[float]:
    # Anything but an array is taken as a sequence of numbers (a scalar fails to iterate, as before). The cast names
    # its type as a string: a subscripted type would be built anew at every call (three per step).
    out = value.tolist() if isinstance(value, np.ndarray) else list(map(float, cast("Iterable[SupportsFloat]", value)))
    if len(out) == 3:
        x, y, z = out
        if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
            return out
    raise PlantError(f"{name} must be 3 finite numbers, got {value!r}")


def _limited(force: list[float], limit: float) -> list[float]:
    norm = math.sqrt(force[0] ** 2 + force[1] ** 2 + force[2] ** 2)
    if norm <= limit:
        return force
    k = limit / norm
    return [force[0] * k, force[1] * k, force[2] * k]


# --- pure functions of a state -------------------------------------------------------------------------------

def tension(params: PlantParams, z: ArrayLike, u: ArrayLike, w: ArrayLike, W: ArrayLike) -> float:
    """The tension (N) the taut cable carries at state z with the applied force u and winds w, W.

    On the constraint it is the paper's (5); off it, it includes the Baumgarte terms. In the hybrid model a
    value <= 0 means the cable cannot be taut (it goes slack).
    """
    M, m, l = params.vehicle_mass_kg, params.load_mass_kg, params.cable_length_m
    return _tension(np.asarray(z, dtype=float).tolist(), _vec3(u, "u"), _vec3(w, "w"), _vec3(W, "W"),
                    M, m, l, params.constraint_rate_1_s)


def is_taut(params: PlantParams, z: ArrayLike, u: ArrayLike, w: ArrayLike, W: ArrayLike,
            length_tol_m: float = 1e-9) -> bool:
    """The memoryless cable mode of :func:`derivative`: taut at full length with a positive tension
    (always taut in the rigid model)."""
    if params.cable_model == "rigid":
        return True
    y = np.asarray(z, dtype=float).tolist()
    d = math.dist(y[0:3], y[3:6])
    return d >= params.cable_length_m - length_tol_m and tension(params, z, u, w, W) > -TENSION_TOL_N


def project_onto_cable(params: PlantParams, z: ArrayLike) -> tuple[Array, float]:
    """The state on |P - p| = l, (P - p).(V - v) = 0 with the same centre of mass and momentum, and the
    impulse J (N s) of the inelastic jerk that removed the radial relative velocity (> 0: separating)."""
    y, impulse = _project(np.asarray(z, dtype=float).tolist(), params.vehicle_mass_kg, params.load_mass_kg,
                          params.cable_length_m)
    return np.array(y), impulse


def derivative(params: PlantParams, z: ArrayLike, u: ArrayLike, w: ArrayLike, W: ArrayLike) -> Array:
    """The hybrid right-hand side dz/dt at state z for the applied force u and winds w, W (all ENU, SI).

    Taut (see :func:`is_taut`): (4) with the tension of (5) plus Baumgarte terms that vanish on the
    constraint. Slack: free flight of both bodies. The re-tensioning jerk is an impulse, not part of a
    vector field: an offline loop that needs it integrates with :class:`Plant` (or detects |P - p| = l itself).
    """
    M, m, l, g = params.vehicle_mass_kg, params.load_mass_kg, params.cable_length_m, params.gravity_m_s2
    y = np.asarray(z, dtype=float).tolist()
    uu, ww, WW = _vec3(u, "u"), _vec3(w, "w"), _vec3(W, "W")
    T = _tension(y, uu, ww, WW, M, m, l, params.constraint_rate_1_s) if is_taut(params, z, u, w, W) else 0.0
    return np.array(_field(y, uu, ww, WW, T, M, m, g))


# --- the compiled fixed step of the taut motion ------------------------------------------------------------------

# Dormand-Prince 5(4): the stage nodes, the stage coefficients (the last row is the 5th-order solution, whose
# field is the seventh stage) and the weights of the error estimate (5th- minus 4th-order solution).
_DP_NODES = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_DP_STAGES = ((), (1 / 5,), (3 / 40, 9 / 40), (44 / 45, -56 / 15, 32 / 9),
              (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
              (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
              (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84))
_DP_ERROR = (71 / 57600, 0.0, -71 / 16695, 71 / 1920, -17253 / 339200, 22 / 525, -1 / 40)
# The packed input of the step function: state, command c, applied force at the step's start u0, lag rate
# 1/tau (0: none), winds, step, then the constants M, m, l, g, alpha; the packed output: the projected state,
# the error estimate, the tension at the start and at the end, the drift before the projection.
STEP_INPUTS = 31
_PACK_STEP = struct.Struct("26d")
_PACK_CONSTANTS = struct.Struct("5d")


def taut_step_function() -> ca.Function:
    """One step of the taut motion (4)-(5) with the Baumgarte terms, as a CasADi Function of the packed input.

    Dormand-Prince 5(4) over the whole step with the force u(s) = c + (u0 - c) exp(-s/tau) of the lag (held:
    u0 = c), then the projection of :func:`project_onto_cable`, then the tension at the end; the tension at the
    start and the error estimate tell the caller whether to keep the step (see :meth:`Plant._fixed_step`).
    """
    import casadi as ca  # here, not at the top: importing the emulated autopilot loads no CasADi (test_layers)

    from offboard.kernel.compiled import GRAPH_OPTIONS

    x = ca.SX.sym("x", STEP_INPUTS)
    c, u0, lag, w, W, h = x[12:15], x[15:18], x[18], x[19:22], x[22:25], x[25]
    M, m, l, g, alpha = (x[26 + i] for i in range(5))
    gravity = ca.vertcat(0.0, 0.0, g)

    def force(s: ca.SX) -> ca.SX:
        return c + (u0 - c) * ca.exp(-lag * s)

    def tension_of(y: ca.SX, u: ca.SX) -> ca.SX:  # _tension, symbolic
        r, s_rel = y[3:6] - y[0:3], y[9:12] - y[6:9]
        r2 = ca.dot(r, r)
        radial = ca.dot(r, (u + W) / M - w / m) + ca.dot(s_rel, s_rel) + 2 * alpha * ca.dot(r, s_rel) \
            + alpha * alpha * 0.5 * (r2 - l * l)
        return m * M / (m + M) * radial / ca.sqrt(r2)

    def field(y: ca.SX, s: ca.SX) -> ca.SX:  # _field with the taut tension
        u = force(s)
        r = y[3:6] - y[0:3]
        k = tension_of(y, u) / ca.norm_2(r)
        return ca.vertcat(y[6:12], (k * r + w) / m - gravity, (u - k * r + W) / M - gravity)

    y0 = x[0:12]
    slopes: list[ca.SX] = []
    for node, row in zip(_DP_NODES, _DP_STAGES):
        stage = y0 + h * sum((a * k for a, k in zip(row, slopes) if a != 0.0), ca.SX.zeros(12))
        slopes.append(field(stage, node * h))
    raw = stage  # the last stage is the 5th-order solution
    error = h * sum((e * k for e, k in zip(_DP_ERROR, slopes) if e != 0.0), ca.SX.zeros(12))
    end = _project_symbolic(raw, M, m, l)
    outputs = ca.vertcat(end, ca.norm_2(error), tension_of(y0, u0), tension_of(end, force(h)),
                         ca.fabs(ca.norm_2(raw[3:6] - raw[0:3]) - l))
    return ca.Function("slungload_taut_step", [x], [outputs], GRAPH_OPTIONS)


def _project_symbolic(y: ca.SX, M: ca.SX, m: ca.SX, l: ca.SX) -> ca.SX:
    """:func:`_project`'s state, symbolic."""
    import casadi as ca

    a, b = M / (m + M), m / (m + M)
    r = y[3:6] - y[0:3]
    n = r / ca.norm_2(r)
    centre, velocity = b * y[0:3] + a * y[3:6], b * y[6:9] + a * y[9:12]
    s_rel = y[9:12] - y[6:9]
    s_rel = s_rel - ca.dot(s_rel, n) * n
    return ca.vertcat(centre - a * l * n, centre + b * l * n, velocity - a * s_rel, velocity + b * s_rel)


@functools.lru_cache(maxsize=1)
def compiled_taut_step() -> tuple[ca.Function, bool]:
    """:func:`taut_step_function` (its graph stored) compiled to C (cached by its source's hash, see
    :mod:`offboard.kernel.compiled`), or interpreted without a C compiler; the flag says which. One per process: the
    plant's constants are inputs."""
    from offboard.kernel.compiled import compile_function, stored  # CasADi: see taut_step_function

    return compile_function(stored(taut_step_function)())


def _buffered_taut_step(params: PlantParams) -> tuple[BufferedFunction, memoryview]:
    """The step function on its own buffers, the constants of ``params`` written in; the input buffer's bytes."""
    from offboard.kernel.compiled import BufferedFunction

    stepper = BufferedFunction(compiled_taut_step()[0])
    raw = stepper.inputs[0].data.cast("B")
    _PACK_CONSTANTS.pack_into(raw, 26 * 8, params.vehicle_mass_kg, params.load_mass_kg, params.cable_length_m,
                              params.gravity_m_s2, params.constraint_rate_1_s)
    return stepper, raw


# --- the stepping plant ---------------------------------------------------------------------------------------

class Plant:
    """Vehicle and slung load stepped at the bridge's period with zero-order-hold inputs.

    ``step(dt, force, w, W)`` holds the commanded force and both winds for dt seconds. A taut step is one call
    of the compiled fixed step (:func:`taut_step_function`: Dormand-Prince 5(4) over the step, then the
    projection onto the constraint), kept when its error estimate is at most ``FIXED_STEP_ERROR_TOL`` and the
    tension at both ends at least ``EVENT_GUARD_FRACTION`` of the load's weight. Any other step (near a
    transition, slack, or too fast a motion for one fixed step) is integrated with ``solve_ivp`` and terminal
    events (tension = 0 going down; |P - p| = l going up) or, slack without a lag, in closed form; transitions
    are located to the solver's tolerance.
    """

    def __init__(self, params: PlantParams) -> None:
        self.params = params
        self._M, self._m = params.vehicle_mass_kg, params.load_mass_kg
        self._l, self._g = params.cable_length_m, params.gravity_m_s2
        self._alpha, self._tau = params.constraint_rate_1_s, params.actuator_time_constant_s
        self._rigid = params.cable_model == "rigid"
        self._guard_n = -math.inf if self._rigid else EVENT_GUARD_FRACTION * self._m * self._g
        self._stepper, self._stepper_input = _buffered_taut_step(params)
        self._stepper_output = self._stepper.outputs[0]
        self._lag_rate = 0.0 if self._tau == 0.0 else 1.0 / self._tau
        self._unlimited = params.max_force_n == math.inf
        # Inputs of the step being integrated: command, applied force at its start, its start time, winds.
        self._u_cmd = [0.0, 0.0, 0.0]
        self._u0 = [0.0, 0.0, 0.0]
        self._t0 = 0.0
        self._evaluations: int | None = None  # by solve_ivp in the step being integrated; None: not counted
        self._w = [0.0, 0.0, 0.0]
        self._W = [0.0, 0.0, 0.0]
        hover = (self._M + self._m) * self._g
        self.reset((0.0, 0.0, 0.0), (0.0, 0.0, self._l), applied_force_enu_n=(0.0, 0.0, hover))

    # state ------------------------------------------------------------------------------------------------
    def reset(self, load_pos: ArrayLike, vehicle_pos: ArrayLike, load_vel: ArrayLike = (0.0, 0.0, 0.0),
              vehicle_vel: ArrayLike = (0.0, 0.0, 0.0), applied_force_enu_n: ArrayLike | None = None,
              length_tol_m: float = 1e-6) -> None:
        """Set the state (ENU, m, m/s) and zero the clock and the slack time.

        A distance within ``length_tol_m`` of l is put on the constraint (with the momentum-conserving
        projection; in the hybrid model only when the bodies are not approaching each other, otherwise the
        cable starts slack). Farther than l + tol is impossible. ``applied_force_enu_n`` is the actuator's
        initial force (matters only with a lag); default the hover force (M + m) g e3.
        """
        y = _vec3(load_pos, "load_pos") + _vec3(vehicle_pos, "vehicle_pos") + _vec3(load_vel, "load_vel") \
            + _vec3(vehicle_vel, "vehicle_vel")
        d = math.dist(y[0:3], y[3:6])
        if d > self._l + length_tol_m:
            raise PlantError(f"the bodies are {d:.9g} m apart, farther than the cable's length {self._l:.9g} m")
        approaching = sum((y[3 + i] - y[i]) * (y[9 + i] - y[6 + i]) for i in range(3)) < 0.0
        self._slack = d < self._l - length_tol_m or (approaching and not self._rigid)
        if not self._slack:
            y, _ = _project(y, self._M, self._m, self._l)
        hover = [0.0, 0.0, (self._M + self._m) * self._g]
        self._u_applied = _vec3(applied_force_enu_n, "applied_force_enu_n") if applied_force_enu_n is not None \
            else hover
        self._y = y
        self._time = 0.0
        self._slack_time = 0.0
        self._tension_n = 0.0 if self._slack else _tension(y, self._u_applied, self._w, self._W, self._M,
                                                           self._m, self._l, self._alpha)
        self._retensions = 0
        self._last_impulse = 0.0
        self._drift_m = 0.0

    @property
    def z(self) -> Array:
        """The state (p, P, v, V), ENU, a copy."""
        return np.array(self._y)

    @property
    def state(self) -> list[float]:
        """The state (p, P, v, V), ENU, as a list of floats (a copy; cheaper than :attr:`z` for a few reads)."""
        return list(self._y)

    @property
    def load_position_m(self) -> Array:
        return np.array(self._y[0:3])

    @property
    def vehicle_position_m(self) -> Array:
        return np.array(self._y[3:6])

    @property
    def load_velocity_m_s(self) -> Array:
        return np.array(self._y[6:9])

    @property
    def vehicle_velocity_m_s(self) -> Array:
        return np.array(self._y[9:12])

    @property
    def time_s(self) -> float:
        """Simulated time since the last reset, s."""
        return self._time

    @property
    def tension_n(self) -> float:
        """True cable tension at the end of the last step, N (0 when slack; any sign in the rigid model)."""
        return self._tension_n

    @property
    def slack(self) -> bool:
        """Whether the cable is slack now (never in the rigid model)."""
        return self._slack

    @property
    def slack_time_s(self) -> float:
        """Accumulated slack time since the reset, s. Rigid model: the steps ending with a tension <= 0."""
        return self._slack_time

    @property
    def cable_distance_m(self) -> float:
        """|P - p|, m (l when taut)."""
        return math.dist(self._y[0:3], self._y[3:6])

    @property
    def solver_drift_m(self) -> float:
        """The cable length error the last taut solver step left before its projection, m (a diagnostic)."""
        return self._drift_m

    @property
    def applied_force_n(self) -> Array:
        """The force the actuators apply now (after the limit and the lag), ENU, N."""
        return np.array(self._u_applied)

    @property
    def retension_count(self) -> int:
        """Number of slack -> taut transitions since the reset."""
        return self._retensions

    @property
    def last_impulse_n_s(self) -> float:
        """Magnitude of the last re-tensioning jerk, N s (0 before any)."""
        return self._last_impulse

    def derivative(self, state: ArrayLike, force: ArrayLike, w: ArrayLike, W: ArrayLike) -> Array:
        """The hybrid right-hand side of :func:`derivative` with this plant's parameters (pure)."""
        return derivative(self.params, state, force, w, W)

    # stepping ---------------------------------------------------------------------------------------------
    def step(self, dt: float, force_enu_n: ArrayLike, wind_load_n: ArrayLike, wind_vehicle_n: ArrayLike) -> None:
        """Advance dt seconds holding the commanded force (ENU, N) and the winds on the load and the vehicle.

        Raises PlantError for a dt or an input that is not finite, and, the state left as it was, when the step needs
        more than MAX_EVALUATIONS_PER_STEP evaluations of the dynamics (a diverging state)."""
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise PlantError(f"dt must be a positive finite number, got {dt!r}")
        self.advance(dt, _vec3(force_enu_n, "force_enu_n"), _vec3(wind_load_n, "wind_load_n"),
                     _vec3(wind_vehicle_n, "wind_vehicle_n"))

    def advance(self, dt: float, force_enu_n: list[float], wind_load_n: list[float],
                wind_vehicle_n: list[float]) -> None:
        """:meth:`step` on inputs known to be good, not checked again: dt > 0 and each vector a new list of 3 finite
        floats, kept as it is (the emulated vehicle's step, whose force comes from a checked setpoint and whose
        winds are the bridge's own)."""
        self._u_cmd = force_enu_n if self._unlimited else _limited(force_enu_n, self.params.max_force_n)
        self._w, self._W = wind_load_n, wind_vehicle_n
        self._u0 = self._u_applied
        self._t0 = self._time
        t1 = self._time + dt
        if self._slack or not self._fixed_step(dt):
            self._exact_steps(t1)
            self._tension_n = 0.0 if self._slack else self._tension_at(t1, self._y)
        self._time = t1
        self._u_applied = self._force_at(t1)
        if self._rigid and self._tension_n <= 0.0:
            self._slack_time += dt

    def _force_at(self, t: float) -> list[float]:
        """The applied force at time t within the step: the first-order lag's exact response."""
        if self._tau == 0.0:
            return self._u_cmd
        k = math.exp(-(t - self._t0) / self._tau)
        c, a = self._u_cmd, self._u0
        return [c[0] + (a[0] - c[0]) * k, c[1] + (a[1] - c[1]) * k, c[2] + (a[2] - c[2]) * k]

    def _tension_at(self, t: float, y: Sequence[float]) -> float:
        return _tension(y, self._force_at(t), self._w, self._W, self._M, self._m, self._l, self._alpha)

    def _count_evaluation(self, t: float) -> None:
        if self._evaluations is None:
            return
        self._evaluations += 1
        if self._evaluations > MAX_EVALUATIONS_PER_STEP:
            raise PlantError(f"the step from t = {self._t0:.6f} s needed more than {MAX_EVALUATIONS_PER_STEP} "
                             f"evaluations of the dynamics (at t = {t:.6f} s): the state diverges")

    def _taut_rhs(self, t: float, y: Array) -> list[float]:
        self._count_evaluation(t)
        yy = y.tolist()
        u = self._force_at(t)
        T = _tension(yy, u, self._w, self._W, self._M, self._m, self._l, self._alpha)
        return _field(yy, u, self._w, self._W, T, self._M, self._m, self._g)

    def _free_rhs(self, t: float, y: Array) -> list[float]:
        self._count_evaluation(t)
        return _field(y.tolist(), self._force_at(t), self._w, self._W, 0.0, self._M, self._m, self._g)

    def _fixed_step(self, dt: float) -> bool:
        """One compiled fixed step of the taut motion, projected; False (state untouched) if the step may cross a
        transition (the tension at either end below the guard) or its error estimate is too large (or not finite).
        """
        u0 = self._u0 if self._tau > 0.0 else self._u_cmd
        _PACK_STEP.pack_into(self._stepper_input, 0, *self._y, *self._u_cmd, *u0, self._lag_rate, *self._w, *self._W,
                             dt)
        self._stepper.evaluate()
        out = self._stepper_output.tolist()
        error, start_tension, end_tension, drift = out[12:16]
        if not (error <= FIXED_STEP_ERROR_TOL and start_tension >= self._guard_n and end_tension >= self._guard_n
                and math.isfinite(sum(out))):
            return False
        self._y = out[0:12]
        self._tension_n, self._drift_m = end_tension, drift
        return True

    def _exact_steps(self, t1: float) -> None:
        """Integrate to t1 in segments split at the transitions, with solve_ivp's terminal events.

        A segment that starts on a boundary switches at once: taut with a tension <= 0 (the held force
        jumped), or slack at full length (the jerk); not right after a switch (the state is on the boundary).
        """
        kept = self._slack, self._slack_time, self._drift_m
        self._evaluations = 0
        try:
            self._y = self._segments(t1)
        except PlantError:  # the step did not happen: the mode and the slack time are those before it
            self._slack, self._slack_time, self._drift_m = kept
            raise
        finally:
            self._evaluations = None

    def _segments(self, t1: float) -> list[float]:
        """The state at t1 (see :meth:`_exact_steps`)."""
        t, y, just_switched = self._t0, self._y, False
        max_step = (t1 - t) / 8.0
        for _ in range(MAX_SEGMENTS_PER_STEP):
            if t >= t1:
                break
            if not self._rigid and not just_switched and self._on_boundary(t, y):
                y, just_switched = self._transition(t, y), self._slack
                continue
            just_switched = False
            t_end, y, hit = self._segment(t, t1, y, max_step)
            if self._slack:
                self._slack_time += t_end - t
            elif not hit:
                raw = y
                y, _ = _project(raw, self._M, self._m, self._l)
                self._drift_m = abs(math.dist(raw[0:3], raw[3:6]) - self._l)
            t = t_end
            if hit:
                y, just_switched = self._transition(t, y), self._slack
        else:
            rhs = self._free_rhs if self._slack else self._taut_rhs
            sol = _solve_ivp(rhs, (t, t1), np.array(y), method="DOP853", rtol=self.params.rtol,
                            atol=self.params.atol)
            y = sol.y[:, -1].tolist()
            if self._slack:
                self._slack_time += t1 - t
        return y

    def _segment(self, t: float, t1: float, y: list[float], max_step: float) -> tuple[float, list[float], bool]:
        """Fly one mode from t toward t1; stop early at its terminal event. Returns (t_end, y_end, hit)."""
        if self._slack and self._tau == 0.0:
            return self._free_flight(t, t1, y)
        rhs, event = (self._free_rhs, self._reach_event()) if self._slack else (self._taut_rhs,
                                                                                 self._slack_event())
        sol = _solve_ivp(rhs, (t, t1), np.array(y), method="DOP853", rtol=self.params.rtol,
                         atol=self.params.atol, max_step=max_step, events=None if self._rigid else event)
        if sol.status < 0:
            raise PlantError(f"the ODE solver failed at t = {t:.6f} s: {sol.message}")
        if sol.status == 1:
            return float(sol.t_events[0][0]), sol.y_events[0][0].tolist(), True
        return t1, sol.y[:, -1].tolist(), False

    def _free_flight(self, t: float, t1: float, y: list[float]) -> tuple[float, list[float], bool]:
        """Slack with a constant force (no lag): both bodies on exact parabolas; the cable reaches its length
        at the first root of the quartic |r(s)|^2 = l^2 where it grows (polished by Newton's method)."""
        M, m, g, u, w, W = self._M, self._m, self._g, self._u_cmd, self._w, self._W
        a_load = [w[0] / m, w[1] / m, w[2] / m - g]
        a_veh = [(u[0] + W[0]) / M, (u[1] + W[1]) / M, (u[2] + W[2]) / M - g]
        r0 = [y[3 + i] - y[i] for i in range(3)]
        s0 = [y[9 + i] - y[6 + i] for i in range(3)]
        a = [a_veh[i] - a_load[i] for i in range(3)]
        h = t1 - t
        reach = math.hypot(*r0) + math.hypot(*s0) * h + 0.5 * math.hypot(*a) * h * h
        hit_at = None
        if reach >= self._l:
            dot = lambda x, z: x[0] * z[0] + x[1] * z[1] + x[2] * z[2]  # noqa: E731
            c = [dot(r0, r0) - self._l**2, 2 * dot(r0, s0), dot(s0, s0) + dot(r0, a), dot(s0, a), 0.25 * dot(a, a)]
            quartic = np.polynomial.Polynomial(c)
            slope = quartic.deriv()
            roots = np.asarray(quartic.roots(), dtype=np.complex128)  # real coefficients: float64 or complex128
            for root in sorted(r.real for r in roots if abs(r.imag) <= 1e-9 * (1 + abs(r))):
                for _ in range(3):
                    if slope(root) != 0.0:
                        root -= quartic(root) / slope(root)
                if 1e-12 * max(h, 1.0) < root <= h and slope(root) > 0.0:
                    hit_at = float(root)
                    break
        s = h if hit_at is None else hit_at
        out = [y[i] + y[6 + i] * s + 0.5 * a_load[i] * s * s for i in range(3)] \
            + [y[3 + i] + y[9 + i] * s + 0.5 * a_veh[i] * s * s for i in range(3)] \
            + [y[6 + i] + a_load[i] * s for i in range(3)] + [y[9 + i] + a_veh[i] * s for i in range(3)]
        return t + s, out, hit_at is not None

    def _on_boundary(self, t: float, y: list[float]) -> bool:
        if self._slack:
            return math.dist(y[0:3], y[3:6]) >= self._l * (1.0 - 1e-12)
        return self._tension_at(t, y) <= -TENSION_TOL_N

    def _transition(self, t: float, y: list[float]) -> list[float]:
        """Switch the cable's mode at an event: taut -> slack at T = 0; at |P - p| = l the inelastic jerk,
        then taut if the tension that keeps the constraint is positive."""
        if not self._slack:
            self._slack = True
            return y
        y, impulse = _project(y, self._M, self._m, self._l)
        self._last_impulse = impulse
        self._slack = self._tension_at(t, y) <= -TENSION_TOL_N
        self._retensions += not self._slack
        return y

    def _slack_event(self) -> Callable[[float, Array], float]:
        def event(t: float, y: Array) -> float:
            return self._tension_at(t, y.tolist()) + TENSION_TOL_N

        event.terminal, event.direction = True, -1.0  # type: ignore[attr-defined]
        return event

    def _reach_event(self) -> Callable[[float, Array], float]:
        l2 = self._l * self._l

        def event(t: float, y: Array) -> float:
            return float((y[3] - y[0]) ** 2 + (y[4] - y[1]) ** 2 + (y[5] - y[2]) ** 2 - l2)

        event.terminal, event.direction = True, 1.0  # type: ignore[attr-defined]
        return event
