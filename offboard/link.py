"""MAVLink 2 on asyncio: the offboard app's link, its setpoint builders and telemetry decoders.

The one place where the controller's force u of (82) (newtons, ENU, the paper's frame) becomes what a real
autopilot takes on the wire (see the design notes on MAVLink), always through :mod:`offboard.frames`:

* ``thrust_body`` (fully actuated vehicle): SET_ATTITUDE_TARGET (82) with the level attitude of heading
  ``vehicle.yaw_deg`` and the MAVLink 2 extension ``thrust_body[3]``: the force in body FRD, divided per axis by
  ``vehicle.max_thrust_n`` (z negative is up). Type mask 39 = THRUST_BODY_SET (32) + ignore the body rates.
  pymavlink 2.4.50 does not define ``thrust_body``; :class:`SetAttitudeTargetThrustBody` appends it after the
  base payload, as MAVLink 2 extensions are laid out (in declaration order, after the size-sorted base
  fields; not part of CRC_EXTRA, so the checksum seed stays 49), and :class:`Codec` decodes it back.
* ``acceleration`` (conventional multirotor with its own attitude loop): SET_POSITION_TARGET_LOCAL_NED in
  MAV_FRAME_LOCAL_NED with type mask 3135 (only afx, afy, afz used). The autopilot's mapping is taken as
  F = accel_mass_kg (a_sp - g), g = (0, 0, 9.81) NED, so the app sends a_sp = F_ned / accel_mass_kg + g.

Transport: an :class:`asyncio.DatagramProtocol` feeds each datagram to the generated v20 parser (a datagram
may carry several messages; a bad one is counted as a drop and the rest of the datagram is still read).
``udpin:HOST:PORT`` binds and learns the peer from its packets (replies go to the latest sender; nothing is
sent before the first); ``udpout:HOST:PORT`` sends first, from a free local port.
A serial device (``/dev/ttyACM0:921600``) is read and written by two small threads through pymavlink's
``mavserial`` (pyserial), handing bytes to the same parser on the loop.
"""

from __future__ import annotations

import asyncio
import math
import queue
import struct
import threading
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from offboard import frames
from offboard.frames import Array

MAV = mavlink
G_N_PER_KG = 9.81
GRAVITY_NED = np.array([0.0, 0.0, G_N_PER_KG])

# ATTITUDE_TARGET_TYPEMASK_THRUST_BODY_SET (32) is newer than pymavlink 2.4.50's enum.
THRUST_BODY_SET = 32
ATTITUDE_THRUST_BODY_MASK = (
    THRUST_BODY_SET
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)  # 39
POSITION_IGNORE = 1 | 2 | 4
VELOCITY_IGNORE = 8 | 16 | 32
ACCEL_IGNORE = 64 | 128 | 256
FORCE_SET = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET  # 512
YAW_IGNORE = 1024 | 2048
ACCELERATION_MASK = POSITION_IGNORE | VELOCITY_IGNORE | YAW_IGNORE  # 3135

# PX4 custom modes: custom_mode = main << 16 | sub << 24.
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_AUTO_LOITER, PX4_SUB_AUTO_LAND = 3, 6
FORCE_DISARM_MAGIC = 21196


class LinkError(RuntimeError):
    """The link cannot be opened or used as asked."""


class CommandTimeout(LinkError):
    """No COMMAND_ACK for a command after every retry."""


# --------------------------------------------------------------------------------------------------------------
# The thrust_body extension of SET_ATTITUDE_TARGET
# --------------------------------------------------------------------------------------------------------------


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
                 thrust: float, thrust_body: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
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


