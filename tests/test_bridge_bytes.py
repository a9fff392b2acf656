"""The bridge's bytes for a fixed input: a scripted peer drives the emulated autopilot (sans-IO, the real codec
both ways) through a whole flight, and every frame it answers or streams, with the plant's float64 state after
each step, is hashed. The hashes were recorded before the bridge's hot path was made fast; the same inputs must
still give the same bytes and the same states, bit for bit.

The script touches every path of the step: the stream before arming, commands and their acknowledgements,
requested messages, parameters, TIMESYNC, OFFBOARD refused and accepted, attitude and thrust_body setpoints
(tilted, with a yaw rate, refused for a bad quaternion, a thrust beyond -1..1, rates only, or an untrusted
sender), message rates changed and switched off, acceleration and position/velocity setpoints, the offboard-loss
failsafe, HOLD, LAND and a disarm in flight; on the fully actuated vehicle (unsigned; and signed, with sensor
noise, an attitude lag and turning winds) and on the quadrotor. The recorded hashes hold where they were taken
(x86-64, the compiled plant); the in-process comparisons below (the server's path of a datagram against the
decoded messages') hold anywhere.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Callable

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mav

from offboard.kernel.mavlink import codec, px4
from offboard.kernel.mavlink.codec import Codec, parse_datagram
from offboard.kernel.mission import Mission, load
from sim_bridge import scenario
from sim_bridge.autopilot import Autopilot
from sim_bridge.plant import compiled_taut_step
from sim_bridge.server import Bridge

Feed = Callable[[bytes], list[bytes]]  # a datagram to the autopilot; the frames it answers with

KEY = bytes(range(7, 39))
STATE = struct.Struct("<12d4d")
SCENARIOS = {
    "fully_actuated": (None, [], False),
    "fully_actuated_signed_noisy": ("paper/time_varying_wind", ["plant.position_noise_m=0.01",
                                                                "plant.velocity_noise_m_s=0.02",
                                                                "plant.noise_seed=3",
                                                                "plant.attitude_time_constant_s=0.03"], True),
    "quadrotor": ("quadrotor/baseline", [], False),
}
RECORDED = {  # sha256 of the script's frames and states, recorded with the bridge before its hot path was made fast
    "fully_actuated": "f4b9a6ff4ab55df06931304183933cf0949e9f2ed65a4ea3358c29919db1629e",
    "fully_actuated_signed_noisy": "be88fe29a3b6f1346280ecf63f2e5b2de885db3f6c4f939f44eba6d1469e22db",
    "quadrotor": "3c814fb0a231d5b38724e0de0338757ef908aaadc6578ca7229168d59bc6a8b2",
}
OFFBOARD_MODE = (mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)


def _tilted(step: int) -> list[float]:
    """A unit quaternion (FRD -> NED) tilted by a few degrees about a turning horizontal axis."""
    angle, axis = 0.08 * math.sin(0.05 * step), 0.03 * step
    s = math.sin(angle / 2)
    return [math.cos(angle / 2), s * math.cos(axis), s * math.sin(axis), 0.0]


class Script:
    """The peer's side: messages packed by real codecs, fed to the autopilot ``ap`` as datagrams (``feed``, with
    the bridge's parser ``parser``), and a hash of everything the autopilot sends back and of its state after each
    step."""

    def __init__(self, mission: Mission, signed: bool, ap: Autopilot, parser: Codec, feed: Feed) -> None:
        self.ap, self.mission, self.feed = ap, mission, feed
        self.peer = Codec(mission.link.system_id, mission.link.component_id)
        self.stranger = Codec(42, 1)
        if signed:
            for c in (self.peer, self.stranger, parser, ap.vehicle_codec, ap.load_codec):
                c.enable_signing(KEY, timestamp=1_000)
        self.hash = hashlib.sha256()
        self.target = (mission.autopilot.system_id, mission.autopilot.component_id)

    def _record(self, tag: bytes, frames: list[bytes]) -> None:
        self.hash.update(tag + len(frames).to_bytes(2, "little"))
        for frame in frames:
            self.hash.update(len(frame).to_bytes(2, "little") + frame)

    def send(self, msg: mav.MAVLink_message, sender: Codec | None = None) -> None:
        self._record(b"H", self.feed((sender or self.peer).frame(msg)))

    def tick(self) -> None:
        self._record(b"T", self.ap.tick())
        self.hash.update(STATE.pack(*self.ap.plant.state, *self.ap.q.tolist()))

    def command(self, command: int, *params: float, component: int | None = None) -> None:
        p = [*params, 0, 0, 0, 0, 0, 0, 0][:7]
        self.send(mav.MAVLink_command_long_message(self.target[0], self.target[1] if component is None else component,
                                                   command, 0, *p))

    def attitude(self, step: int, mask: int = px4.ATTITUDE_THRUST_BODY_MASK, q: list[float] | None = None,
                 thrust_body: tuple[float, float, float] = (0.02, -0.01, -0.37), thrust: float = 0.37,
                 rates: tuple[float, float, float] = (0.1, -0.2, 0.3), sender: Codec | None = None) -> None:
        self.send(codec.SetAttitudeTargetThrustBody(self.ap.telemetry_stamp_ms, *self.target, mask,
                                                    _tilted(step) if q is None else q, *rates, thrust,
                                                    thrust_body), sender)

    def position_target(self, mask: int, values: tuple[float, ...], frame: int = mav.MAV_FRAME_LOCAL_NED) -> None:
        self.send(mav.MAVLink_set_position_target_local_ned_message(self.ap.telemetry_stamp_ms, *self.target, frame,
                                                                    mask, *values, 0.0, 0.0))

    def run(self) -> str:
        ap, load_id = self.ap, self.mission.autopilot.load_component_id
        for _ in range(3):
            self.tick()
        self.send(mav.MAVLink_timesync_message(0, 123_456))
        for msg_id in (mav.MAVLINK_MSG_ID_HOME_POSITION, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                       mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_ATTITUDE, 9999):
            self.command(mav.MAV_CMD_REQUEST_MESSAGE, msg_id)
        self.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_ODOMETRY, component=load_id)
        self.command(mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1)
        self.command(mav.MAV_CMD_GET_HOME_POSITION)
        self.command(31_999)
        self.send(mav.MAVLink_param_request_read_message(*self.target, b"COM_OF_LOSS_T", -1))
        self.send(mav.MAVLink_param_request_list_message(*self.target))
        self.send(mav.MAVLink_param_set_message(*self.target, b"COM_OF_LOSS_T", 0.6, mav.MAV_PARAM_TYPE_REAL32))
        self.command(mav.MAV_CMD_DO_SET_MODE, *OFFBOARD_MODE)  # refused: no setpoint stream yet
        self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        for step in range(3):
            self.attitude(step)
            self.tick()
        self.command(mav.MAV_CMD_DO_SET_MODE, *OFFBOARD_MODE)
        self.tick()
        for step in range(3, 640):  # from 441 on no setpoint: the offboard-loss failsafe
            if step % 37 == 0:
                self.attitude(step, q=[0.0, 0.0, 0.0, 0.0])            # refused: not a quaternion
            if step % 41 == 0:
                self.attitude(step, thrust_body=(0.0, 0.0, -1.5))      # refused: beyond -1..1
            if step % 53 == 0:
                self.attitude(step, sender=self.stranger)              # refused: not a served system
            if step == 90:
                self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 20_000)
            if step == 140:
                self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ODOMETRY, -1, component=load_id)
            if step == 180:
                self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ODOMETRY, 0, component=load_id)
                self.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 8_000)
            if step == 250:
                self.attitude(step, mask=mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | px4.THRUST_BODY_SET)
            if 300 <= step < 340:
                self.attitude(step, mask=7, thrust=0.36 + 0.001 * (step - 300))   # collective thrust only
            elif 340 <= step < 380:
                self.attitude(step, mask=px4.THRUST_BODY_SET | 3)                 # with a yaw rate
            elif 380 <= step < 420:
                self.position_target(px4.ACCELERATION_MASK, (0.0,) * 6 + (0.2, -0.1, 0.05 * math.sin(step)))
            elif 420 <= step < 440:
                self.position_target(px4.ACCEL_IGNORE | px4.YAW_IGNORE, (0.3, -0.2, -1.0, 0.1, 0.0, 0.0, 0.0, 0.0,
                                                                          0.0))
            elif step == 440:
                self.position_target(px4.ACCELERATION_MASK, (0.0,) * 9, frame=mav.MAV_FRAME_BODY_NED)
                self.position_target(px4.ACCELERATION_MASK | px4.FORCE_SET, (0.0,) * 9)
            elif step < 440:
                self.attitude(step)
            self.tick()
        self.command(mav.MAV_CMD_NAV_LAND)
        for _ in range(100):
            self.tick()
        self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)   # HOLD
        for _ in range(260):
            self.tick()
        self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)   # in flight: frozen
        for _ in range(5):
            self.tick()
        assert ap.frozen and ap.failsafe is not None and ap.accepted_setpoints > 400 and ap.untrusted_commands > 0
        return self.hash.hexdigest()


def decoded(ap: Autopilot, parser: Codec) -> Feed:
    """Datagrams as the in-process loops feed them (and the bench): every message decoded, then handled."""
    return lambda data: [frame for msg in parse_datagram(parser, data).messages for frame in ap.handle(msg)]


def scripted(name: str) -> str:
    """The script's hash with the autopilot fed decoded messages."""
    mission_name, overrides, signed = SCENARIOS[name]
    m = load(mission_name, overrides)
    ap, parser = scenario.autopilot(m), Codec(255, 0)
    return Script(m, signed, ap, parser, decoded(ap, parser)).run()


