"""pymavlink's v20 codec with PX4's ``thrust_body`` extension of SET_ATTITUDE_TARGET, and the datagram feed.

pymavlink 2.4.50 does not define ``thrust_body``; :class:`SetAttitudeTargetThrustBody` appends it after the base
payload, as MAVLink 2 extensions are laid out (in declaration order, after the size-sorted base fields; not part
of CRC_EXTRA, so the checksum seed stays 49), and :class:`Codec` decodes it back.

The fast path. The messages that cross the link every lockstep step (the bridge's telemetry, the app's setpoints,
heartbeats and acknowledgements: :data:`FAST_TYPES`) are packed (:meth:`Codec.frame`) and unpacked
(:func:`decode_fast`, used by :func:`parse_datagram`) with ``struct`` and pymavlink's CRC (CRC-16/MCRF4XX seeded
with the message's CRC_EXTRA) instead of pymavlink's generic code, into the same message objects with the same
attributes. A received frame takes the fast path only when pymavlink would accept it: MAVLink 2, no unknown
incompatibility flag, a fast type, whole, its CRC right, and with signing on, signed and verified by the codec's
own :meth:`Codec.check_signature` (SHA-256, cheap); anything else (MAVLink 1, another message, a bad CRC, a
frame cut short, a signature refused) ends the fast prefix, and pymavlink parses the rest of the datagram as it
always did, so what it refuses and counts is unchanged (tests/test_fast_decode.py compares the two).

Telemetry packed from its values every step (the bridge's) goes through a :class:`FramePacker` per message type:
the bytes of :meth:`Codec.fast_frame`, with the payload's constant part and the headers packed once.
"""

from __future__ import annotations

import hashlib
import operator
import re
import struct
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import common as mavlink

from offboard.kernel.errors import SlungloadError


class LinkError(SlungloadError):
    """The link cannot be opened or used as asked (a bad URL, a port in use, a closed link)."""

    exit_code = 2


class SetAttitudeTargetThrustBody(mavlink.MAVLink_set_attitude_target_message):
    """SET_ATTITUDE_TARGET with its MAVLink 2 extension field ``thrust_body[3]`` (body FRD, -1..1).

    The base payload (39 bytes) is packed by the generated code; the extension (3 little-endian float32)
    follows it. CRC_EXTRA covers the base fields only, so it stays the generated value (49).
    """

    fieldnames = [*mavlink.MAVLink_set_attitude_target_message.fieldnames, "thrust_body"]
    ordered_fieldnames = [*mavlink.MAVLink_set_attitude_target_message.ordered_fieldnames, "thrust_body"]
    fieldtypes = [*mavlink.MAVLink_set_attitude_target_message.fieldtypes, "float"]
    extension = struct.Struct("<3f")

    def __init__(self, time_boot_ms: int, target_system: int, target_component: int, type_mask: int,
                 q: Sequence[float], body_roll_rate: float, body_pitch_rate: float, body_yaw_rate: float,
                 thrust: float, thrust_body: Iterable[float] = (0.0, 0.0, 0.0)) -> None:
        super().__init__(time_boot_ms, target_system, target_component, type_mask, q, body_roll_rate,
                         body_pitch_rate, body_yaw_rate, thrust)
        self._fieldnames = SetAttitudeTargetThrustBody.fieldnames
        self.thrust_body = [float(v) for v in thrust_body]

    def pack(self, mav: mavlink.MAVLink, force_mavlink1: bool = False) -> bytes:
        if force_mavlink1:
            raise LinkError("thrust_body is a MAVLink 2 extension; it cannot be sent as MAVLink 1")
        base = self.unpacker.pack(self.time_boot_ms, *self.q, self.body_roll_rate, self.body_pitch_rate,
                                  self.body_yaw_rate, self.thrust, self.target_system, self.target_component,
                                  self.type_mask)
        return self._pack(mav, self.crc_extra, base + self.extension.pack(*self.thrust_body))


