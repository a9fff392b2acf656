"""The fast path of the codec against pymavlink: the hot messages packed by struct are pymavlink's bytes, and
decoded by struct they are pymavlink's message objects, attribute for attribute; truncated payloads, corrupted
bytes, MAVLink 1, signed frames (good, replayed, another key, unsigned to a keyed receiver) and byte streams give
what pymavlink alone gives, messages, counts and the parser's state alike (``parse_datagram(..., fast=False)``
is pymavlink alone)."""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as stock

from offboard.kernel.mavlink import codec

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(2, 34))
EXAMPLES = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
INTEGERS = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
            "uint32_t": (0, 2**32 - 1), "int32_t": (-2**31, 2**31 - 1), "uint64_t": (0, 2**64 - 1)}
FAST = sorted(codec.FAST_TYPES.values(), key=lambda f: f.msg_id)
ENCODED = [*FAST, codec.FastType(stock.MAVLink_set_attitude_target_message)]


def float32s(draw: st.DrawFn, special: bool) -> float:
    """A float32 value; with ``special`` also NaN, infinities and signed zeros (more zeros: truncated payloads)."""
    if special:
        return draw(st.one_of(st.floats(width=32), st.sampled_from([0.0, -0.0, 0.0, math.inf, math.nan])))
    return draw(st.one_of(st.floats(width=32, allow_nan=False, allow_infinity=False), st.just(0.0)))


@st.composite
def messages(draw: st.DrawFn, fast: codec.FastType, special: bool = True) -> stock.MAVLink_message:
    """A message of the fast type with random field values (zeros often, so that MAVLink 2 truncates)."""
    cls = fast.cls
    arrays = dict(fast.ordered)
    names = [name for name in cls.fieldnames if name != "thrust_body"]
    args: list[Any] = []
    for name, kind in zip(names, cls.fieldtypes):
        def one() -> Any:
            if kind == "float":
                return float32s(draw, special)
            low, high = INTEGERS[kind]
            return draw(st.one_of(st.integers(low, high), st.just(0)))
        args.append([one() for _ in range(arrays[name])] if arrays[name] else one())
    if fast.extension is not None:
        args.append([float32s(draw, special) for _ in range(3)])
    return cls(*args)


def state(msg: stock.MAVLink_message) -> tuple[type, str]:
    """Everything a message object holds (its header's fields too), NaN-safe to compare."""
    fields = {k: vars(v) if isinstance(v, stock.MAVLink_header) else v for k, v in sorted(vars(msg).items())}
    return type(msg), repr(fields)


def codec_state(c: codec.Codec) -> tuple[Any, ...]:
    s = c.signing
    return (c.total_packets_received, c.total_bytes_received, c.total_receive_errors, c.buf_len(),
            c.expected_length, s.sig_count, s.goodsig_count, s.badsig_count, s.reject_count, s.unsigned_count,
            sorted(s.stream_timestamps.items()), s.timestamp)


def receivers(key: bytes | None = None) -> tuple[codec.Codec, codec.Codec]:
    """Two identical receivers: one for the fast path, one for pymavlink alone."""
    pair = codec.Codec(255, 0), codec.Codec(255, 0)
    if key is not None:
        for c in pair:
            c.enable_signing(key, timestamp=1_000)
    return pair


def same_parse(data: bytes, fast_rx: codec.Codec, slow_rx: codec.Codec, stream: bool = False) -> int:
    """Parse data both ways and check everything agrees; how many messages."""
    quick = codec.parse_datagram(fast_rx, data, stream=stream)
    slow = codec.parse_datagram(slow_rx, data, stream=stream, fast=False)
    assert [state(m) for m in quick.messages] == [state(m) for m in slow.messages]
    assert (quick.drops, quick.unauthenticated) == (slow.drops, slow.unauthenticated)
    assert codec_state(fast_rx) == codec_state(slow_rx)
    return len(quick.messages)