def served(name: str) -> str:
    """The script's hash with the datagrams going through the bridge's own receive path (Bridge._parse, the fast
    frames handled from their values), what it sends to the peer captured instead of sent."""
    mission_name, overrides, signed = SCENARIOS[name]
    m = load(mission_name, overrides)
    bridge = Bridge(m, "udpin:127.0.0.1:0", None, lockstep=True)
    sent: list[bytes] = []
    bridge.send = sent.extend  # type: ignore[method-assign]

    def feed(data: bytes) -> list[bytes]:
        sent.clear()
        bridge._parse(data)
        return list(sent)

    return Script(m, signed, bridge.autopilot, bridge.parser, feed).run()


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_bridge_sends_the_recorded_bytes(name: str) -> None:
    if not compiled_taut_step()[1]:
        pytest.skip("recorded with the compiled plant")
    assert scripted(name) == RECORDED[name]


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_servers_receive_path_answers_as_the_decoded_messages_do(name: str) -> None:
    assert served(name) == scripted(name)


def floats() -> st.SearchStrategy[float]:
    """float32 values, with NaN, infinities, zeros of both signs and values beyond the autopilot's limits."""
    return st.one_of(st.floats(width=32, allow_nan=False, allow_infinity=False),
                     st.sampled_from([0.0, -0.0, 1.0, -1.0, 1.0005, 150.0, math.inf, -math.inf, math.nan]))