def _extension_bytes(msg: mavlink.MAVLink_message, offset: int, size: int) -> bytes:
    """The payload bytes [offset, offset + size) of a received MAVLink 2 frame, zero-filled as truncated."""
    buf = msg.get_msgbuf()
    if buf[0] != mavlink.PROTOCOL_MARKER_V2:
        return bytes(size)
    payload = bytes(buf[10:10 + buf[1]])
    return (payload[offset:offset + size]).ljust(size, b"\x00")


_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_SCAN_HEAD = struct.Struct("<xBB4xHB")    # payload length, incompatibility flags, message id (low 16, high 8 bits)
_SIGNATURE_HEAD = struct.Struct("<BQ")   # link id, then the 48-bit timestamp (the first 7 bytes are sent)
SIGNATURE_LEN = 13                       # link id (1), timestamp (6), signature (6)
SIGNATURE_REFUSED = "Invalid signature"  # pymavlink's reason for a frame a keyed receiver refuses
KEY_BYTES = 32


def _refuse_unsigned(mav: mavlink.MAVLink, msg_id: int) -> bool:
    """pymavlink's allow_unsigned_callback of a keyed codec: nothing unsigned is accepted (and each is counted)."""
    return False


class Fields(NamedTuple):
    """A message to send as its type (a fast type's class, :data:`FAST_TYPES`) and its payload values in wire
    order, arrays flattened and the extension last (:meth:`FastType.values`): :meth:`Codec.frame` packs it to the
    bytes of the message object with those fields, without building one."""

    msg_type: type[mavlink.MAVLink_message]
    values: tuple[Any, ...]