def sender(system: int = 1, component: int = 1, key: bytes | None = None, seq: int = 0) -> codec.Codec:
    c = codec.Codec(system, component)
    c.seq = seq
    if key is not None:
        c.enable_signing(key, link_id=3, timestamp=5_000)
    return c


def reference_frame(msg: stock.MAVLink_message, c: codec.Codec, key: bytes | None) -> bytes:
    """pymavlink's own pack of msg from a stock MAVLink object in c's state (ids, sequence, signing)."""
    ref = stock.MAVLink(None, srcSystem=c.srcSystem, srcComponent=c.srcComponent)
    ref.seq = c.seq
    if key is not None:
        ref.signing.secret_key, ref.signing.link_id = key, c.signing.link_id
        ref.signing.sign_outgoing, ref.signing.timestamp = True, c.signing.timestamp
    return bytes(msg.pack(ref))


# ---- encoding -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fast", ENCODED, ids=lambda f: f.cls.__name__)
@pytest.mark.parametrize("signed", [False, True])
@EXAMPLES
@given(data=st.data(), seq=st.integers(0, 255))
def test_fast_frames_are_pymavlinks_bytes_and_leave_its_attributes(fast: codec.FastType, signed: bool,
                                                                   data: st.DataObject, seq: int) -> None:
    msg = data.draw(messages(fast))
    key = KEY if signed else None
    c = sender(1, 1, key, seq)
    expected = reference_frame(msg, c, key)
    packed_by_pymavlink = state(msg)
    assert c.frame(msg) == expected
    assert state(msg) == packed_by_pymavlink  # header, payload, CRC and buffer as pymavlink's pack left them
    assert c.seq == (seq + 1) % 256
    if signed:
        assert c.signing.timestamp == 5_001


@pytest.mark.parametrize("fast", FAST, ids=lambda f: f.cls.__name__)
@pytest.mark.parametrize("signed", [False, True])
@EXAMPLES
@given(data=st.data(), seq=st.integers(0, 255))
def test_fields_frame_as_their_message_does(fast: codec.FastType, signed: bool, data: st.DataObject,
                                            seq: int) -> None:
    """A message sent as its payload's values (codec.Fields: no message object) is pymavlink's bytes of the message
    with those fields, sequence and signature alike."""
    msg = data.draw(messages(fast))
    key = KEY if signed else None
    c = sender(1, 1, key, seq)
    expected = reference_frame(msg, c, key)
    assert c.frame(codec.Fields(fast.cls, fast.fields_of(msg))) == expected
    assert c.seq == (seq + 1) % 256


@pytest.mark.parametrize("fast", FAST, ids=lambda f: f.cls.__name__)
@EXAMPLES
@given(data=st.data())
def test_values_are_the_decoded_messages_fields(fast: codec.FastType, data: st.DataObject) -> None:
    """What scan_fast hands out as values (struct, no message object) is the fields of pymavlink's message of the
    same frame, truncated payloads (zero-filled) included; named() names them as the message does."""
    msgs = [data.draw(messages(fast)) for _ in range(data.draw(st.integers(1, 3)))]
    c = sender(2, 7)
    frames = b"".join(c.frame(m) for m in msgs)
    scanned, end = codec.scan_fast(codec.Codec(255, 0), frames)
    assert end == len(frames) and len(scanned) == len(msgs)
    decoded = codec.parse_datagram(codec.Codec(255, 0), frames, fast=False).messages
    for (kind, start, stop, mlen, _), msg in zip(scanned, decoded):
        assert kind is fast and frames[start + 1] == mlen and bytes(msg.get_msgbuf()) == frames[start:stop]
        values = fast.values(frames, start, mlen)
        assert repr(values) == repr(fast.fields_of(msg))  # NaN-safe
        named = fast.named(values)
        assert list(named) == list(msg.get_fieldnames())
        assert repr(named) == repr({name: getattr(msg, name) for name in msg.get_fieldnames()})


