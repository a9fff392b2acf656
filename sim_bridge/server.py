"""The bridge's endpoints (UDP or TCP) and its clocks: real time, or lockstep with the offboard app.

Addressing (as PX4's SITL): ``--listen udpin:HOST:PORT`` (or ``udp:``) binds and waits for the peer's first
packet, and is then locked to the address of the first datagram that held a valid message (signed, with
signing on): datagrams from any other address are dropped and counted (``strangers``), and everything, the
answers to commands included, goes to that peer only. ``--connect udpout:HOST:PORT`` sends first, from a free
local port, to a peer that listens (MAVSDK ``udpin://``, MAVProxy ``--master=udpin:``, the app on 14540); its
socket is connected, so the system drops datagrams from other addresses. ``--listen tcpin:HOST:PORT`` accepts
TCP connections and is locked to the first that sent a valid message (the others closed, later ones refused
and counted as ``strangers``); ``--connect tcp:HOST:PORT`` connects to a peer that listens. TCP is a byte
stream: each connection's reads feed a stream parser (a frame may be split across reads). Loopback by default.

A ground station (``gcs``, e.g. ``--gcs udpin:127.0.0.1:14550``; any of the URL forms above), as PX4's SITL
serves QGroundControl on 14550 beside the offboard API on 14540: it gets every step's telemetry (heartbeats
included), the status texts, and the answers to what it sent (acknowledgements, requested messages: to it
alone; nothing it causes is sent to the API peer). What it sends is handled as the API peer's is (the same
system-id filter and signing, so a trusted ground station can switch to HOLD or disarm), but it never steps the
lockstep clock unless it sends the answering setpoint itself (a ground station does not), and faults are not
injected on it. It is locked to its first peer as the API endpoint is, and counted apart (``gcs`` in the
summary).

Security (``[security]``): with ``security.signing_key_file`` every frame sent is MAVLink 2 signed, and frames
received without a valid signature (unsigned, another key, replayed) are dropped and counted
(``unauthenticated``); commands and setpoints are obeyed only from ``link.system_id`` and
``security.command_system_ids`` (``untrusted_commands``). Once bound, one JSON line goes to stdout for a parent process:
``{"sitl": "ready", "local": "127.0.0.1:PORT", "remote": "HOST:PORT" | null, "lockstep": bool, ...}``,
and when the bridge ends a ``{"sitl": "done", ...}`` line with the run's figures.

Each step's frames (telemetry of the vehicle and of the load) leave in one datagram (split at 1400 bytes; on
TCP, one write of the same bytes).

Clocks. One step is 1/``autopilot.telemetry_hz`` (rounded to a whole microsecond).
* Real time: steps are paced by the wall clock (absolute deadlines; after a stall of more than 0.25 s the
  schedule restarts instead of catching up).
* Lockstep: while the vehicle flies in OFFBOARD, after sending a step's telemetry stamped T (time_boot_ms of
  LOCAL_POSITION_NED and ATTITUDE_QUATERNION; ODOMETRY's time_usec // 1000) the bridge waits for a setpoint
  whose time_boot_ms is >= T (the app echoes the stamp of the telemetry it answers), then steps at once. A
  setpoint with an older stamp is applied but does not release the step. Only steps whose telemetry is a
  whole state sample (a vehicle state message and the load's ODOMETRY; with one body's stream switched off,
  the other's) wait: if the peer lowers the rates (SET_MESSAGE_INTERVAL), the steps between its samples run
  without waiting, still as fast as possible. A datagram lost either way must not stall the flight: while no
  answering setpoint has come, the step's telemetry is sent again every ``RESEND_PERIODS`` steps' worth of
  wall time (at least ``RESEND_MIN_S``; re-signed, so a signing receiver does not take it for a replay),
  which the app answers with the setpoint it sent for that stamp; and the acknowledgement that started the
  flight leads the telemetry of its first ``START_ACK_REPEATS`` steps again, so that a peer whose
  acknowledgement was lost still starts on the sample of t = 0. With no such setpoint for
  ``autopilot.lockstep_timeout_s`` of wall time the bridge runs on by itself in real time (so a dead peer
  meets the offboard-loss failsafe), and goes back to lockstep at the next valid setpoint. Before the flight
  starts (physics frozen at the initial state), a step waits for the answer to the last one once the peer has
  answered the one before (its setpoint stream before arming), but never beyond the wall clock's period: a peer
  that streams sets the pace, one that does not (or does not echo the stamps) sees real time. After the flight
  leaves OFFBOARD (hold, land) the clock is real time. A run is then deterministic: the same mission and the
  same answers give the same states.
  Waiting for the answer (UDP): the bridge first spins, receiving without blocking in a tight loop, for at most
  ``SLUNGLOAD_LOCKSTEP_SPIN_S`` (default 2 ms, 0: off; :meth:`offboard.kernel.mavlink.endpoint.Port.spin`), which
  saves the selector's wake-up on every step, and only then sleeps in the event loop as above; each step still
  yields to the loop once, so the ground station, the fault injector's timers and the signals are served. Real
  time never spins.

Fault injection (``[faults]``), on datagrams in both directions, each direction with its own generator from
``faults.seed``: loss, duplication, reordering (a datagram held back behind the next one, or for at most
50 ms), fixed delay and uniform jitter (wall-clock). Sensor noise (``plant.position_noise_m``,
``plant.velocity_noise_m_s``, seeded by ``plant.noise_seed``) is added by the autopilot to what it reports.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from offboard.kernel.errors import BadInput
from offboard.kernel.mavlink.codec import Codec, LinkError, parse_datagram, parse_rest, scan_fast
from offboard.kernel.mavlink.endpoint import Endpoint, Port, spin_bound_s
from offboard.kernel.mavlink.signing import key_of
from offboard.kernel.mission import Faults, Mission
from sim_bridge import scenario

MAX_DATAGRAM = 1400
REORDER_HOLD_S = 0.05
PARENT_CHECK_S = 1.0
STALL_RESET_S = 0.25
RESEND_PERIODS = 2       # lockstep: telemetry sent again after this many steps' worth of wall time unanswered
RESEND_MIN_S = 0.005
# The COMMAND_ACK that started the flight leads the telemetry of the flight's first steps again, so that a peer
# whose acknowledgement was lost still starts its law on the sample of t = 0 (duplicate acks are harmless).
START_ACK_REPEATS = 25
COMMAND_ACK_ID = 77      # MAVLINK_MSG_ID_COMMAND_ACK
STATUSTEXT_ID = 253      # MAVLINK_MSG_ID_STATUSTEXT


def _msg_id(frame: bytes) -> int:
    """The message id of a MAVLink 2 frame (-1 for anything else)."""
    return frame[7] | frame[8] << 8 | frame[9] << 16 if len(frame) >= 10 and frame[0] == 0xFD else -1

Ready = Callable[["Bridge"], None]  # called once the bridge's endpoints are open


class BridgeError(BadInput):
    """The bridge cannot start as asked (bad URL, port in use)."""


class FaultInjector:
    """Loss, duplication, reordering, delay and jitter of datagrams on their way to ``deliver``."""

    def __init__(self, faults: Faults, rng: np.random.Generator, loop: asyncio.AbstractEventLoop,
                 deliver: Callable[[bytes], object]) -> None:
        self.faults, self.rng, self.loop, self.deliver = faults, rng, loop, deliver
        self.active = any((faults.loss_probability, faults.delay_s, faults.jitter_s,
                           faults.duplicate_probability, faults.reorder_probability))
        self._held: bytes | None = None
        self._flush: asyncio.TimerHandle | None = None
        self.dropped = self.duplicated = self.reordered = 0

    def __call__(self, data: bytes) -> None:
        if not self.active:
            self.deliver(data)
            return
        f, rng = self.faults, self.rng
        if rng.random() < f.loss_probability:
            self.dropped += 1
            return
        copies = 2 if rng.random() < f.duplicate_probability else 1
        self.duplicated += copies - 1
        if self._held is None and rng.random() < f.reorder_probability:
            self.reordered += 1
            self._held = data
            self._flush = self.loop.call_later(REORDER_HOLD_S, self._release)
            return
        delay = f.delay_s + (rng.uniform(0.0, f.jitter_s) if f.jitter_s > 0 else 0.0)
        for _ in range(copies):
            self._later(delay, data)
        self._release(delay)

    def _release(self, delay: float = 0.0) -> None:
        if self._held is not None:
            held, self._held = self._held, None
            if self._flush is not None:
                self._flush.cancel()
            self._later(delay, held)

    def _later(self, delay: float, data: bytes) -> None:
        if delay > 0:
            self.loop.call_later(delay, self.deliver, data)
        else:
            self.deliver(data)


@dataclass
class BridgeStats:
    """Counters: messages received, datagrams sent, frames dropped as unparsable, lockstep waits that ran out,
    steps before the flight that the peer's answer released (lockstep before arming), telemetry re-sent in
    lockstep, datagrams from addresses other than the peer's, frames without a valid signature (with signing
    on)."""

    rx: int = 0
    tx_datagrams: int = 0
    drops: int = 0
    lockstep_timeouts: int = 0
    preflight_answered: int = 0
    resends: int = 0
    strangers: int = 0
    unauthenticated: int = 0


class Bridge:
    """The emulated vehicle on a UDP or TCP endpoint (and optionally a ground station's), stepping on its clock
    until stopped or ``duration_s`` of flight."""

    def __init__(self, mission: Mission, listen: str | None, connect: str | None, lockstep: bool,
                 gcs: str | None = None) -> None:
        if (listen is None) == (connect is None):
            raise BridgeError("give exactly one of listen (udpin:HOST:PORT) and connect (udpout:HOST:PORT)")
        self.endpoint = _network_endpoint(listen or connect or "", "--listen" if listen else "--connect")
        if self.endpoint.listens != (listen is not None):
            raise BridgeError("--listen takes udpin:, udp: or tcpin:HOST:PORT" if listen is not None
                              else "--connect takes udpout: or tcp:HOST:PORT")
        gcs_endpoint = _network_endpoint(gcs, "--gcs") if gcs is not None else None
        self.mission = mission
        self.lockstep = lockstep
        try:
            self.spin_s = spin_bound_s() if lockstep else 0.0
        except LinkError as exc:
            raise BridgeError(str(exc)) from None
        self.autopilot = scenario.autopilot(mission)
        self.parser = Codec(255, 0)
        self._key = key_of(mission)
        ap = self.autopilot
        self._signers = {(c.srcSystem, c.srcComponent): c for c in (ap.vehicle_codec, ap.load_codec)}
        if self._key is not None:
            for codec in (self.parser, *self._signers.values()):
                codec.enable_signing(self._key)
        self._last_step: list[bytes] = []
        self._start_ack: list[bytes] = []
        self._start_ack_left = 0
        self.stats = BridgeStats()
        self.gcs_stats = BridgeStats()
        self.api = Port(self.endpoint, self._from_api, self.parser, self.stats,
                        new_parser=self._new_parser, vet=lambda data: self._valid(data, self.api))
        self.gcs = None if gcs_endpoint is None else Port(
            gcs_endpoint, lambda data, parser: self._parse(data, parser, self.gcs) > 0, self._new_parser(),
            self.gcs_stats, new_parser=self._new_parser, vet=lambda data: self._valid(data, self.gcs))
        self.local: tuple[str, int] | None = None
        self._answer: asyncio.Future[bool] | None = None
        self._answered: Callable[[], bool] = lambda: True  # what releases _answer
        self._free_running = False
        self._stop: asyncio.Event | None = None
        self.min_tension_n = float("inf")

    # ---- sockets ---------------------------------------------------------------------------------------------
    async def start(self) -> tuple[str, int]:
        loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        seeds = np.random.SeedSequence(self.mission.faults.seed).spawn(2)
        self._outgoing = FaultInjector(self.mission.faults, np.random.default_rng(seeds[0]), loop, self._sendto)
        self._incoming = FaultInjector(self.mission.faults, np.random.default_rng(seeds[1]), loop, self._parse)
        try:
            self.local = await self.api.open()
            if self.gcs is not None:
                await self.gcs.open()
        except LinkError as exc:
            self.close()
            raise BridgeError(f"cannot open the bridge's socket: {exc}") from None
        return self.local

    @property
    def peer(self) -> tuple[str, int] | None:
        """The API peer's address (known from the start with --connect, once locked with --listen)."""
        return self.api.peer

    def _from_api(self, data: bytes, parser: Codec) -> bool:
        """The API peer's bytes, through the fault injector to the parser of the peer (``api.parser``)."""
        self._incoming(data)
        return True

    def _new_parser(self) -> Codec:
        """A parser for one more peer's bytes (a TCP connection's stream): the bridge's ids and key."""
        parser = Codec(255, 0)
        if self._key is not None:
            parser.enable_signing(self._key)
        return parser

    def _sendto(self, data: bytes) -> None:
        if self.api.write(data):
            self.stats.tx_datagrams += 1

    def send(self, frames: list[bytes]) -> None:
        """Send frames to the API peer (through the fault injector), packed into as few datagrams as fit
        MAX_DATAGRAM."""
        for batch in _batches(frames):
            self._outgoing(batch)

    def _tell_gcs(self, frames: list[bytes]) -> None:
        """Frames to the ground station (no faults injected), packed as for the API peer."""
        if self.gcs is None:
            return
        for batch in _batches(frames):
            if self.gcs.write(batch):
                self.gcs_stats.tx_datagrams += 1

    def _answer_to(self, source: Port | None, frames: list[bytes]) -> None:
        """The frames a message caused, to the endpoint it came from (source None: the API peer); the status
        texts the API peer's messages caused go to the ground station too. Nothing the ground station causes
        goes to the API peer: its link (the fault injector's draws, the signing timestamps' order) stays as it
        would be without a ground station."""
        if source is not None:
            self._tell_gcs(frames)
            return
        self.send(frames)
        self._tell_gcs([f for f in frames if _msg_id(f) == STATUSTEXT_ID])

    def _valid(self, data: bytes, port: Port | None) -> bool:
        """Whether bytes from a would-be peer of port hold a message this bridge would take (signed, with signing
        on); asked before the lock (a datagram that fails is counted as a drop; a stream's bytes may end inside
        a frame, which is no fault)."""
        assert port is not None, "asked by an open port"
        stats = self.stats if port is self.api else self.gcs_stats
        parsed = parse_datagram(self._new_parser(), data, stream=True)
        stats.unauthenticated += parsed.unauthenticated
        if not parsed.messages and not port.endpoint.stream:
            stats.drops += 1
        return bool(parsed.messages)

    def _parse(self, data: bytes, parser: Codec | None = None, source: Port | None = None) -> int:
        """Handle the messages of a datagram (or stream read) from the API peer (source None) or the ground
        station; answers go back to where the message came from. Returns how many messages were taken.

        A datagram that is all fast frames (:func:`offboard.kernel.mavlink.codec.scan_fast`: every lockstep
        answer) is handled frame by frame (:meth:`sim_bridge.autopilot.Autopilot.handle_frame`: the setpoint
        straight from its payload's values); anything else as pymavlink and the fast decoder parse it
        (:func:`offboard.kernel.mavlink.codec.parse_datagram`): the same messages, counts and parser state."""
        port = source or self.api
        stats = self.stats if source is None else self.gcs_stats
        codec = parser or port.parser
        autopilot = self.autopilot
        scanned, start = scan_fast(codec, data)
        signed = codec.signing.secret_key is not None
        if scanned and start == len(data):
            for fast, begin, end, mlen, incompat in scanned:
                self._took(source, stats, autopilot.handle_frame, fast, data, begin, end, mlen, incompat, signed)
            taken = len(scanned)
        else:
            quick = [fast.decode(bytearray(data[begin:end]), mlen, incompat, signed)
                     for fast, begin, end, mlen, incompat in scanned]
            parsed = parse_rest(codec, data, quick, start, stream=port.endpoint.stream)
            stats.drops += parsed.drops
            stats.unauthenticated += parsed.unauthenticated
            for msg in parsed.messages:
                self._took(source, stats, autopilot.handle, msg)
            taken = len(parsed.messages)
        if self._answer is not None and not self._answer.done() and self._answered():
            self._answer.set_result(True)
        return taken

    def _took(self, source: Port | None, stats: BridgeStats, handle: Callable[..., list[bytes]], *message: Any) -> None:
        """One message received: handle(*message) by the autopilot, its answers sent, the lockstep's state kept."""
        autopilot = self.autopilot
        stats.rx += 1
        accepted, waiting = autopilot.accepted_setpoints, autopilot.t0_k is None
        frames = handle(*message)
        if frames:
            self._answer_to(source, frames)
        if autopilot.accepted_setpoints != accepted:
            self._free_running = False
        if waiting and autopilot.t0_k is not None:  # this command started the flight: t = 0 is next
            self._start_ack = [f for f in frames if _msg_id(f) == COMMAND_ACK_ID]
            self._start_ack_left = START_ACK_REPEATS

    # ---- clock -----------------------------------------------------------------------------------------------
    def step(self) -> None:
        """One step of the autopilot and plant, its frames sent (the first steps of the flight led by the
        acknowledgement that started it, again: see START_ACK_REPEATS)."""
        lead: list[bytes] = []
        if self._start_ack_left > 0:  # signed before the step's telemetry: a stream's timestamps only increase
            self._start_ack_left -= 1
            lead = [self._resign(f) for f in self._start_ack]
        tick = self.autopilot.tick()
        frames = lead + tick
        self._last_step = frames
        self.send(frames)
        self._tell_gcs(tick)  # the repeated acknowledgement is the app's; re-sent steps (resend) are too
        if self.autopilot.flying:
            self.min_tension_n = min(self.min_tension_n, self.autopilot.plant.tension_n)

    async def _wait_answer(self) -> bool:
        loop = asyncio.get_running_loop()
        answer: asyncio.Future[bool] = loop.create_future()
        self._answer, self._answered = answer, lambda: not self.autopilot.awaiting_setpoint()
        deadline = loop.time() + self.mission.autopilot.lockstep_timeout_s
        every = max(RESEND_PERIODS * self.autopilot.dt, RESEND_MIN_S)
        timers: list[asyncio.TimerHandle] = []

        def wake() -> None:  # nothing has answered this step's telemetry yet
            if answer.done():
                return
            remaining = deadline - loop.time()
            if remaining <= 1e-3:
                answer.set_result(False)
                return
            self.resend()
            timers.append(loop.call_later(min(every, remaining), wake))

        timers.append(loop.call_later(min(every, self.mission.autopilot.lockstep_timeout_s), wake))
        try:
            return await answer
        finally:
            timers[-1].cancel()
            self._answer = None

    async def _answer_before(self, deadline: float) -> bool:
        """Lockstep before the flight: the answer to this step's sample, waited for (spun for, then in the loop)
        until deadline at most, the wall-clock time of the next step; True if it came."""
        autopilot = self.autopilot
        loop = asyncio.get_running_loop()
        if self.api.spin(autopilot.answered, min(self.spin_s, max(0.0, deadline - loop.time()))):
            return True
        answer: asyncio.Future[bool] = loop.create_future()
        self._answer, self._answered = answer, autopilot.answered

        def late() -> None:
            if not answer.done():
                answer.set_result(False)

        timer = loop.call_at(deadline, late)
        try:
            return await answer
        finally:
            timer.cancel()
            self._answer = None

    def resend(self) -> None:
        """The latest step's frames again."""
        self.stats.resends += 1
        self.send([self._resign(f) for f in self._last_step])

    def _resign(self, frame: bytes) -> bytes:
        """A frame to send again, re-signed with signing on (a receiver takes a signed frame seen twice for a
        replay), by the codec of its sender, whose signing timestamps it continues."""
        signer = self._signers.get((frame[5], frame[6])) if self._key is not None and len(frame) > 6 else None
        return frame if signer is None else signer.resign(frame)

    async def run(self, duration_s: float | None = None) -> None:
        """Step until stop() or until the flight has lasted duration_s (simulated seconds from t = 0)."""
        assert self._stop is not None, "start() first"
        loop = asyncio.get_running_loop()
        autopilot = self.autopilot
        dt = autopilot.dt
        deadline = loop.time()
        while not self._stop.is_set():
            # before the flight, a peer that answered the last sample (its setpoint stream) sets the pace
            preflight_lockstep = self.lockstep and autopilot.t0_k is None and autopilot.answered()
            self.step()
            if duration_s is not None and autopilot.t0_k is not None and autopilot.time_s >= duration_s - 1e-9:
                break
            if self.lockstep and not self._free_running and autopilot.offboard_flight:
                if autopilot.awaiting_setpoint():
                    if self.api.spin(lambda: not autopilot.awaiting_setpoint(), self.spin_s):
                        await asyncio.sleep(0)  # answered while spinning: the loop's other work, once a step
                    elif not await self._wait_answer() and not self._stop.is_set():
                        self.stats.lockstep_timeouts += 1
                        self._free_running = True
                else:
                    await asyncio.sleep(0)  # a step without a whole state sample: no answer to wait for
                deadline = loop.time()
                continue
            deadline += dt
            if preflight_lockstep and await self._answer_before(deadline):
                self.stats.preflight_answered += 1
                deadline = loop.time()
                continue
            delay = deadline - loop.time()
            if delay < -STALL_RESET_S:
                deadline = loop.time()
            await asyncio.sleep(max(0.0, delay))

    def stop(self) -> None:
        if self._stop is not None:
            self._stop.set()
        if self._answer is not None and not self._answer.done():
            self._answer.set_result(False)

    def close(self) -> None:
        for port in filter(None, (self.api, self.gcs)):
            port.close()

    def summary(self) -> dict[str, object]:
        ap = self.autopilot
        return {"sitl": "done", "flight_time_s": round(ap.time_s, 9), "steps": ap.k, "armed": ap.armed,
                "mode": ap.mode_name, "failsafe": ap.failsafe, "rx": self.stats.rx,
                "tx_datagrams": self.stats.tx_datagrams, "drops": self.stats.drops,
                "lockstep_timeouts": self.stats.lockstep_timeouts,
                "preflight_answered": self.stats.preflight_answered, "resends": self.stats.resends,
                "strangers": self.stats.strangers, "unauthenticated": self.stats.unauthenticated,
                "untrusted_commands": ap.untrusted_commands, "signed": self._key is not None,
                "min_tension_n": None if self.min_tension_n == float("inf") else self.min_tension_n,
                "slack_s": ap.plant.slack_time_s, **self._gcs_summary()}

    def _gcs_summary(self) -> dict[str, object]:
        """The ground station's figures, when there is one."""
        if self.gcs is None:
            return {}
        g = self.gcs_stats
        return {"gcs": {"peer": None if self.gcs.peer is None else f"{self.gcs.peer[0]}:{self.gcs.peer[1]}",
                        "rx": g.rx, "tx_datagrams": g.tx_datagrams, "drops": g.drops, "strangers": g.strangers,
                        "unauthenticated": g.unauthenticated}}


def _network_endpoint(url: str, flag: str) -> Endpoint:
    """A bridge endpoint's URL (UDP or TCP; loopback when HOST is empty); BridgeError naming the flag."""
    try:
        endpoint = Endpoint.parse(url, default_host="127.0.0.1")
    except LinkError as exc:
        raise BridgeError(f"{flag}: {exc}") from None
    if endpoint.kind == "serial":
        raise BridgeError(f"{flag} {url}: the bridge serves UDP or TCP, not a serial device")
    return endpoint


def _batches(frames: list[bytes]) -> list[bytes]:
    """Frames joined into as few datagrams as fit MAX_DATAGRAM (a frame is never split)."""
    if sum(map(len, frames)) <= MAX_DATAGRAM:  # a step's telemetry: one datagram
        return [b"".join(frames)] if frames else []
    batches: list[bytes] = []
    batch = b""
    for frame in frames:
        if batch and len(batch) + len(frame) > MAX_DATAGRAM:
            batches.append(batch)
            batch = b""
        batch += frame
    return [*batches, batch] if batch else batches


async def _watch_parent(stop: Callable[[], None]) -> None:
    """Stop when the parent process goes away (the bridge was started by `slungload fly --sitl`)."""
    parent = os.getppid()
    while os.getppid() == parent:
        await asyncio.sleep(PARENT_CHECK_S)
    stop()


async def serve(mission: Mission, listen: str | None, connect: str | None, lockstep: bool,
                duration_s: float | None = None, ready: Ready | None = None,
                watch_parent: bool = False, gcs: str | None = None) -> dict[str, object]:
    """Run the bridge on the running loop until stopped (SIGINT/SIGTERM), or duration_s of flight; the summary."""
    bridge = Bridge(mission, listen, connect, lockstep, gcs)
    await bridge.start()
    loop = asyncio.get_running_loop()
    signals = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, bridge.stop)
            signals.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread, or no signals here
            pass
    watcher = asyncio.ensure_future(_watch_parent(bridge.stop)) if watch_parent else None
    if ready is not None:
        ready(bridge)
    try:
        await bridge.run(duration_s)
    finally:
        if watcher is not None:
            watcher.cancel()
        for sig in signals:
            loop.remove_signal_handler(sig)
        bridge.close()
    return bridge.summary()


def print_ready(bridge_args: dict[str, object]) -> Ready:
    """A ready callback that prints the ``{"sitl": "ready", "local": "HOST:PORT", ...}`` line on stdout (with a
    ground station's endpoint, ``"gcs": "HOST:PORT"``, its local address)."""
    def ready(bridge: Bridge) -> None:
        where = {"local": _address(bridge.local)}
        if bridge.gcs is not None:
            where["gcs"] = _address(bridge.gcs.local)
        print(json.dumps({"sitl": "ready", **where, **bridge_args}), flush=True)
        sys.stdout.flush()

    return ready


def _address(address: tuple[str, int] | None) -> str | None:
    return None if address is None else f"{address[0]}:{address[1]}"