class Codec(mavlink.MAVLink):
    """pymavlink's v20 codec, decoding SET_ATTITUDE_TARGET with its ``thrust_body`` extension.

    :meth:`frame` packs a message and advances the sequence number (pymavlink's ``pack`` alone does not);
    :meth:`fast_frame` builds the same bytes from the payload values, without a message object.

    MAVLink 2 signing (:meth:`enable_signing`): every frame sent is signed (both paths), and a received frame
    without a valid signature (unsigned, MAVLink 1, another key, or replayed: a timestamp that does not increase
    on its stream) is refused; :func:`parse_datagram` counts those apart from unparsable frames.
    """

    seq: int  # set by pymavlink's MAVLink.__init__; declared here because this class advances it

    def __init__(self, system_id: int, component_id: int) -> None:
        super().__init__(None, srcSystem=system_id, srcComponent=component_id)
        self.robust_parsing = True

    def enable_signing(self, secret_key: bytes, link_id: int = 0, timestamp: int | None = None) -> None:
        """Sign what is sent and accept only what is signed with secret_key (32 bytes). The timestamp starts at
        the wall clock (MAVLink's: 10 us units since 2015-01-01), as the signing protocol asks."""
        if len(secret_key) != KEY_BYTES:
            raise LinkError(f"a MAVLink 2 signing key has {KEY_BYTES} bytes, got {len(secret_key)}")
        signing = self.signing
        signing.secret_key, signing.link_id, signing.sign_outgoing = bytes(secret_key), link_id, True
        signing.timestamp = signing_timestamp() if timestamp is None else timestamp
        signing.allow_unsigned_callback = _refuse_unsigned

    @property
    def signed(self) -> bool:
        """Whether this codec signs what it sends (and refuses what is not signed)."""
        return bool(self.signing.sign_outgoing)

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        """pymavlink's check with the signature verified first: pymavlink moves the stream's timestamp before it
        compares signatures, so one frame signed with another key and a far timestamp would block the stream."""
        key = self.signing.secret_key
        if key is None or hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6] != bytes(msgbuf[-6:]):
            return False
        return bool(super().check_signature(msgbuf, srcSystem, srcComponent))

    def _sign(self, unsigned: bytes) -> bytes:
        """The frame (header flagged as signed, CRC computed with that flag) followed by its signature block."""
        signing = self.signing
        assert signing.secret_key is not None, "enable_signing() first"
        block = unsigned + _SIGNATURE_HEAD.pack(signing.link_id, signing.timestamp)[:7]
        signing.timestamp += 1
        return block + hashlib.sha256(signing.secret_key + block).digest()[:6]

    def resign(self, frame: bytes) -> bytes:
        """A frame this codec signed, with a fresh signature (the next timestamp), for a re-send: a receiver
        refuses a signed frame it has already seen. Unsigned frames come back as they are."""
        if not self.signed or len(frame) < 12 + SIGNATURE_LEN or frame[0] != mavlink.PROTOCOL_MARKER_V2 \
                or not frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
            return frame
        return self._sign(frame[:-SIGNATURE_LEN])

    def frame(self, msg: mavlink.MAVLink_message | Fields) -> bytes:
        """The frame of msg from this codec's (system, component), with the next sequence number: byte for byte
        pymavlink's ``msg.pack``, which leaves the same header, payload, CRC and buffer on msg; a fast type
        (:data:`FAST_TYPES`) is packed by struct (:meth:`FastType.pack`), and :class:`Fields` of one straight from
        its values (no message object: the app's setpoint of every step)."""
        if isinstance(msg, Fields):
            data = _ENCODERS[msg.msg_type].frame(self, _ENCODERS[msg.msg_type].packer.pack(*msg.values))[0]
        else:
            fast = _ENCODERS.get(type(msg))
            packed = fast.pack(self, msg) if fast is not None else None
            data = msg.pack(self) if packed is None else packed
        self.seq = (self.seq + 1) % 256
        return data

    def fast_frame(self, msg_type: type[mavlink.MAVLink_message], *values: float) -> bytes:
        """A MAVLink 2 frame of msg_type from its payload values in wire order, arrays flattened.

        Byte for byte what ``frame(msg_type(...))`` gives (trailing zeros of the payload stripped, CRC_EXTRA
        appended to the checksum; signed when signing is on), for the bridge's telemetry, which is packed several
        times a step.
        """
        signed = self.signed
        payload = msg_type.unpacker.pack(*values).rstrip(b"\x00") or b"\x00"
        msg_id = msg_type.id
        header = _HEADER_V2.pack(253, len(payload), mavlink.MAVLINK_IFLAG_SIGNED if signed else 0, 0, self.seq,
                                 self.srcSystem, self.srcComponent, msg_id & 0xFFFF, msg_id >> 16)
        self.seq = (self.seq + 1) % 256
        frame = header + payload + _CRC.pack(crc16(header[1:] + payload, _EXTRA[msg_type.crc_extra]))
        return self._sign(frame) if signed else frame

    def decode(self, msgbuf: bytearray) -> mavlink.MAVLink_message:
        msg = super().decode(msgbuf)
        if msg.get_msgId() != mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            return msg
        size = SetAttitudeTargetThrustBody.extension.size
        base = mavlink.MAVLink_set_attitude_target_message.unpacker.size
        msg.__class__ = SetAttitudeTargetThrustBody  # the same fields, plus the extension
        msg._fieldnames = SetAttitudeTargetThrustBody.fieldnames
        msg.thrust_body = list(SetAttitudeTargetThrustBody.extension.unpack(_extension_bytes(msg, base, size)))
        return msg


_MCRF4XX = getattr(mavlink, "mcrf4xx", None)  # pymavlink's native CRC (fastcrc) when it has it
_EXTRA = [bytes((value,)) for value in range(256)]
_PER_FRAME = ("_header", "_payload", "_msgbuf", "_crc", "_signed", "_link_id")


def crc16(data: bytes | bytearray | memoryview, extra: bytes) -> int:
    """pymavlink's X.25 checksum (CRC-16/MCRF4XX) of data followed by the CRC_EXTRA byte ``extra``."""
    if _MCRF4XX is not None:
        return int(_MCRF4XX(extra, _MCRF4XX(data, 0xFFFF)))
    crc = mavlink.x25crc(data)
    crc.accumulate(extra)
    return int(crc.crc)