class Codec(mavlink.MAVLink):
    """pymavlink's v20 codec, decoding SET_ATTITUDE_TARGET with its ``thrust_body`` extension.

    :meth:`frame` packs a message and advances the sequence number (pymavlink's ``pack`` alone does not);
    :meth:`fast_frame` builds the same bytes from the payload values, without a message object.
    """

    def __init__(self, system_id: int, component_id: int) -> None:
        super().__init__(None, srcSystem=system_id, srcComponent=component_id)
        self.robust_parsing = True

    def frame(self, msg: mavlink.MAVLink_message) -> bytes:
        """The frame of msg from this codec's (system, component), with the next sequence number."""
        data = msg.pack(self)
        self.seq = (self.seq + 1) % 256
        return data

    def fast_frame(self, msg_type: type, *values: float) -> bytes:
        """An unsigned MAVLink 2 frame of msg_type from its payload values in wire order, arrays flattened.

        Byte for byte what ``frame(msg_type(...))`` gives (trailing zeros of the payload stripped, CRC_EXTRA
        appended to the checksum), for the bridge's telemetry, which is packed several times a step.
        """
        if self.signing.sign_outgoing:
            raise LinkError("fast_frame does not sign; use frame()")
        payload = msg_type.unpacker.pack(*values).rstrip(b"\x00") or b"\x00"
        msg_id = msg_type.id
        header = _HEADER_V2.pack(253, len(payload), 0, 0, self.seq, self.srcSystem, self.srcComponent,
                                 msg_id & 0xFFFF, msg_id >> 16)
        self.seq = (self.seq + 1) % 256
        crc = mavlink.x25crc(header[1:] + payload)
        crc.accumulate(bytes((msg_type.crc_extra,)))
        return header + payload + _CRC.pack(crc.crc)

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


# --------------------------------------------------------------------------------------------------------------
# Force (ENU, newtons) <-> what goes on the wire
# --------------------------------------------------------------------------------------------------------------


def level_attitude(yaw_deg: float) -> Array:
    """The level attitude (body FRD -> NED quaternion w, x, y, z) of ENU heading yaw_deg."""
    return frames.quaternion_from_yaw_ned(frames.yaw_enu_to_ned(math.radians(yaw_deg)))


def force_to_thrust_body(force_enu_n: Array, yaw_deg: float, max_thrust_n: Sequence[float]) -> tuple[Array, Array]:
    """(q, thrust_body): the level attitude held and the force in its body FRD, normalised per axis.

    Not clipped: a component beyond -1..1 means the force exceeds the vehicle's configured thrust.
    """
    q = level_attitude(yaw_deg)
    force_frd = frames.ned_to_frd(frames.enu_to_ned(force_enu_n), q)
    return q, force_frd / np.asarray(max_thrust_n, dtype=float)


def thrust_body_to_force_ned(q_wxyz: Array, thrust_body: Array, max_thrust_n: Sequence[float]) -> Array:
    """The world force (NED, newtons) of a normalised body thrust at attitude q."""
    return frames.frd_to_ned(np.asarray(thrust_body, dtype=float) * np.asarray(max_thrust_n, dtype=float), q_wxyz)


def force_to_acceleration_ned(force_enu_n: Array, accel_mass_kg: float) -> Array:
    """a_sp (NED, m/s^2) with F = accel_mass_kg (a_sp - g): a_sp = F_ned / accel_mass_kg + g."""
    return frames.enu_to_ned(force_enu_n) / accel_mass_kg + GRAVITY_NED


def acceleration_ned_to_force(accel_ned_m_s2: Array, accel_mass_kg: float) -> Array:
    """The force (NED, newtons) an acceleration setpoint asks for: accel_mass_kg (a_sp - g)."""
    return accel_mass_kg * (np.asarray(accel_ned_m_s2, dtype=float) - GRAVITY_NED)


def thrust_body_setpoint(force_enu_n: Array, yaw_deg: float, max_thrust_n: Sequence[float], time_boot_ms: int,
                         target_system: int, target_component: int) -> SetAttitudeTargetThrustBody:
    """SET_ATTITUDE_TARGET (mask 39) carrying the force as a level attitude and thrust_body (clipped to -1..1)."""
    q, thrust_body = force_to_thrust_body(force_enu_n, yaw_deg, max_thrust_n)
    thrust_body = np.clip(thrust_body, -1.0, 1.0)
    return SetAttitudeTargetThrustBody(int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component,
                                       ATTITUDE_THRUST_BODY_MASK, [float(v) for v in q], 0.0, 0.0, 0.0,
                                       float(min(1.0, np.linalg.norm(thrust_body))), thrust_body)


def acceleration_setpoint(force_enu_n: Array, accel_mass_kg: float, time_boot_ms: int, target_system: int,
                          target_component: int) -> mavlink.MAVLink_set_position_target_local_ned_message:
    """SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, mask 3135) with the acceleration that yields the force."""
    a = force_to_acceleration_ned(force_enu_n, accel_mass_kg)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, mavlink.MAV_FRAME_LOCAL_NED,
        ACCELERATION_MASK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(a[0]), float(a[1]), float(a[2]), 0.0, 0.0)