@pytest.mark.parametrize("fast", [f for f in FAST if f.extension is None], ids=lambda f: f.cls.__name__)
@pytest.mark.parametrize("signed", [False, True])
@EXAMPLES
@given(data=st.data(), seq=st.integers(0, 255))
def test_frame_packers_send_pymavlinks_bytes(fast: codec.FastType, signed: bool, data: st.DataObject,
                                             seq: int) -> None:
    """A FramePacker's frames (the leading values packed each time, the rest a constant tail) are pymavlink's bytes
    of the message, twice as the sequence number moves on (and wraps); with signing enabled after the packer was
    made, signed as fast_frame signs them."""
    msg = data.draw(messages(fast))
    values = fast.fields_of(msg)
    lead = data.draw(st.integers(0, len(values)))
    key = KEY if signed else None
    c = sender(1, 1, None, seq)
    packer = codec.FramePacker(c, fast.cls, values[lead:])
    if key is not None:
        c.enable_signing(key, link_id=3, timestamp=5_000)
    for _ in range(2):
        expected = reference_frame(msg, c, key)
        assert packer(*values[:lead]) == expected
    assert c.seq == (seq + 2) % 256


def test_a_message_whose_fields_do_not_pack_fails_as_pymavlink_fails() -> None:
    short = stock.MAVLink_attitude_quaternion_message(1, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0, 1.0])
    with pytest.raises(IndexError):
        codec.Codec(1, 1).frame(short)
    with pytest.raises(IndexError):
        short.pack(stock.MAVLink(None))


# ---- decoding -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fast", FAST, ids=lambda f: f.cls.__name__)
@EXAMPLES
@given(data=st.data(), seq=st.integers(0, 255), system=st.integers(0, 255), component=st.integers(0, 255))
def test_fast_decode_is_pymavlinks_message(fast: codec.FastType, data: st.DataObject, seq: int, system: int,
                                           component: int) -> None:
    msgs = [data.draw(messages(fast)) for _ in range(data.draw(st.integers(1, 3)))]
    c = sender(system, component, seq=seq)
    frames = b"".join(c.frame(m) for m in msgs)
    fast_rx, slow_rx = receivers()
    assert codec.decode_fast(codec.Codec(255, 0), frames)[1] == len(frames)  # all of it on the fast path
    assert same_parse(frames, fast_rx, slow_rx) == len(msgs)


@pytest.mark.parametrize("fast", FAST, ids=lambda f: f.cls.__name__)
@EXAMPLES
@given(data=st.data())
def test_any_payload_length_is_read_as_pymavlink_reads_it(fast: codec.FastType, data: st.DataObject) -> None:
    """A payload cut anywhere (zero-filled by the receiver) or longer than the type's (the rest ignored), its CRC
    right: the same message both ways."""
    msg = data.draw(messages(fast))
    full = bytes(codec.Codec(1, 1).frame(msg))
    payload = full[10:-2].ljust(fast.size, b"\x00")
    length = data.draw(st.integers(0, min(255, fast.size + 8)))
    body = (payload + bytes(range(1, 9)))[:length]
    header = bytes([253, length]) + full[2:10]
    frame = header + body + codec._CRC.pack(codec.crc16(header[1:] + body, fast.extra))
    assert same_parse(frame, *receivers()) == 1


@st.composite
def datagrams(draw: st.DrawFn) -> bytes:
    """Several frames of fast and other types (a STATUSTEXT, a MAVLink 1 HEARTBEAT) in one datagram."""
    c = sender(1, 1)
    parts = []
    for _ in range(draw(st.integers(1, 4))):
        choice = draw(st.integers(0, len(FAST) + 1))
        if choice < len(FAST):
            parts.append(c.frame(draw(messages(FAST[choice], special=False))))
        elif choice == len(FAST):
            parts.append(c.frame(stock.MAVLink_statustext_message(4, b"not a fast type", 0, 0)))
        else:
            parts.append(bytes(stock.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(stock.MAVLink(None), True)))
    return b"".join(parts)