class FastType:
    """One message type packed and unpacked by struct, to pymavlink's bytes and pymavlink's message objects.

    ``cls`` is the class of the decoded message (:class:`SetAttitudeTargetThrustBody` for SET_ATTITUDE_TARGET);
    its base payload is the generated ``unpacker``, followed by the MAVLink 2 extension ``extension`` if any. A
    decoded message is a copy of a template instance (the per-type attributes pymavlink's constructor sets) with
    the fields of the payload, which is zero-filled to full size as MAVLink 2 truncation asks.
    """

    def __init__(self, cls: type[mavlink.MAVLink_message], extension: struct.Struct | None = None) -> None:
        base = cls.unpacker
        assert "char" not in cls.fieldtypes, "strings are left to pymavlink (it strips their NULs)"
        self.cls, self.msg_id, self.extra = cls, int(cls.id), _EXTRA[cls.crc_extra]
        self.base_size = base.size
        self.size = base.size + (extension.size if extension is not None else 0)
        self.zeros = bytes(self.size)  # a truncated payload's fill
        self.unpacker, self.extension = base, extension
        names = [name for name in cls.fieldnames if name != "thrust_body"]
        fields = self._slices(cls, names)
        scalars = [(name, start) for name, start, length in fields if not length]
        self.scalar_names = [name for name, _ in scalars]
        self.scalars = operator.itemgetter(*[start for _, start in scalars])
        self.arrays = [(name, start, start + length) for name, start, length in fields if length]
        wire = [name for name in cls.ordered_fieldnames if name != "thrust_body"]
        self.ordered = list(zip(wire, cls.array_lengths))  # wire order, with each field's array length (0: scalar)
        self.packer = struct.Struct(base.format + (extension.format[1:] if extension is not None else ""))
        arrays = dict(self.ordered)
        template = cls(*[[0] * arrays[name] if arrays[name] else 0 for name in names])
        self.template = {k: v for k, v in vars(template).items() if k not in _PER_FRAME and k not in names}

    @staticmethod
    def _slices(cls: type[mavlink.MAVLink_message], names: list[str]) -> list[tuple[str, int, int]]:
        """(name, start, length) of each field in the unpacked tuple, as pymavlink's decode orders them (length
        0: a scalar)."""
        lengths, orders = cls.lengths, cls.orders
        return [(names[i], sum(lengths[:orders[i]]), lengths[orders[i]] if lengths[orders[i]] > 1 else 0)
                for i in range(len(names))]

    def decode(self, frame: bytearray, mlen: int, incompat: int, signed_ok: bool) -> mavlink.MAVLink_message:
        """The message of a whole, checked frame (header 10 bytes, payload mlen bytes, CRC, any signature)."""
        if mlen >= self.size:
            full, at = frame, 10
        else:
            full, at = frame[10:10 + mlen] + bytes(self.size - mlen), 0
        t = self.unpacker.unpack_from(full, at)
        msg = object.__new__(self.cls)  # pymavlink's constructor's work is the template's
        state = msg.__dict__
        state.update(self.template)
        values = self.scalars(t)
        state.update(zip(self.scalar_names, values) if len(self.scalar_names) > 1 else ((self.scalar_names[0],
                                                                                          values),))
        for name, start, stop in self.arrays:
            state[name] = list(t[start:stop])
        if self.extension is not None:
            state["thrust_body"] = list(self.extension.unpack_from(full, at + self.base_size))
        tail = 15 if incompat else 2
        state["_signed"] = signed_ok
        state["_link_id"] = frame[-13] if signed_ok else None
        state["_msgbuf"] = frame
        state["_payload"] = frame[6:len(frame) - tail]
        state["_crc"] = frame[10 + mlen] | frame[11 + mlen] << 8
        state["_header"] = mavlink.MAVLink_header(self.msg_id, incompat, frame[3], mlen, frame[4], frame[5],
                                                  frame[6])
        return msg

    def pack(self, codec: Codec, msg: mavlink.MAVLink_message) -> bytes | None:
        """pymavlink's ``msg.pack(codec)`` (the frame, and the header, payload, CRC and buffer left on msg), or None
        when msg's fields do not pack (pymavlink's own pack then raises its own error)."""
        values: list[Any] = []
        try:
            for name, length in self.ordered:
                value = getattr(msg, name)
                if length:
                    if len(value) < length:
                        return None
                    values += value[:length]
                else:
                    values.append(value)
            if self.extension is not None:
                values += msg.thrust_body
            full = self.packer.pack(*values)
        except (struct.error, TypeError, AttributeError):
            return None
        frame, payload, crc = self.frame(codec, full)
        incompat = mavlink.MAVLINK_IFLAG_SIGNED if codec.signed else 0
        msg._header = mavlink.MAVLink_header(self.msg_id, incompat, 0, len(payload), codec.seq, codec.srcSystem,
                                             codec.srcComponent)
        msg._payload, msg._crc, msg._msgbuf = payload, crc, bytearray(frame)
        return frame

    def frame(self, codec: Codec, full: bytes) -> tuple[bytes, bytes, int]:
        """(frame, payload, CRC) of the packed payload ``full`` from codec's ids with its current sequence number
        (MAVLink 2 truncation of the trailing zeros; signed when the codec signs)."""
        payload = full.rstrip(b"\x00") or full[:1]
        signed = codec.signed
        header = _HEADER_V2.pack(253, len(payload), mavlink.MAVLINK_IFLAG_SIGNED if signed else 0, 0, codec.seq,
                                 codec.srcSystem, codec.srcComponent, self.msg_id & 0xFFFF, self.msg_id >> 16)
        crc = crc16(header[1:] + payload, self.extra)
        frame = header + payload + _CRC.pack(crc)
        return (codec._sign(frame) if signed else frame), payload, crc

    def values(self, data: bytes | bytearray, start: int, mlen: int) -> tuple[Any, ...]:
        """The payload's values of the whole, checked frame at data[start:] in wire order (arrays flattened, the
        extension last), as struct unpacks them: what :meth:`fields_of` gives of the decoded message, without
        building it."""
        if mlen >= self.size:
            return self.packer.unpack_from(data, start + 10)
        return self.packer.unpack_from(data[start + 10:start + 10 + mlen] + self.zeros)  # zero-filled past mlen

    def fields_of(self, msg: mavlink.MAVLink_message) -> tuple[Any, ...]:
        """A message's values in wire order (arrays flattened, the extension last): :meth:`values` of its frame."""
        values: list[Any] = []
        for name, length in self.ordered:
            value = getattr(msg, name)
            if length:
                values += value
            else:
                values.append(value)
        if self.extension is not None:
            values += msg.thrust_body
        return tuple(values)

    def named(self, values: Sequence[Any]) -> dict[str, Any]:
        """The fields of :meth:`values` by name (arrays as lists), in the message's declaration order."""
        fields, at = {}, 0
        for name, length in self.ordered:
            fields[name] = list(values[at:at + length]) if length else values[at]
            at += length or 1
        if self.extension is not None:
            fields["thrust_body"] = list(values[at:])
        return {name: fields[name] for name in self.cls.fieldnames}

    def index(self, name: str) -> int:
        """Where the field ``name`` starts in :meth:`values`."""
        at = 0
        for field_name, length in self.ordered:
            if field_name == name:
                return at
            at += length or 1
        if self.extension is not None and name == "thrust_body":
            return at
        raise KeyError(name)


