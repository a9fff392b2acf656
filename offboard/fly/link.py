"""MAVLink 2 on asyncio: the offboard app's link (UDP, TCP or serial) and the raw stream's telemetry log.

Transport: the kernel's :class:`~offboard.kernel.mavlink.endpoint.Port` hands each datagram (or each read of a
TCP stream) to the kernel's parser; a datagram may carry several messages, a bad one is counted as a drop and
the rest of the datagram is still read; a stream's read may end inside a frame, which is kept for the next read.
``udpin:HOST:PORT`` (or ``udp:``) binds and learns the peer from its packets: it is locked to the address of
the first datagram that held a valid message (signed, with signing on), and datagrams from any other address
are then dropped and counted (``strangers``); everything, commands included, goes to that peer only, and
nothing is sent before it. ``udpout:HOST:PORT`` sends first, from a free local port, on a connected socket
(the system drops datagrams from other addresses). ``tcp:HOST:PORT`` connects; ``tcpin:HOST:PORT`` listens and
is locked to the first connection that sent a valid message (the others are closed, later ones refused and
counted as ``strangers``). With :meth:`Link.enable_signing` every frame sent is MAVLink 2 signed and every frame
received without a valid signature is dropped and counted (``unauthenticated``).
A serial device (``/dev/ttyACM0:921600``) is read and written by two small threads through pymavlink's
``mavserial`` (pyserial), handing bytes to the same stream parser on the loop.

Lockstep (``Link.spin_s`` > 0, set by ``fly --sitl --lockstep``): after each send on UDP the link waits for the
peer's answer by receiving without blocking in a tight loop for at most ``spin_s`` (see
:meth:`offboard.kernel.mavlink.endpoint.Port.spin`), run as a loop callback so that the loop's other work goes on
between steps; past the bound the event loop's wait takes over. ``spin_s`` 0 (the default, real time): never.
"""

from __future__ import annotations

import asyncio
import queue
import struct
import threading
import time
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink

from offboard.kernel.mavlink.codec import FAST_TYPES, Codec, Fields, LinkError, parse_rest, scan_fast
from offboard.kernel.mavlink.endpoint import Endpoint, Port
from offboard.kernel.mavlink.telemetry import CommandAck, Decoder


class CommandTimeout(LinkError):
    """No COMMAND_ACK for a command after every retry."""