@st.composite
def attitude_targets(draw: st.DrawFn) -> codec.SetAttitudeTargetThrustBody:
    """A SET_ATTITUDE_TARGET with thrust_body: any type mask bits the autopilot reads, any target, odd values."""
    mask = draw(st.sampled_from([0, 1, 2, 4, 7, 32, 35, 39, 128, 128 | 32, 128 | 39, 7 | 128]))
    q = draw(st.one_of(st.lists(floats(), min_size=4, max_size=4),
                       st.just([0.9238795, 0.0, 0.0, 0.3826834]), st.just([0.0, 0.0, 0.0, 0.0])))
    target = draw(st.sampled_from([(1, 1), (0, 0), (1, 0), (2, 1), (1, 7)]))
    return codec.SetAttitudeTargetThrustBody(draw(st.integers(0, 2**32 - 1)), *target, mask, q,
                                             *[draw(floats()) for _ in range(4)],
                                             [draw(floats()) for _ in range(3)])


@pytest.mark.parametrize("vehicle", ["fully_actuated", "quadrotor"])
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_a_setpoint_taken_from_its_values_is_the_decoded_messages(vehicle: str, data: st.DataObject) -> None:
    """The bridge's receive path (a setpoint straight from its payload's values) and the decoded message: the same
    answers, the same command and the same flight, for setpoints accepted or refused for any reason (senders
    served or not, signed or not)."""
    m = load(None if vehicle == "fully_actuated" else "quadrotor/hover", [])
    bridge = Bridge(m, "udpin:127.0.0.1:0", None, lockstep=True)
    sent: list[bytes] = []
    bridge.send = sent.extend  # type: ignore[method-assign]
    ap, parser = scenario.autopilot(m), Codec(255, 0)
    senders = {system: Codec(system, 191) for system in (m.link.system_id, 42)}
    if data.draw(st.booleans(), label="signed"):
        for c in (bridge.parser, parser, *senders.values(), bridge.autopilot.vehicle_codec,
                  bridge.autopilot.load_codec, ap.vehicle_codec, ap.load_codec):
            c.enable_signing(KEY, timestamp=1_000)
    arm = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    offboard = mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, *OFFBOARD_MODE, 0, 0, 0, 0)
    hover = codec.SetAttitudeTargetThrustBody(0, 1, 1, 39, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.3, [0.0, 0.0, -0.3])
    script = [[hover], [hover], [arm], [offboard]]
    script += data.draw(st.lists(st.lists(attitude_targets(), min_size=1, max_size=2), min_size=1, max_size=10))
    for msgs in script:  # a datagram of one or two messages
        sender = senders[data.draw(st.sampled_from(sorted(senders)), label="sender")]
        datagram = b"".join((sender if msg.get_type() == "SET_ATTITUDE_TARGET" else senders[1]).frame(msg)
                            for msg in msgs)
        sent.clear()
        bridge._parse(datagram)
        assert sent == decoded(ap, parser)(datagram)
        assert bridge.autopilot.tick() == ap.tick()
    b = bridge.autopilot
    assert repr(b.command) == repr(ap.command)
    assert (b.accepted_setpoints, b.untrusted_commands, b.setpoint_stamp_ms, b.plant.state) \
        == (ap.accepted_setpoints, ap.untrusted_commands, ap.setpoint_stamp_ms, ap.plant.state)
    assert parser_state(bridge.parser) == parser_state(parser)


def parser_state(c: Codec) -> tuple[object, ...]:
    """What receiving moves in a codec: its counters and the signing state."""
    s = c.signing
    return (c.total_packets_received, c.total_bytes_received, c.total_receive_errors, c.buf_len(),
            c.expected_length, s.sig_count, s.goodsig_count, s.badsig_count, s.reject_count, s.unsigned_count,
            sorted(s.stream_timestamps.items()))