# The messages of every lockstep step, both ways: decoded by struct and packed by struct (see the module docstring).
FAST_TYPES: dict[int, FastType] = {fast.msg_id: fast for fast in (
    FastType(mavlink.MAVLink_heartbeat_message), FastType(mavlink.MAVLink_command_ack_message),
    FastType(mavlink.MAVLink_local_position_ned_message), FastType(mavlink.MAVLink_attitude_quaternion_message),
    FastType(mavlink.MAVLink_attitude_message), FastType(mavlink.MAVLink_odometry_message),
    FastType(mavlink.MAVLink_actuator_output_status_message), FastType(mavlink.MAVLink_winch_status_message),
    FastType(SetAttitudeTargetThrustBody, SetAttitudeTargetThrustBody.extension),
    FastType(mavlink.MAVLink_set_position_target_local_ned_message))}
_ENCODERS: dict[type, FastType] = {fast.cls: fast for fast in FAST_TYPES.values()}
_ENCODERS[mavlink.MAVLink_set_attitude_target_message] = FastType(mavlink.MAVLink_set_attitude_target_message)


_STRUCT_CODE = re.compile(r"(\d*)([a-zA-Z?])")


class FramePacker:
    """The frames of one generated message type (its ``unpacker`` packs the whole payload: not
    :class:`SetAttitudeTargetThrustBody`) from one codec, packed from the payload's leading values: byte for byte
    :meth:`Codec.fast_frame` of those values followed by the constant ``tail`` (the rest of the payload in wire
    order, arrays flattened), the codec's sequence number advanced alike, for telemetry sent every step.

    The tail is packed once, and so is, per payload length (what MAVLink 2's truncation of the trailing zeros
    leaves) and sequence number, the header and the CRC register after it: a frame is one struct pack of the
    leading values and the CRC of its payload. A codec that signs (signing may be enabled after the packer is
    made), or pymavlink without its native CRC, takes :meth:`Codec.fast_frame` itself.
    """

    def __init__(self, codec: Codec, msg_type: type[mavlink.MAVLink_message], tail: Sequence[Any] = ()) -> None:
        codes = [code for count, letter in _STRUCT_CODE.findall(msg_type.unpacker.format[1:])
                 for code in [letter] * int(count or 1)]
        assert "s" not in codes, "strings are left to pymavlink"
        lead = len(codes) - len(tail)
        self.codec, self.msg_type, self.tail = codec, msg_type, tuple(tail)
        self.pack = struct.Struct("<" + "".join(codes[:lead])).pack
        self.packed_tail = struct.pack("<" + "".join(codes[lead:]), *tail)
        msg_id = int(msg_type.id)
        self.ids = bytes((codec.srcSystem, codec.srcComponent, msg_id & 0xFF, (msg_id >> 8) & 0xFF, msg_id >> 16))
        self.extra = _EXTRA[msg_type.crc_extra]
        self.headers: dict[int, list[tuple[bytes, int]]] = {}  # payload length -> per sequence number

    def _headers(self, length: int) -> list[tuple[bytes, int]]:
        """The frame's start (marker and header) for each sequence number, and the CRC register after the header."""
        assert _MCRF4XX is not None, "the native CRC (see __call__)"
        headers = [bytes((length, 0, 0, seq)) + self.ids for seq in range(256)]
        self.headers[length] = [(b"\xfd" + header, _MCRF4XX(header, 0xFFFF)) for header in headers]
        return self.headers[length]

    def __call__(self, *lead: Any) -> bytes:
        """The frame of the payload (lead, tail), with the codec's next sequence number."""
        codec = self.codec
        if _MCRF4XX is None or codec.signing.sign_outgoing:
            return codec.fast_frame(self.msg_type, *lead, *self.tail)
        payload = (self.pack(*lead) + self.packed_tail).rstrip(b"\x00") or b"\x00"
        seq = codec.seq
        codec.seq = (seq + 1) % 256
        header, register = (self.headers.get(len(payload)) or self._headers(len(payload)))[seq]
        return header + payload + _CRC.pack(_MCRF4XX(self.extra, _MCRF4XX(payload, register)))


