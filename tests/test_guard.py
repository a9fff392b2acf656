"""Never a bad number on the wire, never a bad state into the law, never a flyaway called success.

The in-memory harness of test_in_memory.py flies the real app against the real emulated autopilot: the law is
made to return NaN, inf and huge forces (the bytes the app sends are captured and decoded), the autopilot's
telemetry is corrupted on its way to the app, and the flight is pushed out of its envelope. Each ends in a
failsafe with its reason (exit 3, HOLD), and nothing bad reaches the wire.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from offboard.control.period import ControlPeriod, Period
from offboard.fly import app, guard
from offboard.kernel import frames
from offboard.kernel import mission as mission_mod
from offboard.kernel.mavlink import setpoints, telemetry
from offboard.kernel.mavlink.codec import FAST_TYPES, Codec, parse_datagram
from tests.test_in_memory import MemoryBridge, fly_in_memory

ROOT = Path(__file__).resolve().parents[1]
Mutate = Callable[[mavlink.MAVLink_message, float], "mavlink.MAVLink_message | list[mavlink.MAVLink_message] | None"]


class Recorder(MemoryBridge):
    """The emulated autopilot, keeping every setpoint the app sent as decoded from its bytes, and passing its own
    telemetry through ``mutate(msg, t)`` on the way to the app (t: the flight time; a message returned is sent in
    its place, from the same system and component; a list: all of them; None drops it)."""

    def __init__(self, m: mission_mod.Mission, mutate: Mutate | None = None) -> None:
        super().__init__(m)
        self.mutate = mutate
        self.sent: list[mavlink.MAVLink_message] = []
        self._wire = Codec(255, 1)
        self._out = Codec(255, 2)
        self._codecs: dict[tuple[int, int], Codec] = {}

    def sendto(self, data: bytes, addr: object = None) -> None:
        self.sent += [msg for msg in parse_datagram(self._wire, data).messages
                      if msg.get_type() in ("SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED")]
        super().sendto(data, addr)

    def _deliver(self, frames_out: list[bytes]) -> None:
        if self.mutate is None or self.autopilot.t0_boot_ms is None:
            super()._deliver(frames_out)
            return
        t = self.autopilot.time_s
        changed = []
        for frame in frames_out:
            for msg in parse_datagram(self._out, frame).messages:
                new = self.mutate(msg, t)
                source = (msg.get_srcSystem(), msg.get_srcComponent())
                codec = self._codecs.setdefault(source, Codec(*source))
                changed += [codec.frame(each) for each in (new if isinstance(new, list) else [new]) if each]
        super()._deliver(changed)


def fly(m: mission_mod.Mission, tmp_path, mutate: Mutate | None = None,
        during: object = None) -> tuple[app.FlightResult, Recorder]:
    bridge = Recorder(m, mutate)
    result, _ = asyncio.run(fly_in_memory(m, tmp_path / "f.mcap", during, bridge=bridge))
    return result, bridge


# ---- 1. the setpoint guard: what the law computes is checked before the wire -------------------------------------
def setpoint_values(msg: mavlink.MAVLink_message) -> np.ndarray:
    if msg.get_type() == "SET_ATTITUDE_TARGET":
        return np.array([*msg.q, msg.thrust, *msg.thrust_body], dtype=float)
    return np.array([msg.afx, msg.afy, msg.afz], dtype=float)


def assert_within_limits(m: mission_mod.Mission, sent: list[mavlink.MAVLink_message]) -> None:
    """Every setpoint the bytes carried is finite and within the vehicle's limits."""
    assert sent
    for msg in sent:
        values = setpoint_values(msg)
        assert np.all(np.isfinite(values)), msg
        if msg.get_type() == "SET_ATTITUDE_TARGET":
            assert np.max(np.abs(msg.thrust_body)) <= 1.0 + 1e-6 and 0.0 <= msg.thrust <= 1.0
        else:
            assert np.linalg.norm(values) <= m.vehicle.max_acceleration_m_s2 * (1 + 1e-6)
            assert guard.tilt_deg(values) <= m.vehicle.max_tilt_deg + 1e-6


class BadLaw(ControlPeriod):
    """The law, returning ``force`` (N, ENU) instead of its own from flight time ``after_s`` on."""

    force: np.ndarray = np.zeros(3)
    after_s = 0.5

    def __call__(self, t: float, z: np.ndarray, dt: float, attitude: np.ndarray | None = None,
                 rates: np.ndarray | None = None) -> Period:
        period = super().__call__(t, z, dt, attitude, rates)
        if t < self.after_s:
            return period
        force = np.array(self.force, dtype=float)
        return dataclasses.replace(period, u=force, demand=setpoints.Demand.held(force), delivered=force)


