"""Mission files (TOML): load, override with dotted ``--set`` keys, validate types and ranges.

Every section is a frozen dataclass whose fields are the contract's keys (see the README's mission
reference). A field's type decides how its TOML value is checked; its metadata carries the range check.
What needs the trajectory or the controller's constants (feasibility (6a), (16c), epsilon of (36), the
bounds on the winds) is checked by :mod:`offboard.preflight`.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Protocol, get_type_hints

import numpy as np
from numpy.typing import NDArray

from offboard.kernel.errors import BadInput
from offboard.kernel.model import E3, Params

Vec3 = tuple[float, float, float]
Check = Callable[[Any], str | None]


class MissionError(BadInput):
    """A mission that cannot be flown as written: names the file, the key and why."""

    def __init__(self, source: str, key: str, reason: str) -> None:
        super().__init__(f"{source}: {key}: {reason}" if key else f"{source}: {reason}")
        self.source, self.key, self.reason = source, key, reason


def positive(value: Any) -> str | None:
    if isinstance(value, tuple):
        return None if all(v > 0 for v in value) else f"every component must be > 0, got {list(value)}"
    return None if value > 0 else f"must be > 0, got {value}"


def non_negative(value: Any) -> str | None:
    return None if value >= 0 else f"must be >= 0, got {value}"


def finite(value: Any) -> str | None:
    values = value if isinstance(value, tuple) else (value,)
    flat = [x for v in values for x in (v if isinstance(v, tuple) else (v,))]
    return None if all(math.isfinite(x) for x in flat) else f"must be finite, got {value}"


def probability(value: Any) -> str | None:
    return None if 0.0 <= value <= 1.0 else f"must be a probability in [0, 1], got {value}"


def one_of(*choices: str) -> Check:
    def check(value: Any) -> str | None:
        return None if value in choices else f"must be one of {', '.join(map(repr, choices))}, got {value!r}"

    return check


def in_range(low: int, high: int) -> Check:
    def check(value: Any) -> str | None:
        return None if low <= value <= high else f"must be in [{low}, {high}], got {value}"

    return check


def key(default: Any = dataclasses.MISSING, check: Check | None = None, doc: str = "") -> Any:
    """A mission key: its default (none: required), its range check and a one-line description."""
    meta = {"check": check, "doc": doc}
    if isinstance(default, (list, dict)):
        raise TypeError("use a tuple for a default sequence")
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class Vehicle:
    mass_kg: float = key(check=positive, doc="M, the vehicle's mass")
    output: str = key("thrust_body", one_of("thrust_body", "acceleration"), "what goes on the wire")
    max_thrust_n: Vec3 = key((20.0, 20.0, 40.0), positive, "per body FRD axis, normalises thrust_body")
    yaw_deg: float = key(0.0, finite, "heading held while tracking (ENU, counter-clockwise from East)")


@dataclass(frozen=True)
class Load:
    mass_kg: float = key(check=positive, doc="m, the load's mass")
    cable_length_m: float = key(check=positive, doc="l, the cable's length")


@dataclass(frozen=True)
class Sinusoidal:
    vehicle_direction: Vec3 = key((2.0, 2.0, 1.0), finite, "s of the wind on the vehicle")
    load_direction: Vec3 = key((1.0, 0.0, -1.0), finite, "s of the wind on the load")
    amplitude: float = key(0.1, non_negative, "radius of the circle s turns on")
    omega_rad_s: float = key(1.0, finite, "rate s turns at")


@dataclass(frozen=True)
class Dryden:
    wind_speed_m_s: float = key(5.0, non_negative, "mean wind speed at 6 m (20 ft), sets the intensity")
    altitude_m: float = key(10.0, positive, "altitude of the flight, sets the scale lengths")
    airspeed_m_s: float = key(5.0, positive, "speed the frozen turbulence field is crossed at")
    vehicle_drag_n_s_m: float = key(0.3, non_negative, "linear drag: force per m/s of gust, vehicle")
    load_drag_n_s_m: float = key(0.1, non_negative, "linear drag: force per m/s of gust, load")


@dataclass(frozen=True)
class Wind:
    model: str = key("constant", one_of("constant", "sinusoidal", "dryden"),
                     "constant forces, the paper's turning winds, or turbulence")
    vehicle_force_n: Vec3 = key((0.0, 0.0, 0.0), finite, "W, or its mean")
    load_force_n: Vec3 = key((0.0, 0.0, 0.0), finite, "w, or its mean")
    seed: int = key(0, non_negative, "seed of stochastic models")
    sinusoidal: Sinusoidal = field(default_factory=Sinusoidal)
    dryden: Dryden = field(default_factory=Dryden)


@dataclass(frozen=True)
class TrajectoryConfig:
    kind: str = key("lemniscate", one_of("hover", "circle", "lemniscate", "waypoints"), "the desired load path")
    period_s: float = key(12.0, positive, "lemniscate and circle: one lap")
    radius_m: float = key(2.0, non_negative, "r of the lemniscate and circle")
    height_m: float = key(0.5, finite, "h: offset along the tilted plane's normal")
    tilt_deg: tuple[float, float] = key((25.0, 25.0), finite, "[a, b]: rotated by R1(a) R2(b)")
    center_m: Vec3 = key((0.0, 0.0, 0.0), finite, "where the path is centred (hover: the point)")
    points_m: tuple[Vec3, ...] = key((), finite, "waypoints, ENU")
    times_s: tuple[float, ...] = key((), finite, "waypoint times, increasing")


@dataclass(frozen=True)
class Initial:
    load_position_m: Vec3 | None = key(None, finite, "default: the trajectory's p_*(0)")
    load_velocity_m_s: Vec3 | None = key(None, finite, "default: the trajectory's p_*'(0)")
    vehicle_position_m: Vec3 | None = key(None, finite, "default: above the load by the cable length")
    vehicle_velocity_m_s: Vec3 | None = key(None, finite, "default: the load's velocity")


@dataclass(frozen=True)
class ControllerModel:
    vehicle_mass_kg: float | None = key(None, positive, "default: the plant's")
    load_mass_kg: float | None = key(None, positive, "default: the plant's")
    cable_length_m: float | None = key(None, positive, "default: the plant's")


PAPER_GAINS: dict[str, float] = {
    "d_bound": 1.2, "d_hat_bound": 1.5, "D_bound": 1.5, "D_hat_bound": 1.8, "V_bar_1": 1.5, "V_bar_2": 1.5,
    "kp": 0.1, "sigma_p": 4.0, "kd": 0.64, "sigma_d": 0.5, "beta": 0.25, "k_theta": 3.0,
    "gamma_theta": 5.0, "k_omega": 6.0, "gamma_omega": 1.0, "k_dT": 3.0, "k_DT": 3.0, "k_dtau": 5.0,
    "k_Dtau": 5.0, "proj_delta": 0.1,
}
# Named gain sets (controller.gain_set); each satisfies every constraint of the paper (preflight checks it).
# "fast": the baseline's RMS error over the last 20 s of 60 s falls from about 21 mm to under 1 mm, continuous
# or sampled at 250 Hz (offboard.control; docs/estimators.md): faster d_T adaptation, wider saturations.
FAST_GAINS: dict[str, float] = {
    **PAPER_GAINS, "sigma_p": 8.0, "kd": 1.0, "sigma_d": 3.0, "V_bar_2": 15.0, "k_dT": 60.0, "k_DT": 10.0,
    "k_dtau": 20.0, "k_Dtau": 20.0,
}
GAIN_SETS: dict[str, dict[str, float]] = {"paper": PAPER_GAINS, "fast": FAST_GAINS}


@dataclass(frozen=True)
class ControllerConfig:
    estimators: bool = key(True, doc="false: the four estimators frozen at zero")
    gain_set: str = key("paper", doc="named set of the values below; explicit keys override it")
    d_bound: float = key(PAPER_GAINS["d_bound"], positive, "d-bar, bound on ||d||, m/s^2")
    d_hat_bound: float = key(PAPER_GAINS["d_hat_bound"], positive, "radius d_T and d_tau are kept in")
    D_bound: float = key(PAPER_GAINS["D_bound"], positive, "D-bar, bound on ||D||, m/s^2")
    D_hat_bound: float = key(PAPER_GAINS["D_hat_bound"], positive, "radius D_T and D_tau are kept in")
    V_bar_1: float = key(PAPER_GAINS["V_bar_1"], positive, "(46c), (48); inf allowed")
    V_bar_2: float = key(PAPER_GAINS["V_bar_2"], positive, "(56), (67); inf allowed")
    kp: float = key(PAPER_GAINS["kp"], positive, "Remark 7.2")
    sigma_p: float = key(PAPER_GAINS["sigma_p"], positive, "Remark 7.2")
    kd: float = key(PAPER_GAINS["kd"], positive, "Remark 7.2")
    sigma_d: float = key(PAPER_GAINS["sigma_d"], positive, "Remark 7.2")
    beta: float = key(PAPER_GAINS["beta"], positive, "Remark 7.2, beta < kd / (1 + kd^2 / (4 kp))")
    k_theta: float = key(PAPER_GAINS["k_theta"], positive, "(46a)")
    gamma_theta: float = key(PAPER_GAINS["gamma_theta"], positive, "(48)")
    k_omega: float = key(PAPER_GAINS["k_omega"], positive, "(73a)")
    gamma_omega: float = key(PAPER_GAINS["gamma_omega"], positive, "(75a)")
    k_dT: float = key(PAPER_GAINS["k_dT"], positive, "adaptation gain of d_T, (56)")
    k_DT: float = key(PAPER_GAINS["k_DT"], positive, "adaptation gain of D_T, (67)")
    k_dtau: float = key(PAPER_GAINS["k_dtau"], positive, "adaptation gain of d_tau, (80)")
    k_Dtau: float = key(PAPER_GAINS["k_Dtau"], positive, "adaptation gain of D_tau, (80)")
    proj_delta: float = key(PAPER_GAINS["proj_delta"], positive, "delta of the projection, Remark 6.1")
    model: ControllerModel = field(default_factory=ControllerModel)


@dataclass(frozen=True)
class LinkConfig:
    url: str = key("udpin:0.0.0.0:14540", doc="for --connect")
    system_id: int = key(1, in_range(1, 255), "the app's own system id")
    component_id: int = key(191, in_range(1, 255), "the app's own component id (onboard computer)")
    target_system: int = key(1, in_range(1, 255), "the autopilot's system id")
    target_component: int = key(1, in_range(1, 255), "the autopilot's component id")
    load_system: int = key(1, in_range(1, 255), "system the load's ODOMETRY comes from")
    load_component: int = key(25, in_range(1, 255), "component the load's ODOMETRY comes from")
    rate_hz: float = key(250.0, positive, "control loop rate")
    telemetry_timeout_s: float = key(0.1, positive, "no fresh state for this long: hold")
    tension_warn_n: float = key(0.5, non_negative, "warn when the predicted cable tension (5) falls below this")
    connect_timeout_s: float = key(10.0, positive, "wait this long for the autopilot's HEARTBEAT and state")


@dataclass(frozen=True)
class AutopilotConfig:
    offboard_loss_timeout_s: float = key(1.0, positive, "PX4 COM_OF_LOSS_T")
    failsafe_action: str = key("hold", one_of("hold", "land"), "what the autopilot does on setpoint loss")
    telemetry_hz: float = key(250.0, positive, "rate of state telemetry (and of lockstep physics)")
    accel_mass_kg: float = key(1.5, positive, "F = accel_mass_kg (a_sp - g), NED")
    lockstep_timeout_s: float = key(0.5, positive, "lockstep: wall time without a setpoint before running on")
    system_id: int = key(1, in_range(1, 255), "the emulated autopilot's system id")
    component_id: int = key(1, in_range(1, 255), "the emulated autopilot's component id")
    load_component_id: int = key(25, in_range(1, 255), "the component the load's ODOMETRY comes from")
    accept_force_setpoints: bool = key(False, doc="experimental: take FORCE_SET setpoints (PX4 refuses them)")


@dataclass(frozen=True)
class PlantConfig:
    cable_model: str = key("hybrid", one_of("hybrid", "rigid"), "hybrid: taut or slack; rigid: (4) only")
    max_force_n: float = key(math.inf, positive, "norm limit of the vehicle's force")
    actuator_time_constant_s: float = key(0.0, non_negative, "first-order lag of the force")
    attitude_time_constant_s: float = key(0.0, non_negative, "first-order response of the attitude")
    position_noise_m: float = key(0.0, non_negative, "telemetry noise, standard deviation")
    velocity_noise_m_s: float = key(0.0, non_negative, "telemetry noise, standard deviation")
    noise_seed: int = key(0, non_negative, "seed of the telemetry noise")


@dataclass(frozen=True)
class Faults:
    loss_probability: float = key(0.0, probability, "each datagram dropped with this probability")
    delay_s: float = key(0.0, non_negative, "fixed delay of each datagram")
    jitter_s: float = key(0.0, non_negative, "uniform extra delay in [0, jitter_s]")
    duplicate_probability: float = key(0.0, probability, "each datagram sent twice with this probability")
    reorder_probability: float = key(0.0, probability, "held back behind the next datagram")
    seed: int = key(0, non_negative, "seed of the fault injection")


@dataclass(frozen=True)
class Sim:
    duration_s: float = key(60.0, positive, "flight time from t = 0 (--duration overrides)")
    max_slack_s: float = key(1.0, non_negative, "slack for longer than this in all: abort (exit 3)")
    sample_hz: float = key(100.0, positive, "metrics' sample rate of the continuous-time sim")


@dataclass(frozen=True)
class Mission:
    vehicle: Vehicle
    load: Load
    name: str = key("mission", doc="used in log names; default: the file's stem")
    wind: Wind = field(default_factory=Wind)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    initial: Initial = field(default_factory=Initial)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    faults: Faults = field(default_factory=Faults)
    sim: Sim = field(default_factory=Sim)
    source: str = field(default="<mission>", compare=False)
    table: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)  # as parsed, overrides applied


def _convert(source: str, name: str, hint: Any, value: Any) -> Any:
    """Check one TOML value against a field's type hint; return it in the dataclass's shape."""
    text = getattr(hint, "__name__", str(hint))

    def fail(what: str) -> MissionError:
        return MissionError(source, name, f"must be {what}, got {value!r}")

    if hint in (float, float | None):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise fail("a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail("an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise fail("true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise fail("a string")
        return value
    if hint in (Vec3, Vec3 | None):
        if not (isinstance(value, list) and len(value) == 3):
            raise fail("a list of 3 numbers")
        return tuple(_convert(source, name, float, v) for v in value)
    if hint == tuple[float, float]:
        if not (isinstance(value, list) and len(value) == 2):
            raise fail("a list of 2 numbers")
        return tuple(_convert(source, name, float, v) for v in value)
    if hint == tuple[float, ...]:
        if not isinstance(value, list):
            raise fail("a list of numbers")
        return tuple(_convert(source, name, float, v) for v in value)
    if hint == tuple[Vec3, ...]:
        if not isinstance(value, list):
            raise fail("a list of [x, y, z] points")
        return tuple(_convert(source, name, Vec3, v) for v in value)
    raise TypeError(f"unsupported mission type {text}")  # a programming error, not bad input


def _build(cls: type, table: Any, source: str, prefix: str, overlay: dict[str, Any] | None = None) -> Any:
    """Build the section dataclass cls from a TOML table, checking unknown keys, types and ranges."""
    if not isinstance(table, dict):
        raise MissionError(source, prefix.rstrip("."), f"must be a table, got {table!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in ("source", "table")}
    for name in table:
        if name not in fields:
            raise MissionError(source, prefix + name, "unknown key")
    values: dict[str, Any] = dict(overlay or {})
    for name, f in fields.items():
        full = prefix + name
        if dataclasses.is_dataclass(hints[name]):
            if name in table or f.default is dataclasses.MISSING:
                values[name] = _build(hints[name], table.get(name, {}), source, full + ".")
            continue
        if name not in table:
            if f.default is dataclasses.MISSING and name not in values:
                raise MissionError(source, full, "required key is missing")
            continue
        value = _convert(source, full, hints[name], table[name])
        check = f.metadata.get("check")
        reason = check(value) if check and value is not None else None
        if reason:
            raise MissionError(source, full, reason)
        values[name] = value
    return cls(**values)


def parse_override(assignment: str) -> tuple[str, Any]:
    """Parse one ``--set KEY=VALUE``: VALUE as TOML, else as a bare string."""
    name, sep, text = assignment.partition("=")
    name = name.strip()
    if not sep or not name:
        raise MissionError("--set", assignment, "expected KEY=VALUE")
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()
    return name, value


def apply_overrides(table: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """A copy of the mission table with the dotted overrides set."""
    import copy

    table = copy.deepcopy(table)
    for assignment in overrides:
        name, value = parse_override(assignment)
        node = table
        parts = name.split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise MissionError("--set", name, f"{part!r} is not a table")
            node = child
        node[parts[-1]] = value
    return table


def from_table(table: dict[str, Any], source: str = "<mission>") -> Mission:
    """Validate a mission table (as TOML parses it) into a :class:`Mission`."""
    controller = table.get("controller", {})
    gains: dict[str, float] = {}
    if isinstance(controller, dict):
        gain_set = controller.get("gain_set", "paper")
        if gain_set not in GAIN_SETS:
            raise MissionError(source, "controller.gain_set", f"must be one of {', '.join(map(repr, GAIN_SETS))}, "
                               f"got {gain_set!r}")
        gains = GAIN_SETS[gain_set]
    sections = {k: v for k, v in table.items() if k != "controller"}
    mission = _build(Mission, sections, source, "")
    built = _build(ControllerConfig, controller, source, "controller.", overlay=dict(gains))
    mission = dataclasses.replace(mission, controller=built, source=source, table=table)
    if mission.name == "mission" and source not in ("<mission>", "<default>"):
        mission = dataclasses.replace(mission, name=Path(source).stem)
    return mission


def load(path: str | Path | None, overrides: list[str] | None = None) -> Mission:
    """Read a mission file (None: the embedded default), apply ``--set`` overrides, validate."""
    if path is None:
        text, source = default_mission_text(), "<default>"
    else:
        source = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise MissionError(source, "", f"cannot read the mission: {exc.strerror}") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MissionError(source, "", f"not valid TOML: {exc}") from None
    return from_table(apply_overrides(table, overrides or []), source)


def default_mission_text() -> str:
    """The embedded default mission, shipped inside the package."""
    return resources.files("offboard.missions").joinpath("default.toml").read_text(encoding="utf-8")


def keys(cls: type = Mission, prefix: str = "") -> list[tuple[str, Any, dataclasses.Field]]:
    """(dotted key, type hint, field) of every mission key (the leaves of the section dataclasses)."""
    rows: list[tuple[str, Any, dataclasses.Field]] = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in ("source", "table"):
            continue
        if dataclasses.is_dataclass(hints[f.name]):
            rows += keys(hints[f.name], prefix + f.name + ".")
        else:
            rows.append((prefix + f.name, hints[f.name], f))
    return rows


def describe() -> list[tuple[str, str, str]]:
    """(key, default, description) for every mission key, for the README's mission reference."""
    return [(name, "required" if f.default is dataclasses.MISSING else repr(f.default), f.metadata.get("doc", ""))
            for name, _, f in keys()]