@EXAMPLES
@given(data=datagrams(), where=st.integers(0, 10_000), value=st.integers(0, 255), cut=st.integers(0, 300))
def test_corrupted_and_cut_datagrams_are_refused_as_pymavlink_refuses_them(data: bytes, where: int, value: int,
                                                                         cut: int) -> None:
    assert same_parse(data, *receivers()) >= 1
    corrupted = bytearray(data)
    corrupted[where % len(data)] = value
    same_parse(bytes(corrupted), *receivers())
    same_parse(data[:max(1, len(data) - cut)], *receivers())


@EXAMPLES
@given(data=datagrams(), cuts=st.lists(st.integers(1, 2000), max_size=6))
def test_a_stream_cut_anywhere_parses_as_pymavlink_parses_it(data: bytes, cuts: list[int]) -> None:
    fast_rx, slow_rx = receivers()
    edges = sorted({0, len(data), *(c % len(data) for c in cuts)})
    total = sum(same_parse(data[a:b], fast_rx, slow_rx, stream=True) for a, b in zip(edges, edges[1:]))
    assert total >= 1


# ---- signing --------------------------------------------------------------------------------------------------
@EXAMPLES
@given(data=datagrams(), which=st.integers(0, 200), value=st.integers(1, 255))
def test_signed_frames_are_verified_and_refused_as_pymavlink_does(data: bytes, which: int, value: int) -> None:
    """Signed with the key: taken, counted as signed; replayed, another key's, unsigned, or a signature byte changed:
    refused and counted as pymavlink counts them, and the stream timestamps move the same."""
    msgs = [m for m in codec.Codec(9, 9).parse_buffer(data) or [] if m.get_msgbuf()[0] == 253]
    ours, theirs = sender(1, 1, KEY), sender(1, 1, OTHER_KEY)
    signed = b"".join(ours.frame(m) for m in msgs)
    fast_rx, slow_rx = receivers(KEY)
    assert same_parse(signed, fast_rx, slow_rx) == len(msgs)
    assert same_parse(signed, fast_rx, slow_rx) == 0                                   # replayed
    assert same_parse(data, fast_rx, slow_rx) == 0                                     # unsigned, MAVLink 1
    assert same_parse(b"".join(theirs.frame(m) for m in msgs), fast_rx, slow_rx) == 0  # another key
    fresh = ours.frame(stock.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    tampered = bytearray(fresh)
    tampered[len(fresh) - 1 - which % codec.SIGNATURE_LEN] ^= value
    assert same_parse(bytes(tampered), fast_rx, slow_rx) == 0
    assert same_parse(fresh, fast_rx, slow_rx) == 1  # the frame itself still passes after its tampered copy


@EXAMPLES
@given(data=datagrams())
def test_signed_frames_to_a_receiver_without_a_key_are_taken_as_pymavlink_takes_them(data: bytes) -> None:
    msgs = [m for m in codec.Codec(9, 9).parse_buffer(data) or [] if m.get_msgbuf()[0] == 253]
    signed = b"".join(sender(1, 1, KEY).frame(m) for m in msgs)
    assert same_parse(signed, *receivers()) == len(msgs)


def test_a_lockstep_step_is_decoded_on_the_fast_path_whole() -> None:
    """The bridge's telemetry of one step, signed or not, is all fast types: nothing is left to pymavlink."""
    from offboard.kernel.mission import load
    from sim_bridge import scenario

    for key in (None, KEY):
        autopilot = scenario.autopilot(load(None))
        if key is not None:
            for c in (autopilot.vehicle_codec, autopilot.load_codec):
                c.enable_signing(key, timestamp=5_000)
        step = b"".join(autopilot.tick() + autopilot.tick())
        rx = receivers(key)
        assert codec.decode_fast(rx[0], step)[1] == len(step)
        assert same_parse(step, codec.Codec(255, 0) if key is None else receivers(key)[0],
                          codec.Codec(255, 0) if key is None else receivers(key)[1]) >= 6