@pytest.mark.parametrize("output", ["thrust_body", "acceleration"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -1e39, 1e4], ids=["nan", "inf", "beyond-float32", "huge"])
def test_no_bad_force_from_the_law_reaches_the_bytes(output, bad, tmp_path, monkeypatch):
    """The law returns NaN, inf, a force beyond float32 or far beyond the vehicle's thrust from t = 0.5 s: no such
    setpoint is ever sent (every setpoint decoded from the bytes is finite and within the limits), the flight
    aborts with the guard's reason and the autopilot is left in HOLD (exit 3)."""
    monkeypatch.setattr(BadLaw, "force", np.array([bad, 0.0, bad]))
    monkeypatch.setattr(app, "ControlPeriod", BadLaw)
    m = mission_mod.load(None, ["sim.duration_s=2.0", f"vehicle.output={output}"])
    result, bridge = fly(m, tmp_path)
    assert result.exit_code == 3 and str(result.failsafe).startswith("setpoint refused at t = 0.500 s"), \
        result.failsafe
    assert_within_limits(m, bridge.sent)
    stamps = [msg.time_boot_ms for msg in bridge.sent]
    t0 = bridge.autopilot.t0_boot_ms
    assert t0 is not None and max(stamps) - t0 < 500  # nothing answered the sample of 0.5 s or later
    assert bridge.autopilot.mode_name == "HOLD" and not bridge.autopilot.armed


def force_for_acceleration(a_ned: list[float], m: mission_mod.Mission) -> np.ndarray:
    return frames.ned_to_enu(setpoints.acceleration_ned_to_force(np.array(a_ned), m.autopilot.accel_mass_kg))


@pytest.mark.parametrize("case, output, force, reason", [
    ("thrust 5 % beyond max_thrust_n", "thrust_body", [0.0, 0.0, 42.0], "exceeds vehicle.max_thrust_n"),
    ("sideways beyond max_thrust_n", "thrust_body", [20.5, 0.0, 15.0], "exceeds vehicle.max_thrust_n"),
    ("||a_sp|| = 21 m/s^2", "acceleration", [0.0, 0.0, -21.0], "above vehicle.max_acceleration_m_s2"),
    ("tilt 61 deg at 18 m/s^2", "acceleration", [18.0, 0.0, 0.0], "above vehicle.max_tilt_deg"),
    ("a downward thrust", "acceleration", [0.0, 0.0, 11.0], "above vehicle.max_tilt_deg"),
])
def test_the_guard_refuses_each_limit_and_nothing_within_them(case, output, force, reason):
    m = mission_mod.load(None, [f"vehicle.output={output}"])
    mode = setpoints.output_mode(m)
    check = guard.SetpointGuard(m, mode)
    u = np.array(force) if output == "thrust_body" else force_for_acceleration(force, m)
    msg, sent = mode.setpoint(u, 0, (1, 1))
    assert reason in str(check.refusal(u, msg, sent)), case
    within = u * 0.9 if output == "thrust_body" else force_for_acceleration([x * 0.5 for x in force], m)
    if output == "acceleration" and force[2] > 0:
        within = force_for_acceleration([0.0, 0.0, 9.0], m)   # less than free fall: still thrust upward
    msg, sent = mode.setpoint(within, 0, (1, 1))
    assert check.refusal(within, msg, sent) is None, case


def test_the_guard_refuses_a_number_float32_cannot_carry():
    m = mission_mod.load(None)
    mode = setpoints.output_mode(m)
    msg, sent = mode.setpoint(np.array([0.0, 0.0, 15.0]), 0, (1, 1))
    msg.body_roll_rate = 1e39  # no output mode puts it there; the guard looks at every float field anyway
    assert "not a finite float32" in str(guard.SetpointGuard(m, mode).refusal(np.array([0.0, 0.0, 15.0]), msg, sent))