Scanned = tuple[FastType, int, int, int, int]   # a checked frame: its type, start, end, payload length, incompat


def scan_fast(codec: Codec, data: bytes) -> tuple[list[Scanned], int]:
    """The leading frames of data that pymavlink would accept and that are fast types, checked (CRC, signature)
    but not yet decoded, as (type, start, end, payload length, incompatibility flags); and the offset where
    pymavlink must take over (len(data): all of it).

    The codec's state moves as pymavlink's parse would move it (bytes and packets received, the signing counters
    and stream timestamps); a codec with a partial frame buffered (a stream) or a parse callback gets nothing here.
    """
    if codec.callback is not None or codec.buf_len() > 0:
        return [], 0
    signing, mcrf4xx = codec.signing, _MCRF4XX
    keyed = signing.secret_key is not None
    scanned: list[Scanned] = []
    i, n = 0, len(data)
    while n - i >= 12 and data[i] == mavlink.PROTOCOL_MARKER_V2:
        mlen, incompat, id_low, id_high = _SCAN_HEAD.unpack_from(data, i)
        fast = FAST_TYPES.get(id_low | id_high << 16)
        if fast is None or incompat & ~mavlink.MAVLINK_IFLAG_SIGNED:
            break
        crc_at = i + 10 + mlen
        end = crc_at + (2 + SIGNATURE_LEN if incompat else 2)
        if end > n:
            break
        body = data[i + 1:crc_at]  # header and payload; the CRC runs over them, then over CRC_EXTRA
        crc = crc16(body, fast.extra) if mcrf4xx is None else mcrf4xx(body + fast.extra, 0xFFFF)
        if crc != data[crc_at] | data[crc_at + 1] << 8:
            break
        if keyed:
            if not (incompat and codec.check_signature(bytearray(data[i:end]), data[i + 5], data[i + 6])):
                break  # pymavlink refuses it (and counts it): its parse takes over from here
            signing.goodsig_count += 1
        if incompat:
            signing.sig_count += 1
        scanned.append((fast, i, end, mlen, incompat))
        i = end
    codec.total_bytes_received += i
    codec.total_packets_received += len(scanned)
    if scanned:
        codec.expected_length = mavlink.HEADER_LEN_V2 + 2  # where pymavlink leaves it after a MAVLink 2 frame
    return scanned, i