class _Jet(Protocol):
    def jet(self, t: Any, order: int) -> NDArray[np.float64]: ...


def plant_params(m: Mission) -> Params:
    """The true physical parameters of the simulated plant: [vehicle] and [load]."""
    return Params(m.vehicle.mass_kg, m.load.mass_kg, m.load.cable_length_m)


def belief_params(m: Mission) -> Params:
    """What the controller believes (``controller.model``), each value defaulting to the plant's."""
    belief = m.controller.model
    return Params(belief.vehicle_mass_kg or m.vehicle.mass_kg, belief.load_mass_kg or m.load.mass_kg,
                  belief.cable_length_m or m.load.cable_length_m)


def initial_state(m: Mission, traj: _Jet) -> NDArray[np.float64]:
    """z(0) = (p, P, v, V) from [initial], the defaults filled in: the load on p_*(0) moving with p_*'(0), the
    vehicle above it by the cable length and moving with it."""
    jet = traj.jet(0.0, 1)
    i = m.initial
    p = np.asarray(i.load_position_m if i.load_position_m is not None else jet[0], dtype=float)
    v = np.asarray(i.load_velocity_m_s if i.load_velocity_m_s is not None else jet[1], dtype=float)
    P = np.asarray(i.vehicle_position_m, dtype=float) if i.vehicle_position_m is not None \
        else p + m.load.cable_length_m * E3
    V = np.asarray(i.vehicle_velocity_m_s, dtype=float) if i.vehicle_velocity_m_s is not None else v
    return np.concatenate([p, P, v, V])