@pytest.mark.parametrize("seed", range(3))
def test_the_thrust_body_setpoint_checked_on_floats_is_the_message_checked(seed):
    """The guard builds the thrust_body setpoint as the payload's values (no message object) and checks its floats:
    on random demands, within the limits and beyond them, the same refusal as the built message's
    (SetpointGuard.refusal), and otherwise the same bytes and the same record of what was sent."""
    rng = np.random.default_rng(seed)
    m = mission_mod.load(None, [f"vehicle.yaw_deg={rng.uniform(-180.0, 180.0)}"])
    mode = setpoints.output_mode(m)
    check = guard.SetpointGuard(m, mode)
    for trial in range(300):
        u = rng.normal(0.0, 20.0, 3) * (3.0 if trial % 3 == 0 else 1.0)
        if trial % 10 == 0:
            u[int(rng.integers(0, 3))] = 0.0  # exact zeros: the signs of the zeros on the wire too
        stamp = int(rng.integers(0, 2**32))
        built = check.setpoint(setpoints.Demand.held(u), stamp, (1, 1))
        msg, sent = mode.setpoint(u, stamp, (1, 1))
        expected = check.refusal(u, msg, sent)
        if expected is not None:
            assert built == expected
            continue
        assert not isinstance(built, str)
        fields, recorded = built
        assert Codec(1, 191).frame(fields) == Codec(1, 191).frame(msg)
        np.testing.assert_array_equal(recorded.setpoint_ned, sent.setpoint_ned)
        np.testing.assert_array_equal(recorded.thrust_body_frd, sent.thrust_body_frd)


def test_a_value_float32_cannot_carry_is_named_as_in_the_message():
    """The check of the setpoint's values names the field that cannot be sent as the check of the message does."""
    m = mission_mod.load(None)
    mode = setpoints.output_mode(m)
    fields, _, _ = mode.fields(np.array([0.0, 0.0, 15.0]), 0, (1, 1))
    assert guard._unrepresentable_values(fields) is None
    for at, value in ((5, 1e39), (1, math.nan), (12, -math.inf)):
        values = list(fields.values)
        values[at] = value
        msg, _ = mode.setpoint(np.array([0.0, 0.0, 15.0]), 0, (1, 1))
        for name, field_value in FAST_TYPES[msg.id].named(values).items():
            setattr(msg, name, field_value)
        reason = guard._unrepresentable_values(fields._replace(values=tuple(values)))
        assert reason is not None and reason == guard._unrepresentable(msg)


# ---- 2. telemetry plausibility: what the law sees is checked first ---------------------------------------------
def vehicle_state(field: str, value: Callable[[float], float], after_s: float = 1.0) -> Mutate:
    """From flight time after_s on, the vehicle's LOCAL_POSITION_NED and ODOMETRY field changed by value(old)."""
    def mutate(msg: mavlink.MAVLink_message, t: float) -> mavlink.MAVLink_message | None:
        if t >= after_s and msg.get_srcComponent() == 1 and msg.get_type() in ("LOCAL_POSITION_NED", "ODOMETRY"):
            setattr(msg, field, value(getattr(msg, field)))
        return msg
    return mutate


def quaternion(q: list[float], after_s: float = 1.0) -> Mutate:
    def mutate(msg: mavlink.MAVLink_message, t: float) -> mavlink.MAVLink_message | None:
        if t >= after_s and msg.get_srcComponent() == 1 and msg.get_type() == "ODOMETRY":
            msg.q = list(q)
        return msg
    return mutate


CORRUPTIONS = {
    "position +1000 m": (vehicle_state("x", lambda x: x + 1000.0), "vehicle position moved by 1000"),
    "position 1e30": (vehicle_state("x", lambda x: 1e30), "vehicle position moved by 1e+30"),
    "position NaN": (vehicle_state("y", lambda y: math.nan), "vehicle state not finite"),
    "velocity 1e30": (vehicle_state("vx", lambda vx: 1e30), "vehicle velocity changed by 1e+30"),
    "velocity +5 m/s": (vehicle_state("vz", lambda vz: vz + 5.0), "vehicle velocity changed by"),
    "zero quaternion": (quaternion([0.0, 0.0, 0.0, 0.0]), "quaternion norm 0 is not 1"),
    "NaN quaternion": (quaternion([math.nan] * 4), "is not finite"),
    "quaternion of norm 2": (quaternion([2.0, 0.0, 0.0, 0.0]), "quaternion norm 2 is not 1"),
}


@pytest.mark.parametrize("case, output", [(case, "thrust_body") for case in CORRUPTIONS] + [
    pytest.param(case, "acceleration", marks=pytest.mark.slow)
    for case in ("position +1000 m", "velocity 1e30", "zero quaternion")])