def decode_fast(codec: Codec, data: bytes) -> tuple[list[mavlink.MAVLink_message], int]:
    """The messages of the leading frames of data that pymavlink would accept and that are fast types, decoded by
    struct; and the offset where pymavlink must take over (len(data): all of it). See :func:`scan_fast`."""
    scanned, end = scan_fast(codec, data)
    signed = codec.signing.secret_key is not None
    return [fast.decode(bytearray(data[start:stop]), mlen, incompat, signed)
            for fast, start, stop, mlen, incompat in scanned], end


def signing_timestamp() -> int:
    """Now on MAVLink 2 signing's clock: units of 10 us since 2015-01-01T00:00:00Z."""
    return max(0, int((time.time() - SIGNING_EPOCH_UNIX_S) * 100_000))


SIGNING_EPOCH_UNIX_S = 1_420_070_400


@dataclass
class FeedCounts:
    """What one datagram held: messages parsed, frames dropped as unparsable or truncated, and frames a keyed
    receiver refused for their signature (unsigned, another key, replayed)."""

    messages: list[mavlink.MAVLink_message]
    drops: int
    unauthenticated: int = 0


def parse_datagram(codec: Codec, data: bytes, *, stream: bool = False, fast: bool = True) -> FeedCounts:
    """The messages of one datagram (or, with ``stream``, one chunk of a serial byte stream).

    A bad frame makes pymavlink abort the rest of the datagram: it is counted as a drop and the parser reset.
    A datagram's truncated last frame is a drop too; on a stream it is kept for the next chunk. The leading
    frames of the fast types are decoded by :func:`decode_fast`, the rest by pymavlink, with the same result
    (``fast`` False: pymavlink alone, the reference tests/test_fast_decode.py compares against).
    """
    quick, start = decode_fast(codec, data) if fast else ([], 0)
    return parse_rest(codec, data, quick, start, stream=stream)


def parse_rest(codec: Codec, data: bytes, quick: list[mavlink.MAVLink_message], start: int, *,
               stream: bool = False) -> FeedCounts:
    """:func:`parse_datagram` once the fast path has decoded the messages ``quick`` of data[:start]: pymavlink
    parses the rest; an exception it raises drops the whole datagram (one drop), as it always did."""
    try:
        parsed = quick + (codec.parse_buffer(data[start:]) or []) if start < len(data) else quick
    except Exception:  # pymavlink raises bare exceptions (signing, CRC in strict mode, ...)
        codec.buf, codec.buf_index = bytearray(), 0
        return FeedCounts([], 1)
    messages = [msg for msg in parsed if msg.get_type() != "BAD_DATA"]
    unauthenticated = sum(1 for msg in parsed if msg.get_type() == "BAD_DATA"
                          and getattr(msg, "reason", "") == SIGNATURE_REFUSED)
    drops = len(parsed) - len(messages) - unauthenticated
    if not stream and codec.buf_len() > 0:
        drops += 1
        codec.buf, codec.buf_index = bytearray(), 0
    return FeedCounts(messages, drops, unauthenticated)
