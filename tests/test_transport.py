"""The link's transports: the URL forms pymavlink users know (``udp:`` listens like ``udpin:``; ``tcp:`` connects,
``tcpin:`` listens), TCP's byte stream parsed across reads, a lockstep flight over TCP, and the bridge's second
endpoint for a ground station.

Real sockets on loopback, real MAVLink bytes (pymavlink's mavutil as the ground station), the bridge as its own
process.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from offboard import cli
from offboard.fly import app, link, sitl
from offboard.kernel.mavlink import codec, endpoint
from offboard.kernel.mission import load
from tests.test_autopilot import bridge_process
from sim_bridge.__main__ import main as bridge_main

FLIGHT_S = 2.0
# Lockstep repeats a flight to the last bit as long as the bridge never runs on by itself; on a loaded machine an
# answer can take longer than the default 0.5 s of wall time, so the flights compared here wait longer.
DURATION = [f"sim.duration_s={FLIGHT_S}", "autopilot.lockstep_timeout_s=30"]
TIMEOUT_S = 60.0
KEY = bytes(range(32))
# the wall clock's figures, and the setpoints streamed before t = 0 (as long as arming takes in wall time)
VARYING = {"wall_s", "realtime_factor", "loop_period_p99_ms", "setpoints_sent"}


def frames_of(*msgs: mav.MAVLink_message, signed: bool = False) -> bytes:
    """The frames of msgs from system 1, component 1 (MAVLink 2 signed with KEY when asked), joined."""
    sender = codec.Codec(1, 1)
    if signed:
        sender.enable_signing(KEY)
    return b"".join(sender.frame(msg) for msg in msgs)


SAMPLE = [mav.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
          mav.MAVLink_local_position_ned_message(1234, 1.0, -2.0, -3.5, 0.1, 0.2, -0.3),
          codec.SetAttitudeTargetThrustBody(40, 1, 1, 39, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0,
                                            [0.25, -0.5, 0.75]),
          mav.MAVLink_statustext_message(6, b"a text long enough to matter", 0, 0)]


def parsed_bytes(receiver: codec.Codec, chunks: list[bytes]) -> tuple[list[bytes], int]:
    """The frames a receiver parses from a stream read in these chunks, and the frames it dropped."""
    found: list[bytes] = []
    drops = 0
    for chunk in chunks:
        counts = codec.parse_datagram(receiver, chunk, stream=True)
        found += [bytes(m.get_msgbuf()) for m in counts.messages]
        drops += counts.drops + counts.unauthenticated
    return found, drops


# ---- URLs ----------------------------------------------------------------------------------------------------
def test_the_url_forms_pymavlink_users_know() -> None:
    parse = endpoint.Endpoint.parse
    assert parse("udp:127.0.0.1:14540") == endpoint.Endpoint("udpin", "127.0.0.1", 14540)  # pymavlink: listen
    assert parse("udp://:14540") == endpoint.Endpoint("udpin", "0.0.0.0", 14540)
    assert parse("tcp:127.0.0.1:5760") == endpoint.Endpoint("tcp", "127.0.0.1", 5760)
    assert parse("tcpin://0.0.0.0:5760") == endpoint.Endpoint("tcpin", "0.0.0.0", 5760)
    assert parse("udpin:0.0.0.0:14540").listens and parse("tcpin:h:1").listens
    assert not parse("udpout:h:1").listens and not parse("tcp:h:1").listens
    assert parse("tcp:h:1").stream and parse("/dev/ttyUSB0:57600").stream and not parse("udp:h:1").stream
    for bad in ("tcp:127.0.0.1", "tcpin:h:70000", "udp:h:port", "http://h:1", "tcp5760"):
        with pytest.raises(codec.LinkError, match="URL"):
            parse(bad)


@pytest.mark.parametrize("args, says", [
    (["--listen", "tcp:127.0.0.1:5760"], "--listen takes udpin:, udp: or tcpin:HOST:PORT"),
    (["--connect", "udp:127.0.0.1:5760"], "--connect takes udpout: or tcp:HOST:PORT"),
    (["--connect", "tcp:127.0.0.1"], "bad tcp URL 'tcp:127.0.0.1'"),
    (["--listen", "udpin:127.0.0.1:0", "--gcs", "qgc:14550"], "--gcs: bad link URL 'qgc:14550'"),
    (["--listen", "udpin:127.0.0.1:0", "--gcs", "/dev/ttyUSB0"], "not a serial device"),
])
def test_the_bridge_refuses_a_bad_url_in_one_line(args: list[str], says: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert bridge_main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and says in err


def test_the_app_refuses_a_bad_url_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for url in ("tcp:127.0.0.1", "ftp:127.0.0.1:21"):
        assert cli.main(["fly", "--connect", url, "--quiet", "--log", str(tmp_path / "f.mcap")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"{url!r}" in err and "tcp:HOST:PORT" in err


def test_a_refused_tcp_connection_is_one_line_of_bad_input() -> None:
    with socket.socket() as sock:  # a port with nobody listening on it
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with pytest.raises(codec.LinkError, match=f"cannot open tcp:127.0.0.1:{port}"):
        asyncio.run(link.Link.open(f"tcp:127.0.0.1:{port}"))


# ---- the stream parser ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_frames_split_at_every_byte_boundary_parse_the_same(signed: bool) -> None:
    """Two reads, split at each byte of the stream (a frame's header, payload, checksum, signature), and one read
    per byte: the same frames, in order, none dropped, and SET_ATTITUDE_TARGET's thrust_body intact."""
    stream = frames_of(*SAMPLE, signed=signed)

    def receiver() -> codec.Codec:
        c = codec.Codec(9, 9)
        if signed:
            c.enable_signing(KEY)
        return c

    whole, drops = parsed_bytes(receiver(), [stream])
    assert len(whole) == len(SAMPLE) and drops == 0
    for cut in range(1, len(stream)):
        assert parsed_bytes(receiver(), [stream[:cut], stream[cut:]]) == (whole, 0), cut
    assert parsed_bytes(receiver(), [stream[k:k + 1] for k in range(len(stream))]) == (whole, 0)
    attitude = receiver().parse_buffer(stream)[2]
    assert attitude.thrust_body == [0.25, -0.5, 0.75]


def test_a_datagram_is_not_a_stream() -> None:
    """Over UDP a datagram holds whole frames: a frame cut at its end is a drop, not kept for the next one."""
    stream = frames_of(*SAMPLE)
    c = codec.Codec(9, 9)
    first, second = codec.parse_datagram(c, stream[:20]), codec.parse_datagram(c, stream[20:])
    assert first.messages == [] and first.drops == 1 and len(second.messages) < len(SAMPLE)


# ---- links over real sockets ---------------------------------------------------------------------------------
def test_udp_listens_as_udpin_does() -> None:
    """``udp:``: bound, silent until a peer sends a valid message, then locked to it (a stranger is counted)."""
    async def main() -> None:
        lk = await link.Link.open("udp:127.0.0.1:0", 1, 191)
        assert lk.endpoint.kind == "udpin" and lk.peer is None and lk.local is not None
        heard = asyncio.Event()
        lk.subscribe(lambda msg: heard.set())
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer, \
                socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            peer.bind(("127.0.0.1", 0))
            peer.sendto(frames_of(SAMPLE[0]), lk.local)
            await asyncio.wait_for(heard.wait(), TIMEOUT_S)
            assert lk.peer == peer.getsockname()
            stranger.sendto(frames_of(SAMPLE[0]), lk.local)
            lk.send(link.heartbeat_onboard())
            peer.settimeout(TIMEOUT_S)
            answer = codec.Codec(9, 9).parse_buffer(peer.recv(2048))
            assert answer[0].get_type() == "HEARTBEAT" and answer[0].get_srcComponent() == 191
            while lk.stats.strangers == 0:
                await asyncio.sleep(0.01)
        lk.close()

    asyncio.run(main())


def test_tcp_reads_of_one_byte_give_every_message() -> None:
    """An app that listens on TCP (``tcpin:``) and a peer that writes its frames one byte per send."""
    async def main() -> None:
        lk = await link.Link.open("tcpin:127.0.0.1:0", 1, 191)
        assert lk.local is not None
        got: list[bytes] = []
        lk.subscribe(lambda msg: got.append(bytes(msg.get_msgbuf())))
        stream = frames_of(*SAMPLE)

        def write() -> None:
            with socket.create_connection(lk.local) as sock:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                for k in range(len(stream)):
                    sock.sendall(stream[k:k + 1])
                sock.settimeout(TIMEOUT_S)
                assert sock.recv(1)  # the link's answer, once the peer is known: then close

        writer = asyncio.get_running_loop().run_in_executor(None, write)
        while len(got) < len(SAMPLE):
            await asyncio.sleep(0.01)
        lk.send(link.heartbeat_onboard())
        await asyncio.wait_for(writer, TIMEOUT_S)
        whole, _ = parsed_bytes(codec.Codec(9, 9), [stream])
        assert got == whole and lk.stats.drops == 0 and lk.stats.datagrams > 1
        lk.close()

    asyncio.run(main())


def test_tcpin_is_locked_to_the_first_connection_with_a_valid_signed_message() -> None:
    """Signing on: a connection that sends an unsigned frame does not become the peer; the one that sends a
    signed frame does; the first is closed and a later one refused, both counted as strangers; the answer goes to
    the peer."""
    async def main() -> None:
        lk = await link.Link.open("tcpin:127.0.0.1:0", 1, 191)
        lk.enable_signing(KEY)
        assert lk.local is not None
        loop = asyncio.get_running_loop()
        unsigned = await loop.run_in_executor(None, socket.create_connection, lk.local)
        signed = await loop.run_in_executor(None, socket.create_connection, lk.local)
        try:
            unsigned.sendall(frames_of(SAMPLE[0]))
            while lk.stats.unauthenticated == 0:
                await asyncio.sleep(0.01)
            assert lk.peer is None
            signed.sendall(frames_of(SAMPLE[0], signed=True))
            while lk.peer is None:
                await asyncio.sleep(0.01)
            assert lk.peer == signed.getsockname() and lk.stats.rx == 1
            late = await loop.run_in_executor(None, socket.create_connection, lk.local)
            lk.send(link.heartbeat_onboard())
            for sock in (unsigned, late):  # closed by the link: end of stream
                sock.settimeout(TIMEOUT_S)
                assert await loop.run_in_executor(None, sock.recv, 1) == b""
            signed.settimeout(TIMEOUT_S)
            answer = await loop.run_in_executor(None, signed.recv, 2048)
            reader = codec.Codec(9, 9)
            reader.enable_signing(KEY)
            assert [m.get_type() for m in reader.parse_buffer(answer)] == ["HEARTBEAT"]
            assert lk.stats.strangers == 1  # the late connection (the first never sent a valid message)
            late.close()
        finally:
            unsigned.close()
            signed.close()
            lk.close()

    asyncio.run(main())


# ---- flights -------------------------------------------------------------------------------------------------
def bridge(flag: str, url: str) -> contextlib.AbstractContextManager[dict]:
    """The bridge as a process, lockstep, flying the default mission (DURATION) at ``flag url``."""
    return bridge_process(*DURATION, lockstep=True, where=(flag, url))


def fly_over(url: str, log_path: Path) -> app.FlightResult:
    """The app flying the default mission at url as ``fly --sitl`` does (lockstep staleness, hold and disarm)."""
    m = load(None, DURATION)
    return asyncio.run(app.fly(m, url, log_path=log_path, hand_back=app.HandBack.HOLD_AND_DISARM,
                               truth=app.GroundTruth.of_sitl(m), stale_after_s=sitl.lockstep_stale_s(m),
                               quiet=True))


def figures(result: app.FlightResult) -> dict:
    return {k: v for k, v in result.metrics.items() if k not in VARYING}


@pytest.fixture(scope="module")
def over_udp(tmp_path_factory: pytest.TempPathFactory) -> app.FlightResult:
    """The reference: ``fly --sitl`` (UDP, lockstep) of the default mission for FLIGHT_S."""
    log = tmp_path_factory.mktemp("udp") / "udp.mcap"
    m = load(None, DURATION)
    result = asyncio.run(sitl.fly_in_sitl(m, None, DURATION, lockstep=True, log_path=log, quiet=True))
    assert result.exit_code == 0 and result.metrics["duration_s"] == pytest.approx(FLIGHT_S)
    return result


@pytest.mark.slow
def test_a_lockstep_flight_over_tcp_is_the_flight_over_udp(tmp_path: Path, over_udp: app.FlightResult) -> None:
    """The app connects (``tcp:``) to the bridge's process listening on TCP (``tcpin:``): the flight repeats the
    UDP one to the last bit (lockstep is deterministic), with no frame dropped from the stream; before the flight,
    the app's answers released the bridge's steps (lockstep before arming)."""
    with bridge("--listen", "tcpin:127.0.0.1:0") as ready:
        result = fly_over(f"tcp:127.0.0.1:{ready['port']}", tmp_path / "tcp.mcap")
    assert result.exit_code == 0 and result.failsafe is None
    assert figures(result) == figures(over_udp)
    done = ready["done"]
    assert done["drops"] == 0 and done["lockstep_timeouts"] == 0 and done["rx"] > FLIGHT_S * 250
    assert done["preflight_answered"] > 0


@pytest.mark.slow
def test_a_lockstep_flight_without_the_spin_is_the_same_flight(tmp_path: Path, over_udp: app.FlightResult,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """``SLUNGLOAD_LOCKSTEP_SPIN_S=0`` (both processes wait in the event loop only): the flight of the reference,
    which spins (the default), to the last bit; how they wait changes nothing but the wall time."""
    monkeypatch.setenv(endpoint.SPIN_ENV, "0")
    m = load(None, DURATION)
    result = asyncio.run(sitl.fly_in_sitl(m, None, DURATION, lockstep=True, log_path=tmp_path / "f.mcap",
                                          quiet=True))
    assert result.exit_code == 0 and figures(result) == figures(over_udp)


@pytest.mark.slow
def test_the_plotting_imports_beside_the_flight_change_no_figure(tmp_path: Path, over_udp: app.FlightResult) -> None:
    """`slungload fly` (a fresh process, where matplotlib is not yet imported) imports the summary figure's plotting
    library on a worker thread while the bridge starts and the flight begins: the flight is the reference's to the
    last bit, and the figure is drawn."""
    metrics, log = tmp_path / "m.json", tmp_path / "f.mcap"
    overrides = [arg for assignment in DURATION for arg in ("--set", assignment)]
    done = subprocess.run([sys.executable, "-m", "offboard.cli", "fly", *overrides, "--quiet", "--metrics",
                           str(metrics), "--log", str(log)], capture_output=True, text=True, timeout=TIMEOUT_S)
    assert done.returncode == 0, done.stderr
    flown = json.loads(metrics.read_text())
    assert {k: flown[k] for k in figures(over_udp)} == json.loads(json.dumps(figures(over_udp)))
    assert log.with_suffix(".png").stat().st_size > 0


def test_a_held_link_hands_its_first_subscriber_the_newest_of_each_kind() -> None:
    """:meth:`link.Link.hold` (`fly --sitl` holds its link until the flight subscribes): what came meanwhile is
    not lost; the first subscriber gets the newest message of each kind, oldest first (a fast type's values to
    its handler), and then everything as it comes; a later subscriber gets only what comes after it."""
    older = mav.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)

    async def main() -> None:
        lk = await link.Link.open("udpin:127.0.0.1:0", 1, 191)
        assert lk.local is not None
        lk.hold()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(frames_of(older, SAMPLE[1]), lk.local)
            sock.sendto(frames_of(SAMPLE[3], SAMPLE[0]), lk.local)
            while lk.stats.rx < 4:
                await asyncio.sleep(0.001)
            got: list[object] = []
            positions: list[tuple[object, ...]] = []
            lk.subscribe(lambda msg: got.append(msg.system_status if msg.get_type() == "HEARTBEAT" else msg.get_type()),
                         {mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: lambda values, *_: positions.append(values)})
            assert got == ["STATUSTEXT", 4]  # the newer HEARTBEAT (status 4) only, after the text it followed
            assert positions == [pytest.approx((1234, 1.0, -2.0, -3.5, 0.1, 0.2, -0.3), rel=1e-7)]  # float32
            later: list[str] = []
            lk.subscribe(lambda msg: later.append(msg.get_type()))
            assert later == []
            sock.sendto(frames_of(SAMPLE[0]), lk.local)
            while len(later) < 1:
                await asyncio.sleep(0.001)
        assert got == ["STATUSTEXT", 4, 4] and later == ["HEARTBEAT"] and lk.stats.rx == 5
        lk.close()

    asyncio.run(asyncio.wait_for(main(), TIMEOUT_S))


@pytest.mark.parametrize("value", ["-0.5", "soon", "2"])
def test_a_bad_spin_bound_is_one_line_of_bad_input(value: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(endpoint.SPIN_ENV, value)
    with pytest.raises(codec.LinkError, match=endpoint.SPIN_ENV):
        endpoint.spin_bound_s()


def test_the_spin_delivers_what_the_loop_would_and_gives_up_at_its_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    """A datagram that is waiting (or comes) while a UDP port spins is delivered as the loop delivers it; with
    nothing coming the spin ends (False) and the loop's own wait still gets the next datagram; TCP never spins."""
    monkeypatch.setenv(endpoint.SPIN_ENV, "")
    assert endpoint.spin_bound_s() == endpoint.SPIN_DEFAULT_S

    async def main() -> None:
        lk = await link.Link.open("udpin:127.0.0.1:0", 1, 191)
        got: list[int] = []
        lk.subscribe(lambda msg: got.append(msg.get_srcComponent()))
        port = lk._port
        assert port is not None and lk.local is not None
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.sendto(frames_of(SAMPLE[0]), lk.local)
            assert port.spin(lambda: len(got) == 1, 30.0)  # waiting already, or on its way: taken by the spin
            assert not port.spin(lambda: len(got) == 2, 1e-4)
            sock.sendto(frames_of(SAMPLE[1]), lk.local)
            await lk.wait_for(lambda m: True, TIMEOUT_S)  # nothing spins now: the loop reads it
        assert got == [1, 1] and lk.stats.rx == 2 and lk.peer is not None
        lk.close()
        assert port.spin(lambda: False, 1.0) is False  # closed: at once
        accepted: list[asyncio.StreamWriter] = []
        connected = asyncio.Event()

        def accept(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            accepted.append(writer)
            connected.set()

        server = await asyncio.start_server(accept, "127.0.0.1", 0)
        tcp = await link.Link.open(f"tcp:127.0.0.1:{server.sockets[0].getsockname()[1]}", 1, 191)
        assert tcp._port is not None and tcp._port.spin(lambda: False, 60.0) is False  # no spin on a stream
        await asyncio.wait_for(connected.wait(), TIMEOUT_S)
        tcp.close()
        server.close()
        accepted[0].close()
        await server.wait_closed()

    asyncio.run(main())


@pytest.mark.slow
def test_a_bridge_that_connects_over_tcp_to_a_listening_app(tmp_path: Path, over_udp: app.FlightResult) -> None:
    """The other way round (``--connect tcp:`` to an app listening on ``tcpin:``): the same flight."""
    async def main(log_path: Path) -> tuple[app.FlightResult, dict]:
        m = load(None, DURATION)
        lk = await link.Link.open("tcpin:127.0.0.1:0", m.link.system_id, m.link.component_id)
        assert lk.local is not None
        with bridge("--connect", f"tcp:127.0.0.1:{lk.local[1]}") as ready:
            result = await app.fly(m, "", log_path=log_path, hand_back=app.HandBack.HOLD_AND_DISARM,
                                   truth=app.GroundTruth.of_sitl(m), stale_after_s=sitl.lockstep_stale_s(m),
                                   quiet=True, opened=lk)
        return result, ready["done"]

    result, done = asyncio.run(main(tmp_path / "tcp.mcap"))
    assert result.exit_code == 0 and figures(result) == figures(over_udp)
    assert done["drops"] == 0 and done["strangers"] == 0 and done["lockstep_timeouts"] == 0


class GroundStation(threading.Thread):
    """pymavlink's mavutil listening on a port (``udpin:``, as QGroundControl listens on 14550; system 255, which
    the default mission serves) for the bridge's GCS endpoint (``udpout:`` to it, from the bridge's first step),
    everything heard kept until stopped and then silent for 0.2 s (what was sent is all read). Once it sees the
    vehicle armed, it asks for AUTOPILOT_VERSION, and sends a disarm as system 42 (which no mission serves)."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.heard: list[mav.MAVLink_message] = []
        self.stop = threading.Event()
        self.asked = False

    def run(self) -> None:
        while not self.stop.is_set():
            while (msg := self.gcs.recv_match(blocking=True, timeout=0.2)) is not None:
                self.heard.append(msg)
                if not self.asked and msg.get_type() == "HEARTBEAT" and msg.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED:
                    self.asked = True
                    self.gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                                                mav.MAV_STATE_ACTIVE)
                    self.gcs.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                                   mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
                    self.gcs.write(mav.MAVLink_command_long_message(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0,
                                                                    0, 0, 0, 0, 0).pack(mav.MAVLink(None, 42, 190)))
        self.gcs.close()

    def of_type(self, kind: str) -> list[mav.MAVLink_message]:
        return [m for m in self.heard if m.get_type() == kind]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_a_ground_station_watches_the_flight_without_changing_it(tmp_path: Path,
                                                                 over_udp: app.FlightResult) -> None:
    """``fly --sitl`` with the bridge's GCS endpoint open (``gcs=udpout:...``) and a pymavlink peer on it: the
    peer hears the autopilot's HEARTBEAT and the vehicle's position telemetry through the flight; its request is
    answered to it alone, its disarm as system 42 is refused (not served) and told; the acknowledgements of the
    app's commands stay the app's; and the flight's figures are unchanged."""
    port = free_udp_port()
    station = GroundStation(port)
    station.start()
    m = load(None, DURATION)
    try:
        result = asyncio.run(sitl.fly_in_sitl(m, None, DURATION, lockstep=True, log_path=tmp_path / "gcs.mcap",
                                              quiet=True, gcs=f"udpout:127.0.0.1:{port}"))
    finally:
        station.stop.set()
        station.join(TIMEOUT_S)
    assert result.exit_code == 0 and figures(result) == figures(over_udp)
    beats = [hb for hb in station.of_type("HEARTBEAT") if hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1]
    assert beats and beats[0].autopilot == mav.MAV_AUTOPILOT_PX4
    assert any(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED for hb in beats) and station.asked
    stamps = [p.time_boot_ms for p in station.of_type("LOCAL_POSITION_NED")]
    app_tlog = mavutil.mavlink_connection(str(tmp_path / "gcs.tlog"), dialect="common")
    app_stamps = {p.time_boot_ms for p in iter(lambda: app_tlog.recv_match(type="LOCAL_POSITION_NED"), None)}
    app_tlog.close()
    assert stamps == sorted(stamps) and app_stamps <= set(stamps)  # in order, and every state the app flew on
    assert any("not served" in t.text for t in station.of_type("STATUSTEXT"))
    acks = station.of_type("COMMAND_ACK")
    assert [a.command for a in acks] == [mav.MAV_CMD_REQUEST_MESSAGE] and acks[0].target_system == 255
    assert acks[0].result == mav.MAV_RESULT_ACCEPTED and station.of_type("AUTOPILOT_VERSION")
    tlog = mavutil.mavlink_connection(str(tmp_path / "gcs.tlog"), dialect="common")  # all the app heard
    heard = []
    while (msg := tlog.recv_match(type=["COMMAND_ACK", "AUTOPILOT_VERSION"])) is not None:
        heard.append(msg)
    tlog.close()
    assert heard and all(m.get_type() == "COMMAND_ACK" and m.target_system == 1 for m in heard)


@pytest.mark.parametrize("url", ["udpin:127.0.0.1:0", "udpout:127.0.0.1:9"])
def test_a_udp_link_asks_for_a_receive_buffer_that_outlasts_a_stalled_reader(url: str) -> None:
    """The default buffer holds about 200 datagrams, under a second of 250 Hz telemetry: the link asks for
    RECEIVE_BUFFER_BYTES (the kernel grants up to net.core.rmem_max, and reports twice what it grants)."""
    async def main() -> int:
        lk = await link.Link.open(url, 1, 191)
        try:
            return lk._transport.get_extra_info("socket").getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        finally:
            lk.close()

    granted = asyncio.run(main()) // 2
    cap = int(Path("/proc/sys/net/core/rmem_max").read_text())
    assert granted >= min(endpoint.RECEIVE_BUFFER_BYTES, cap)