def heartbeat_onboard() -> mavlink.MAVLink_heartbeat_message:
    """A companion computer's HEARTBEAT: MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                             0, 0, mavlink.MAV_STATE_ACTIVE, 3)


class Recorder(Protocol):
    """Where a link copies every frame it receives and sends (:class:`Tlog`)."""

    def write(self, frame: bytes) -> None: ...

    def write_frames(self, data: bytes, spans: Sequence[tuple[int, int]]) -> None: ...


class Tlog:
    """The raw MAVLink stream as a telemetry log (.tlog), for MAVLink tools (pymavlink's mavlogdump, MAVExplorer,
    QGroundControl): each frame, in or out, preceded by its wall-clock time in microseconds since the Unix
    epoch as a big-endian uint64. Use ``link.recorder = tlog``.

    Fails soft: a write the system refuses (a full disk) closes the file where it is (every whole frame before
    it stays readable), keeps the reason in ``error`` and tells ``on_error(reason)`` once; the link, which calls
    ``write`` before each send, is never stopped by it."""

    _stamp = struct.Struct(">Q")

    def __init__(self, path: str | Path, on_error: Callable[[str], None] | None = None) -> None:
        self._file: Any = open(path, "wb")
        self.error: str | None = None
        self.on_error = on_error
        self.bytes = 0

    def write(self, frame: bytes) -> None:
        """One frame, stamped now."""
        self._put(self._stamp.pack(time.time_ns() // 1000) + frame)

    def write_frames(self, data: bytes, spans: Sequence[tuple[int, int]]) -> None:
        """The whole frames data[begin:end] of one datagram, each under the same stamp (they came together), in
        one write."""
        if self._file is None:
            return
        stamp, view = self._stamp.pack(time.time_ns() // 1000), memoryview(data)
        parts: list[bytes | memoryview] = []
        for begin, end in spans:
            parts += (stamp, view[begin:end])
        self._put(b"".join(parts))

    def _put(self, record: bytes) -> None:
        if self._file is None:
            return
        try:
            self._file.write(record)
        except OSError as exc:
            self._fail(exc)
            return
        self.bytes += len(record)

    def _fail(self, exc: OSError) -> None:
        file, self._file = self._file, None
        self.error = f"{exc.strerror or exc} (after {self.bytes} bytes)"
        try:
            file.close()  # flushes what the buffer still holds, if the disk takes it
        except OSError:
            pass
        if self.on_error is not None:
            self.on_error(self.error)

    def close(self) -> None:
        if self._file is None:
            return
        try:
            self._file.close()
        except OSError as exc:
            self._file = None
            self.error = f"{exc.strerror or exc} (on close, after {self.bytes} bytes)"
            if self.on_error is not None:
                self.on_error(self.error)
        self._file = None


@dataclass
class LinkStats:
    """Counters: messages received and sent, datagrams (or stream reads) received, frames dropped as
    unparsable, messages lost by a lagging ``messages()`` reader, subscriber exceptions (each also goes to the
    loop's exception handler), datagrams (or TCP connections and reads) dropped for coming from another peer,
    frames dropped for their signature."""

    rx: int = 0
    tx: int = 0
    datagrams: int = 0
    drops: int = 0
    queue_overflows: int = 0
    callback_errors: int = 0
    strangers: int = 0
    unauthenticated: int = 0


Callback = Callable[[mavlink.MAVLink_message], None]
# A fast type's payload values (wire order, arrays flattened), its sender's system and component.
FieldsCallback = Callable[[tuple[Any, ...], int, int], None]


@dataclass
class _Serial:
    """pymavlink's mavserial on two threads: reads hand bytes to the loop, writes come from a queue."""

    port: Any
    outgoing: "queue.Queue[bytes | None]" = field(default_factory=queue.Queue)
    running: bool = True

    def start(self, loop: asyncio.AbstractEventLoop, feed: Callable[[bytes], object]) -> None:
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
        self._port: Port | None = None
        self._memory_peer: tuple[str, int] | None = None
        self._transport: Any = None  # Link.over's transport, or the UDP socket's (for tests that write raw bytes)
        self._key: bytes | None = None
        self._serial: _Serial | None = None
        self._callbacks: list[tuple[Callback, Mapping[int, FieldsCallback] | None]] = []
        self._held: dict[tuple[int, int, int], mavlink.MAVLink_message] | None = None  # see hold()
        self.recorder: Recorder | None = None  # every frame in and out, e.g. a Tlog
        self.spin_s = 0.0  # lockstep: after a send, spin this long at most for the answer (see the module docstring)
        self._spinning: asyncio.Handle | None = None
        self._closed = False

    @property
    def system_id(self) -> int:
        return self.codec.srcSystem

    @property
    def peer(self) -> tuple[str, int] | None:
        """The peer's address: udpout's and tcp's from the start, udpin's and tcpin's once locked."""
        return self._port.peer if self._port is not None else self._memory_peer

    @property
    def local(self) -> tuple[str, int] | None:
        """The address bound (a port of 0 in the URL picks a free one)."""
        return self._port.local if self._port is not None else None

    def enable_signing(self, secret_key: bytes) -> None:
        """MAVLink 2 signing: sign every frame sent, drop (and count) every frame received without a valid
        signature."""
        self._key = bytes(secret_key)
        self.codec.enable_signing(secret_key)
        if self._port is not None:
            for connection in self._port._pending:
                connection.parser.enable_signing(secret_key)

    def _stream_parser(self) -> Codec:
        """The parser of one more tcpin connection: this link's ids, and its key."""
        parser = Codec(self.system_id, self.component_id)
        if self._key is not None:
            parser.enable_signing(self._key)
        return parser

    @property
    def component_id(self) -> int:
        return self.codec.srcComponent

    @classmethod
    def over(cls, transport: Any, system_id: int = 1, component_id: int = 191) -> "Link":
        """A link over any datagram transport (``sendto(data, addr)``, ``close()``), such as an in-memory one in
        tests; received datagrams are handed to :meth:`feed`."""
        link = cls(Endpoint("udpin", "memory", 0), system_id, component_id)
        link._transport, link._memory_peer = transport, ("memory", 0)
        return link

    @classmethod
    async def open(cls, url: str, system_id: int = 1, component_id: int = 191) -> "Link":
        """Open the endpoint of the URL (udpin binds HOST:PORT; udpout sends to it from a free port; tcp
        connects to it; tcpin listens on it). LinkError (exit 2) for a bad URL or a refusal."""
        endpoint = Endpoint.parse(url)
        link = cls(endpoint, system_id, component_id)
        loop = asyncio.get_running_loop()
        if endpoint.kind == "serial":
            link._serial = await loop.run_in_executor(None, _open_serial, endpoint)
            link._serial.start(loop, link.feed)
            return link
        port = Port(endpoint, lambda data, parser: link.feed(data, parser) > 0, link.codec, link.stats,
                    new_parser=link._stream_parser)
        await port.open()
        link._port, link._transport = port, port.datagrams
        return link

    # ---- receiving -------------------------------------------------------------------------------------------
    def feed(self, data: bytes, parser: Codec | None = None) -> int:
        """Parse one datagram (or one read of a stream) with parser (default: this link's codec); every message is
        handed to the subscribers, in order. Returns how many.

        A datagram that is all fast frames (:func:`offboard.kernel.mavlink.codec.scan_fast`: every lockstep step's
        telemetry) is checked whole first, then decoded frame by frame as it is handed out: a subscriber that
        takes a type's values gets them straight from struct, and a message object is built only for the others
        (so what the app answers a sample with leaves before the frames after it are decoded)."""
        self.stats.datagrams += 1
        codec = parser or self.codec
        scanned, start = scan_fast(codec, data)
        if scanned and start == len(data):
            signed = codec.signing.secret_key is not None
            if self.recorder is not None:
                self.recorder.write_frames(data, [(begin, end) for _, begin, end, _, _ in scanned])
            callbacks = list(self._callbacks)  # handlers run synchronously: none subscribes within a datagram
            for fast, begin, end, mlen, incompat in scanned:
                self.stats.rx += 1
                built: mavlink.MAVLink_message | None = None
                for callback, fields in callbacks:
                    try:
                        handler = fields.get(fast.msg_id) if fields is not None else None
                        if handler is not None:
                            handler(fast.values(data, begin, mlen), data[begin + 5], data[begin + 6])
                            continue
                        if built is None:
                            built = fast.decode(bytearray(data[begin:end]), mlen, incompat, signed)
                        callback(built)
                    except Exception as exc:  # one subscriber's bug must not starve the others of telemetry
                        self._failed(callback, fast.cls.msgname, exc)
            return len(scanned)
        quick = [fast.decode(bytearray(data[begin:end]), mlen, incompat, codec.signing.secret_key is not None)
                 for fast, begin, end, mlen, incompat in scanned]
        parsed = parse_rest(codec, data, quick, start, stream=self.endpoint.stream)
        self.stats.drops += parsed.drops
        self.stats.unauthenticated += parsed.unauthenticated
        for msg in parsed.messages:
            self.stats.rx += 1
            if self.recorder is not None:
                self.recorder.write(bytes(msg.get_msgbuf()))
            for callback, fields in list(self._callbacks):
                self._hand(callback, fields, msg)
        return len(parsed.messages)

    def _hand(self, callback: Callback, fields: Mapping[int, FieldsCallback] | None,
              msg: mavlink.MAVLink_message) -> None:
        """One message to one subscriber: a fast type's values to its handler, or the message."""
        try:
            handler = fields.get(msg.get_msgId()) if fields is not None else None
            if handler is not None:
                handler(FAST_TYPES[msg.get_msgId()].fields_of(msg), msg.get_srcSystem(), msg.get_srcComponent())
            else:
                callback(msg)
        except Exception as exc:  # one subscriber's bug must not starve the others of telemetry
            self._failed(callback, msg.get_type(), exc)

    def _failed(self, callback: Callback, kind: str, exc: Exception) -> None:
        self.stats.callback_errors += 1
        asyncio.get_running_loop().call_exception_handler(
            {"message": f"subscriber {callback!r} failed on {kind}", "exception": exc})

    def subscribe(self, callback: Callback, fields: Mapping[int, FieldsCallback] | None = None) -> Callable[[], None]:
        """Call callback(msg) for every message received (on the loop); returns the unsubscribe function.

        ``fields``: for these fast types (message id -> handler, :data:`offboard.kernel.mavlink.codec.FAST_TYPES`)
        handler(values, src_system, src_component) instead, with the payload's values in wire order
        (:meth:`offboard.kernel.mavlink.codec.FastType.values`), whichever path decoded the frame."""
        if fields is not None and not set(fields) <= set(FAST_TYPES):
            raise LinkError(f"only fast types are handed out as values, not {sorted(set(fields) - set(FAST_TYPES))}")
        entry = (callback, fields)
        held, self._held = self._held, None
        if held is not None:
            self._callbacks.remove((self._keep, None))
            for msg in held.values():
                self._hand(callback, fields, msg)
        self._callbacks.append(entry)
        return lambda: self._callbacks.remove(entry) if entry in self._callbacks else None

    def hold(self) -> None:
        """Keep the newest message of each kind (type and sender) received from now on until the next
        :meth:`subscribe`, which is handed them first, oldest first. ``fly --sitl`` opens its link before the
        bridge starts and subscribes once the bridge is bound: the bridge's first HEARTBEAT (it sends one a second)
        may come in between, and would otherwise be lost, and the flight would wait a second for the next."""
        if self._held is None:
            self._held = {}
            self._callbacks.append((self._keep, None))

    def _keep(self, msg: mavlink.MAVLink_message) -> None:
        assert self._held is not None, "held"
        key = (msg.get_msgId(), msg.get_srcSystem(), msg.get_srcComponent())
        self._held.pop(key, None)  # the newest of its kind, in the order the newest came
        self._held[key] = msg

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
    def send(self, msg: mavlink.MAVLink_message | Fields) -> None:
        """Pack and send one message, or a fast type's :class:`~offboard.kernel.mavlink.codec.Fields` (the same
        bytes; udpin, tcpin: to the peer learned from its first packet; before it, dropped)."""
        if self._closed:
            raise LinkError("the link is closed")
        data = self.codec.frame(msg)
        if self.recorder is not None:
            self.recorder.write(data)
        if self._serial is not None:
            self._serial.outgoing.put(data)
        elif self._port is not None:
            if not self._port.write(data):
                return
            if self.spin_s > 0 and self._spinning is None:
                self._spinning = asyncio.get_running_loop().call_soon(self._spin)
        elif self._transport is not None and self._memory_peer is not None:
            self._transport.sendto(data, self._memory_peer)
        else:
            return
        self.stats.tx += 1

    def _spin(self) -> None:
        """Wait for the answer to what was sent by spinning on the port until something more is sent (the answer
        was handled) or spin_s has passed."""
        self._spinning = None
        if self._port is None or self._closed:
            return
        sent = self.stats.tx
        self._port.spin(lambda: self.stats.tx != sent or self._closed, self.spin_s)

    async def command_long(self, target_system: int, target_component: int, command: int, *params: float,
                           timeout_s: float = 0.5, retries: int = 5) -> CommandAck:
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
        if self._spinning is not None:
            self._spinning.cancel()
            self._spinning = None
        if self._port is not None:
            self._port.close()
        elif self._transport is not None:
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
