"""What `fly` tells its user as the flight goes: each phase on a line of stderr as it happens (unless quiet), and
no log files left behind by a connect that never heard the autopilot.

In process: the real app against the emulated autopilot over the in-memory transport of test_in_memory (its
MemoryBridge), stderr captured. As a process: `slungload fly --connect` to a port nobody serves.
"""

from __future__ import annotations

import asyncio
import io
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from offboard import console
from offboard.fly import app, link
from offboard.kernel import mission as mission_mod
from tests.test_in_memory import MemoryBridge

SLUNGLOAD = [sys.executable, "-m", "offboard.cli"]
FLIGHT_PHASES = ("waiting for HEARTBEAT on ", "HEARTBEAT of system 1 component 1: disarmed, mode HOLD",
                 "state received: vehicle and load", "armed", "OFFBOARD: t = 0", "HOLD", "disarmed")


async def fly(m: mission_mod.Mission, log_path: Path, bridge: MemoryBridge, quiet: bool) -> app.FlightResult:
    """app.fly against the bridge in memory (as test_in_memory's fly_in_memory, but with the terminal on)."""
    lk = link.Link.over(bridge, m.link.system_id, m.link.component_id)
    bridge.link = lk
    clock = asyncio.create_task(bridge.run())
    try:
        return await app.fly(m, "", log_path=log_path, hand_back=app.HandBack.HOLD_AND_DISARM,
                             stale_after_s=m.autopilot.lockstep_timeout_s, quiet=quiet, opened=lk)
    finally:
        bridge.answering = False
        clock.cancel()
        await asyncio.gather(clock, return_exceptions=True)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def phase_lines(err: str) -> list[str]:
    """The phase lines of stderr (the progress lines, "t ... / ... s", left out)."""
    return [line for line in err.splitlines() if line and not line.startswith("t ")]


@pytest.mark.slow
def test_a_flight_prints_each_phase_in_order(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    m = mission_mod.load(None, ["sim.duration_s=1.0"])
    result = asyncio.run(fly(m, tmp_path / "f.mcap", MemoryBridge(m), quiet=False))
    assert result.exit_code == 0, result.failsafe
    lines = phase_lines(capsys.readouterr().err)
    assert len(lines) == len(FLIGHT_PHASES), lines
    for line, phase in zip(lines, FLIGHT_PHASES):
        assert line.startswith(phase), (line, phase)
    assert (tmp_path / "f.mcap").stat().st_size > 0 and (tmp_path / "f.tlog").stat().st_size > 0


@pytest.mark.slow
def test_a_failsafe_is_printed_when_it_happens_then_hold_and_disarm(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    class Silent(MemoryBridge):
        """Stops answering 0.5 s into the flight: the app's staleness failsafe."""

        async def run(self) -> None:
            watch = asyncio.create_task(super().run())
            await self.until(0.5)
            self.answering = False
            await watch

    m = mission_mod.load(None, ["sim.duration_s=5.0"])
    result = asyncio.run(fly(m, tmp_path / "f.mcap", Silent(m), quiet=False))
    assert result.exit_code == 3
    lines = phase_lines(capsys.readouterr().err)
    failsafe = next(i for i, line in enumerate(lines) if line.startswith("failsafe: no fresh vehicle or load state"))
    assert lines[failsafe - 1] == "OFFBOARD: t = 0"
    assert not [line for line in lines[failsafe + 1:] if line in ("HOLD", "disarmed")], "nobody answers the HOLD"


def test_quiet_prints_nothing_and_a_connect_that_hears_nothing_leaves_no_files(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    m = mission_mod.load(None, ["link.connect_timeout_s=0.2"])
    bridge = MemoryBridge(m)
    bridge.answering = False       # a dead autopilot
    result = asyncio.run(fly(m, tmp_path / "f.mcap", bridge, quiet=True))
    assert result.exit_code == 1 and "no HEARTBEAT" in str(result.failsafe)
    assert capsys.readouterr().err == ""
    assert sorted(tmp_path.iterdir()) == []


def test_a_phase_takes_the_place_of_a_progress_line_on_a_terminal() -> None:
    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    screen = Terminal()
    progress = console.Progress(10.0, stream=screen)
    progress.update(1.0, 0.5)
    progress.phase("failsafe: x")
    progress.done()  # nothing left to end: the phase ended the line
    assert screen.getvalue().endswith("\x1b[K\r\x1b[Kfailsafe: x\n")
    log = io.StringIO()
    console.Progress(10.0, stream=log).phase("armed")
    assert log.getvalue() == "armed\n"


@pytest.mark.slow
def test_fly_connect_to_nobody_says_what_it_waits_for_and_leaves_no_files(tmp_path: Path) -> None:
    port = free_udp_port()
    url = f"udpin:127.0.0.1:{port}"
    done = subprocess.run([*SLUNGLOAD, "fly", "--connect", url, "--set", "link.connect_timeout_s=1",
                           "--log", str(tmp_path / "f.mcap")], capture_output=True, text=True, timeout=120,
                          cwd=tmp_path)
    assert done.returncode == 1, done.stderr       # nothing flew: exit 1, as any flight that failed before take-off
    err = done.stderr.splitlines()
    assert err[0] == f"waiting for HEARTBEAT on {url}"
    assert err[-1] == "failed: no HEARTBEAT from system 1 component 1 within 1 s"
    assert "  log: none (nothing was heard)" in done.stdout.splitlines()
    assert "-" not in [line.split()[-1] for line in done.stdout.splitlines() if "setpoint rate" in line]
    assert sorted(p.name for p in tmp_path.iterdir()) == []