def test_implausible_telemetry_is_a_failsafe_before_the_law_sees_it(case, output, tmp_path):
    """The issue's row 2 (and row 3 in acceleration output): from t = 1 s the vehicle's state jumps, or its
    quaternion is no rotation. The first such sample is a failsafe with its reason (exit 3, HOLD); the law never
    ran on it (the load's error stayed that of the flight), and every setpoint sent was within the limits."""
    mutate, reason = CORRUPTIONS[case]
    m = mission_mod.load(None, ["sim.duration_s=1.5", f"vehicle.output={output}"])
    result, bridge = fly(m, tmp_path, mutate)
    assert result.exit_code == 3 and str(result.failsafe).startswith("implausible telemetry"), result.failsafe
    assert reason in str(result.failsafe), result.failsafe
    assert 0.99 <= result.metrics["duration_s"] < 1.0 and result.metrics["max_error_m"] < 0.2
    assert_within_limits(m, bridge.sent)
    assert bridge.autopilot.mode_name == "HOLD"


def test_a_datagram_stamped_10000_s_does_not_end_the_mission(tmp_path):
    """The issue's row 6: one datagram with the vehicle's and the load's ODOMETRY stamped 10 000 s, from the
    autopilot's own ids, at t = 1 s. Before: "mission complete" (exit 0). Now: a stamp that jumps ahead is
    implausible (exit 3), and the flight does not end as a success."""
    async def forge(bridge: MemoryBridge) -> None:
        await bridge.until(1.0)
        frames_ = b""
        for component in (1, 25):
            frames_ += Codec(1, component).frame(mavlink.MAVLink_odometry_message(
                10_000 * 1_000_000, 1, 12, 0.0, 0.0, -1.1 if component == 1 else 0.0, [1, 0, 0, 0], 0, 0, 0, 0,
                0, 0, [math.nan] * 21, [math.nan] * 21, 0, 0, 100))
        assert bridge.link is not None
        bridge.link.feed(frames_)

    m = mission_mod.load(None, ["sim.duration_s=3.0"])
    result, _ = fly(m, tmp_path, during=forge)
    assert result.exit_code == 3 and "stamp jumped" in str(result.failsafe), result.failsafe
    assert result.metrics["duration_s"] < 1.2


def test_a_stamp_repeated_with_other_content_is_implausible(tmp_path):
    """The vehicle's ODOMETRY of a sample says another position than its LOCAL_POSITION_NED of the same stamp."""
    def mutate(msg: mavlink.MAVLink_message, t: float) -> mavlink.MAVLink_message | None:
        if t >= 1.0 and msg.get_srcComponent() == 1 and msg.get_type() == "ODOMETRY":
            msg.z -= 0.5
        return msg

    result, _ = fly(mission_mod.load(None, ["sim.duration_s=2.0"]), tmp_path, mutate)
    assert result.exit_code == 3 and "repeated with other content" in str(result.failsafe), result.failsafe


def test_a_load_drifting_off_the_cable_length_is_implausible(tmp_path):
    """The load's position drifts up by 1 mm a sample (each step plausible): once |P - p| is off l by more than
    link.cable_tolerance_m, a failsafe."""
    start: list[float] = []

    def mutate(msg: mavlink.MAVLink_message, t: float) -> mavlink.MAVLink_message | None:
        if t >= 0.5 and msg.get_srcComponent() == 25 and msg.get_type() == "ODOMETRY":
            start.append(t) if not start else None
            msg.z -= (t - start[0]) * 0.25   # NED: up; 1 mm per 4 ms
        return msg

    m = mission_mod.load(None, ["sim.duration_s=4.0"])
    result, _ = fly(m, tmp_path, mutate)
    assert result.exit_code == 3 and "off the cable length" in str(result.failsafe), result.failsafe
    assert 1.6 < result.metrics["duration_s"] < 2.0   # 0.3 m at 0.25 m/s: 1.2 s after 0.5 s


def test_reordered_and_duplicated_states_are_not_failsafes(tmp_path):
    """A stale state (older than the latest of its body, with other content) is dropped; a repeated one is
    taken as it is: the flight completes."""
    held: list[mavlink.MAVLink_message] = []

    def mutate(msg: mavlink.MAVLink_message, t: float) -> list[mavlink.MAVLink_message]:
        if msg.get_srcComponent() == 25 and msg.get_type() == "ODOMETRY":
            if t >= 0.5 and not held:
                held.append(msg)
            elif t >= 1.0 and len(held) == 1:  # the sample of 0.5 s again, half a second late and wrong too
                held.append(msg)
                held[0].x += 3.0
                return [msg, held[0]]
        if msg.get_type() == "LOCAL_POSITION_NED" and t >= 1.5:
            return [msg, msg]           # duplicated on the way: the same content again
        return [msg]

    result, _ = fly(mission_mod.load(None, ["sim.duration_s=2.0"]), tmp_path, mutate)
    assert result.exit_code == 0 and result.failsafe is None, result.failsafe