def setpoint(output: str, force_enu_n: Array, vehicle: Any, accel_mass_kg: float, time_boot_ms: int,
             target_system: int, target_component: int) -> mavlink.MAVLink_message:
    """The setpoint of the mission's ``vehicle.output`` mode ("thrust_body" or "acceleration")."""
    if output == "thrust_body":
        return thrust_body_setpoint(force_enu_n, vehicle.yaw_deg, vehicle.max_thrust_n, time_boot_ms,
                                    target_system, target_component)
    if output == "acceleration":
        return acceleration_setpoint(force_enu_n, accel_mass_kg, time_boot_ms, target_system, target_component)
    raise LinkError(f"unknown output mode {output!r}")


def heartbeat_onboard() -> mavlink.MAVLink_heartbeat_message:
    """A companion computer's HEARTBEAT: MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                             0, 0, mavlink.MAV_STATE_ACTIVE, 3)


# --------------------------------------------------------------------------------------------------------------
# Telemetry decoders
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Odometry:
    """A body's state from ODOMETRY or LOCAL_POSITION_NED, converted to ENU.

    body is "vehicle" or "load" (chosen by the sender's ids, never by content); time_s is the sender's
    boot time; q_wxyz the attitude (body FRD -> NED), None when the message carries none.
    """

    body: str
    time_s: float
    time_boot_ms: int
    state: frames.BodyState
    q_wxyz: Array | None


@dataclass(frozen=True)
class Attitude:
    time_s: float
    time_boot_ms: int
    q_wxyz: Array


@dataclass(frozen=True)
class Cable:
    """Cable length |P - p| (m) and tension (N) from WINCH_STATUS (whose tension is in kg of force)."""

    time_s: float
    length_m: float
    tension_n: float


@dataclass(frozen=True)
class Heartbeat:
    system: int
    component: int
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def px4_mode(self) -> tuple[int, int]:
        """(main, sub) of PX4's custom mode."""
        return (self.custom_mode >> 16) & 0xFF, (self.custom_mode >> 24) & 0xFF


@dataclass(frozen=True)
class CommandAck:
    system: int
    component: int
    command: int
    result: int
    result_param2: int
    target_system: int
    target_component: int

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED


@dataclass(frozen=True)
class StatusText:
    system: int
    component: int
    severity: int
    text: str


@dataclass(frozen=True)
class Timesync:
    system: int
    component: int
    tc1: int
    ts1: int


Event = Odometry | Attitude | Cable | Heartbeat | CommandAck | StatusText | Timesync


def _velocity_ned(msg: mavlink.MAVLink_odometry_message, q: Array) -> Array:
    v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
    if msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD:
        return frames.frd_to_ned(v, q)
    return v


@dataclass(frozen=True)
class Decoder:
    """Turns messages into events; the vehicle is (target_system, target_component), the load its own ids."""

    target_system: int = 1
    target_component: int = 1
    load_system: int = 1
    load_component: int = 25

    def body_of(self, msg: mavlink.MAVLink_message) -> str | None:
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if source == (self.target_system, self.target_component):
            return "vehicle"
        if source == (self.load_system, self.load_component):
            return "load"
        return None

    def decode(self, msg: mavlink.MAVLink_message) -> Event | None:
        """The event of one message, or None for messages (or senders) the app does not use."""
        kind = msg.get_type()
        system, component = msg.get_srcSystem(), msg.get_srcComponent()
        if kind == "HEARTBEAT":
            return Heartbeat(system, component, msg.type, msg.autopilot, msg.base_mode, msg.custom_mode,
                             msg.system_status)
        if kind == "COMMAND_ACK":
            return CommandAck(system, component, msg.command, msg.result, msg.result_param2,
                              msg.target_system, msg.target_component)
        if kind == "STATUSTEXT":
            text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else str(msg.text)
            return StatusText(system, component, msg.severity, text.rstrip("\x00"))
        if kind == "TIMESYNC":
            return Timesync(system, component, msg.tc1, msg.ts1)
        body = self.body_of(msg)
        if body is None:
            return None
        if kind == "ODOMETRY":
            q = np.array(msg.q, dtype=float)
            q = q if np.all(np.isfinite(q)) and np.linalg.norm(q) > 0 else np.array([1.0, 0.0, 0.0, 0.0])
            state = frames.BodyState.from_ned(np.array([msg.x, msg.y, msg.z], dtype=float), _velocity_ned(msg, q))
            return Odometry(body, msg.time_usec * 1e-6, msg.time_usec // 1000, state, q)
        if kind == "LOCAL_POSITION_NED" and body == "vehicle":
            state = frames.BodyState.from_ned(np.array([msg.x, msg.y, msg.z], dtype=float),
                                              np.array([msg.vx, msg.vy, msg.vz], dtype=float))
            return Odometry(body, msg.time_boot_ms * 1e-3, msg.time_boot_ms, state, None)
        if kind == "ATTITUDE_QUATERNION" and body == "vehicle":
            return Attitude(msg.time_boot_ms * 1e-3, msg.time_boot_ms,
                            np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float))
        if kind == "WINCH_STATUS":
            return Cable(msg.time_usec * 1e-6, float(msg.line_length), float(msg.tension) * G_N_PER_KG)
        return None


# --------------------------------------------------------------------------------------------------------------
# Endpoints and the link
# --------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Endpoint:
    """A parsed link URL: kind "udpin" | "udpout" | "serial", host (or device) and port (or baud)."""

    kind: str
    host: str
    port: int

    @classmethod
    def parse(cls, url: str, default_host: str = "0.0.0.0") -> "Endpoint":
        """``udpin:HOST:PORT``, ``udpout:HOST:PORT`` (also with ``://``; an empty HOST is default_host),
        or ``DEVICE[:BAUD]``."""
        text = url.strip()
        for kind in ("udpin", "udpout"):
            for prefix in (f"{kind}://", f"{kind}:"):
                if text.startswith(prefix):
                    host, sep, port = text[len(prefix):].rpartition(":")
                    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
                        raise LinkError(f"bad {kind} URL {url!r}: expected {kind}:HOST:PORT")
                    return cls(kind, host or default_host, int(port))
        if text.startswith("/dev/") or text.upper().startswith("COM"):
            device, sep, baud = text.rpartition(":")
            if sep and baud.isdigit():
                return cls("serial", device, int(baud))
            return cls("serial", text, 57600)
        raise LinkError(f"bad link URL {url!r}: expected udpin:HOST:PORT, udpout:HOST:PORT or DEVICE:BAUD")


class Tlog:
    """The raw MAVLink stream as a telemetry log (.tlog), for MAVLink tools (pymavlink's mavlogdump, MAVExplorer,
    QGroundControl): each frame, in or out, preceded by its wall-clock time in microseconds since the Unix
    epoch as a big-endian uint64. Use ``link.recorder = tlog.write``."""

    _stamp = struct.Struct(">Q")

    def __init__(self, path: str | Path) -> None:
        self._file = open(path, "wb")

    def write(self, frame: bytes) -> None:
        self._file.write(self._stamp.pack(time.time_ns() // 1000) + frame)

    def close(self) -> None:
        self._file.close()


@dataclass
class LinkStats:
    """Counters: messages received and sent, datagrams received, frames dropped as unparsable, messages lost
    by a lagging ``messages()`` reader, subscriber exceptions (each also goes to the loop's exception handler)."""

    rx: int = 0
    tx: int = 0
    datagrams: int = 0
    drops: int = 0
    queue_overflows: int = 0
    callback_errors: int = 0


Callback = Callable[[mavlink.MAVLink_message], None]


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, link: "Link") -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.link.peer is None or self.link.endpoint.kind == "udpin":
            self.link.peer = addr
        self.link.feed(data)

    def error_received(self, exc: Exception) -> None:
        self.link.stats.drops += 1  # e.g. ICMP port unreachable while the peer is not up yet


@dataclass
class _Serial:
    """pymavlink's mavserial on two threads: reads hand bytes to the loop, writes come from a queue."""

    port: Any
    outgoing: "queue.Queue[bytes | None]" = field(default_factory=queue.Queue)
    running: bool = True

    def start(self, loop: asyncio.AbstractEventLoop, feed: Callable[[bytes], None]) -> None:
        serial = self.port.port  # pyserial's Serial under mavserial

        def read() -> None:  # block for one byte (at most the port's timeout), then take what is waiting
            try:
                while self.running:
                    first = serial.read(1)
                    if first:
                        loop.call_soon_threadsafe(feed, bytes(first + serial.read(serial.in_waiting)))
            except Exception:  # the port was closed under the reader, or the device went away
                self.running = False

        def write() -> None:
            while (data := self.outgoing.get()) is not None:
                self.port.write(data)

        threading.Thread(target=read, name="mavlink-serial-read", daemon=True).start()
        threading.Thread(target=write, name="mavlink-serial-write", daemon=True).start()

    def close(self) -> None:
        self.running = False
        self.outgoing.put(None)
        self.port.close()


class Link:
    """A MAVLink 2 connection on asyncio, in the spirit of MAVSDK's small API.

    ``link = await Link.open("udpin:0.0.0.0:14540", system_id=1, component_id=191)``;
    ``link.send(msg)``; ``async for msg in link.messages(): ...`` or ``link.subscribe(callback)``;
    ``await link.command_long(1, 1, MAV_CMD_COMPONENT_ARM_DISARM, 1)``; ``link.close()``.
    """

    def __init__(self, endpoint: Endpoint, system_id: int, component_id: int) -> None:
        self.endpoint = endpoint
        self.codec = Codec(system_id, component_id)
        self.stats = LinkStats()
        self.peer: tuple[str, int] | None = None
        self.local: tuple[str, int] | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._serial: _Serial | None = None
        self._callbacks: list[Callback] = []
        self.recorder: Callable[[bytes], None] | None = None  # every frame in and out, e.g. Tlog.write
        self._closed = False

    @property
    def system_id(self) -> int:
        return self.codec.srcSystem

    @property
    def component_id(self) -> int:
        return self.codec.srcComponent

    @classmethod
    async def open(cls, url: str, system_id: int = 1, component_id: int = 191) -> "Link":
        """Open the endpoint of the URL (udpin binds HOST:PORT; udpout sends to it from a free port)."""
        endpoint = Endpoint.parse(url)
        link = cls(endpoint, system_id, component_id)
        loop = asyncio.get_running_loop()
        if endpoint.kind == "serial":
            link._serial = await loop.run_in_executor(None, _open_serial, endpoint)
            link._serial.start(loop, link.feed)
            return link
        try:
            if endpoint.kind == "udpin":
                transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(link),
                                                                   local_addr=(endpoint.host, endpoint.port))
            else:
                link.peer = (endpoint.host, endpoint.port)
                transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(link),
                                                                   remote_addr=link.peer)
        except OSError as exc:
            raise LinkError(f"cannot open {url}: {exc.strerror or exc}") from None
        link._transport = transport
        link.local = transport.get_extra_info("sockname")[:2]
        return link

    # ---- receiving -------------------------------------------------------------------------------------------
    def feed(self, data: bytes) -> None:
        """Parse one datagram (or serial chunk); every message is handed to the subscribers."""
        self.stats.datagrams += 1
        try:
            messages = self.codec.parse_buffer(data) or []
        except Exception:  # a bad frame aborts the rest of this datagram; the link goes on
            self.stats.drops += 1
            self.codec.buf, self.codec.buf_index = bytearray(), 0
            return
        for msg in messages:
            if msg.get_type() == "BAD_DATA":
                self.stats.drops += 1
                continue
            self.stats.rx += 1
            if self.recorder is not None:
                self.recorder(bytes(msg.get_msgbuf()))
            for callback in list(self._callbacks):
                try:
                    callback(msg)
                except Exception as exc:  # one subscriber's bug must not starve the others of telemetry
                    self.stats.callback_errors += 1
                    asyncio.get_running_loop().call_exception_handler(
                        {"message": f"subscriber {callback!r} failed on {msg.get_type()}", "exception": exc})
        if self.endpoint.kind != "serial" and self.codec.buf_len() > 0:
            self.stats.drops += 1  # a truncated frame at the end of a datagram
            self.codec.buf, self.codec.buf_index = bytearray(), 0

    def subscribe(self, callback: Callback) -> Callable[[], None]:
        """Call callback(msg) for every message received (on the loop); returns the unsubscribe function."""
        self._callbacks.append(callback)
        return lambda: self._callbacks.remove(callback) if callback in self._callbacks else None

    async def messages(self, maxsize: int = 4096) -> AsyncIterator[mavlink.MAVLink_message]:
        """Every message received from now on; the oldest are dropped (and counted) if the reader lags."""
        inbox: asyncio.Queue[mavlink.MAVLink_message] = asyncio.Queue(maxsize)

        def put(msg: mavlink.MAVLink_message) -> None:
            if inbox.full():
                inbox.get_nowait()
                self.stats.queue_overflows += 1
            inbox.put_nowait(msg)

        unsubscribe = self.subscribe(put)
        try:
            while True:
                yield await inbox.get()
        finally:
            unsubscribe()

    async def wait_for(self, predicate: Callable[[mavlink.MAVLink_message], bool],
                       timeout_s: float) -> mavlink.MAVLink_message:
        """The first message from now on for which predicate holds; TimeoutError after timeout_s."""
        future: asyncio.Future[mavlink.MAVLink_message] = asyncio.get_running_loop().create_future()

        def check(msg: mavlink.MAVLink_message) -> None:
            if not future.done() and predicate(msg):
                future.set_result(msg)

        unsubscribe = self.subscribe(check)
        try:
            return await asyncio.wait_for(future, timeout_s)
        finally:
            unsubscribe()

    # ---- sending ---------------------------------------------------------------------------------------------
    def send(self, msg: mavlink.MAVLink_message) -> None:
        """Pack and send one message (udpin: to the peer learned from its first packet; before it, dropped)."""
        if self._closed:
            raise LinkError("the link is closed")
        data = self.codec.frame(msg)
        if self.recorder is not None:
            self.recorder(data)
        if self._serial is not None:
            self._serial.outgoing.put(data)
        elif self._transport is not None and self.peer is not None:
            if self.endpoint.kind == "udpout":
                self._transport.sendto(data)
            else:
                self._transport.sendto(data, self.peer)
        else:
            return
        self.stats.tx += 1

    async def command_long(self, target_system: int, target_component: int, command: int, *params: float,
                           timeout_s: float = 0.5, retries: int = 3) -> CommandAck:
        """Send COMMAND_LONG and wait for the COMMAND_ACK of that command from that target, retrying.

        MAV_RESULT_IN_PROGRESS extends the wait without a resend. Raises CommandTimeout after all retries.
        """
        values = [float(p) for p in params] + [0.0] * (7 - len(params))
        if len(values) != 7:
            raise LinkError("COMMAND_LONG takes at most 7 parameters")

        def matches(msg: mavlink.MAVLink_message) -> bool:
            return (msg.get_type() == "COMMAND_ACK" and msg.command == command
                    and msg.get_srcSystem() == target_system
                    and (target_component == 0 or msg.get_srcComponent() == target_component)
                    and msg.target_system in (0, self.system_id)
                    and msg.target_component in (0, self.component_id))

        acks: asyncio.Queue[mavlink.MAVLink_message] = asyncio.Queue()
        unsubscribe = self.subscribe(lambda msg: acks.put_nowait(msg) if matches(msg) else None)
        loop = asyncio.get_running_loop()
        try:
            for attempt in range(retries + 1):
                self.send(mavlink.MAVLink_command_long_message(target_system, target_component, command,
                                                               min(attempt, 255), *values))
                deadline = loop.time() + timeout_s
                while (remaining := deadline - loop.time()) > 0:
                    try:
                        ack = await asyncio.wait_for(acks.get(), remaining)
                    except TimeoutError:
                        break
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = loop.time() + timeout_s
                        continue
                    event = Decoder().decode(ack)
                    assert isinstance(event, CommandAck)
                    return event
        finally:
            unsubscribe()
        raise CommandTimeout(f"no COMMAND_ACK for command {command} from {target_system}/{target_component} "
                             f"after {retries + 1} attempts")

    def close(self) -> None:
        """Close the socket (or serial device); further sends raise LinkError."""
        if self._closed:
            return
        self._closed = True
        if self._transport is not None:
            self._transport.close()
        if self._serial is not None:
            self._serial.close()

    async def __aenter__(self) -> "Link":
        return self

    async def __aexit__(self, *exc: object) -> None:
        self.close()


def _open_serial(endpoint: Endpoint) -> _Serial:
    from pymavlink import mavutil

    try:
        port = mavutil.mavserial(endpoint.host, baud=endpoint.port, autoreconnect=False)
    except Exception as exc:  # pyserial raises its own SerialException
        raise LinkError(f"cannot open serial {endpoint.host}: {exc}") from None
    port.port.timeout = 0.1  # the reader thread blocks at most this long, so close() is prompt
    return _Serial(port)
