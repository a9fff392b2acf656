"""pymavlink's v20 codec with PX4's ``thrust_body`` extension of SET_ATTITUDE_TARGET, and the datagram feed.

pymavlink 2.4.50 does not define ``thrust_body``; :class:`SetAttitudeTargetThrustBody` appends it after the base
payload, as MAVLink 2 extensions are laid out (in declaration order, after the size-sorted base fields; not part
of CRC_EXTRA, so the checksum seed stays 49), and :class:`Codec` decodes it back.
"""

from __future__ import annotations

import hashlib
import struct
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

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
_SIGNATURE_HEAD = struct.Struct("<BQ")   # link id, then the 48-bit timestamp (the first 7 bytes are sent)
SIGNATURE_LEN = 13                       # link id (1), timestamp (6), signature (6)
SIGNATURE_REFUSED = "Invalid signature"  # pymavlink's reason for a frame a keyed receiver refuses
KEY_BYTES = 32


def _refuse_unsigned(mav: mavlink.MAVLink, msg_id: int) -> bool:
    """pymavlink's allow_unsigned_callback of a keyed codec: nothing unsigned is accepted (and each is counted)."""
    return False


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

    def frame(self, msg: mavlink.MAVLink_message) -> bytes:
        """The frame of msg from this codec's (system, component), with the next sequence number."""
        data = msg.pack(self)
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
        crc = mavlink.x25crc(header[1:] + payload)
        crc.accumulate(bytes((msg_type.crc_extra,)))
        frame = header + payload + _CRC.pack(crc.crc)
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


def parse_datagram(codec: Codec, data: bytes, *, stream: bool = False) -> FeedCounts:
    """The messages of one datagram (or, with ``stream``, one chunk of a serial byte stream).

    A bad frame makes pymavlink abort the rest of the datagram: it is counted as a drop and the parser reset.
    A datagram's truncated last frame is a drop too; on a stream it is kept for the next chunk.
    """
    try:
        parsed = codec.parse_buffer(data) or []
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