def test_the_decoder_never_replaces_a_bad_quaternion():
    decoder = telemetry.Decoder()
    for q, why in (([0.0, 0.0, 0.0, 0.0], "norm 0"), ([math.nan, 0, 0, 0], "not finite"), ([1.1, 0, 0, 0], "1.1")):
        msg = mavlink.MAVLink_odometry_message(2_000_000, 1, 12, 1.0, 2.0, -3.0, q, 0.1, 0.2, 0.3, 0, 0, 0,
                                               [math.nan] * 21, [math.nan] * 21, 0, 0, 100)
        event = decoder.decode(Codec(9, 9).parse_buffer(msg.pack(Codec(1, 1)))[0])
        assert isinstance(event, telemetry.Implausible) and event.body == "vehicle" and why in event.reason
        assert event.time_boot_ms == 2000


# ---- 3. the tracking envelope ------------------------------------------------------------------------------------
@pytest.mark.parametrize("override, reason", [
    ("link.max_error_m=0.05", "the load's error"),          # the default mission's error reaches 0.136 m
    ("link.max_speed_m_s=1.8", "the vehicle's speed"),      # its vehicle's speed reaches 2.09 m/s
])
def test_leaving_the_envelope_is_a_failsafe(override, reason, tmp_path):
    result, bridge = fly(mission_mod.load(None, ["sim.duration_s=6.0", override]), tmp_path)
    assert result.exit_code == 3 and reason in str(result.failsafe) and "out of the envelope" in str(result.failsafe)
    assert result.metrics["duration_s"] < 6.0 and bridge.autopilot.mode_name == "HOLD"


@pytest.mark.parametrize("winch", [True, False], ids=["measured", "predicted"])
def test_a_cable_slack_for_too_long_is_a_failsafe(winch, tmp_path, monkeypatch):
    """The vehicle pushes down from t = 0.5 s: the cable goes slack. With WINCH_STATUS the measured tension says
    so, without it the predicted tension (5); past link.max_slack_s in all, a failsafe."""
    monkeypatch.setattr(BadLaw, "force", np.array([0.0, 0.0, -5.0]))
    monkeypatch.setattr(app, "ControlPeriod", BadLaw)

    def no_winch(msg: mavlink.MAVLink_message, t: float) -> mavlink.MAVLink_message | None:
        return None if msg.get_type() == "WINCH_STATUS" else msg

    m = mission_mod.load(None, ["sim.duration_s=3.0", "link.max_slack_s=0.1"])
    result, _ = fly(m, tmp_path, None if winch else no_winch)
    what = "measured tension (WINCH_STATUS)" if winch else "predicted tension (5)"
    assert result.exit_code == 3 and f"slack ({what} <= 0)" in str(result.failsafe), result.failsafe
    assert 0.55 < result.metrics["duration_s"] < 0.8


@pytest.mark.slow
def test_the_papers_missions_keep_the_default_limits_with_margin():
    """The figures of every paper mission (the sampled law at 250 Hz on the bridge's plant, as it flies) against
    the defaults of the envelope and of the guard; the acceleration limits only where a multirotor (which cannot
    push down) could fly the mission at all. Two missions, 20 s each: the one that starts nearest and the one
    that starts farthest (the large offsets reach their largest error within 20 s)."""
    from offboard.sim import closed_loop

    defaults = mission_mod.LinkConfig()
    for name, duration in (("baseline", 20.0), ("large_offset_vbar_2", 20.0)):
        m = mission_mod.load(ROOT / "missions" / "paper" / f"{name}.toml", [f"sim.duration_s={duration}"])
        r = closed_loop.simulate_sampled(m, 250.0)
        assert r.error_m.max() < 0.6 * defaults.max_error_m, name
        assert np.linalg.norm(r.z[:, 9:12], axis=1).max() < 0.5 * defaults.max_speed_m_s, name
        assert not r.slack.any(), name
        tb = np.array([setpoints.force_to_thrust_body(u, 0.0, m.vehicle.max_thrust_n)[1] for u in r.u])
        assert np.abs(tb).max() < 0.6, name
        a = np.array([setpoints.force_to_acceleration_ned(u, m.autopilot.accel_mass_kg) for u in r.u])
        assert np.linalg.norm(a, axis=1).max() < 0.5 * m.vehicle.max_acceleration_m_s2, name
        assert max(guard.tilt_deg(x) for x in a) < m.vehicle.max_tilt_deg - 15.0, name
