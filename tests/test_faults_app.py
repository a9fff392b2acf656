"""Faults of the user and of the host: what cannot be flown is refused before anything starts (exit 2, one line
naming the file and the key), a full disk stops the log and not the control, SIGTERM is Ctrl-C.

Refusals run ``offboard.cli.main`` in-process; one test runs the command as a process to show that no input ends
in a traceback. The host faults fly in memory (a disk that fills at t = 1 s) and as real processes (a file size
limit, SIGTERM).
"""

from __future__ import annotations

import asyncio
import dataclasses
import errno
import json
import math
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil

from offboard import cli, preflight
from offboard.fly import link
from offboard.kernel import mission as mission_mod
from offboard.log import writer
from offboard.log.reader import read_stream
from tests.test_in_memory import MemoryBridge, fly_in_memory

ROOT = Path(__file__).resolve().parents[1]
BASELINE = ROOT / "missions" / "paper" / "baseline.toml"
SLUNGLOAD = [sys.executable, "-m", "offboard.cli"]


def refused(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    """Run the command in-process; it must exit 2 with one line on stderr, which is returned."""
    code = cli.main(list(argv))
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and "internal" not in lines[0], (code, lines)
    return lines[0]


# ---- 4. preflight: what cannot be flown (the rows 1, 13, 16) --------------------------------------------
@pytest.mark.parametrize("command", ["check", "sim", "fly"])
@pytest.mark.parametrize("override, key", [
    ("trajectory.radius_m=inf", "trajectory.radius_m"),            # row 1: every figure NaN, "OK: flyable"
    ("load.mass_kg=1e308", "load.mass_kg"),                        # row 1
    ("load.mass_kg=inf", "load.mass_kg"),                          # row 16
    ("vehicle.mass_kg=nan", "vehicle.mass_kg"),
    ("link.telemetry_timeout_s=inf", "link.telemetry_timeout_s"),  # row 13: the app hung without a failsafe
    ("autopilot.offboard_loss_timeout_s=inf", "autopilot.offboard_loss_timeout_s"),     # row 13
    ("link.connect_timeout_s=1e300", "link.connect_timeout_s"),
    ("autopilot.lockstep_timeout_s=inf", "autopilot.lockstep_timeout_s"),
    ("initial.load_position_m=[1e30, 0, 0]", "initial.load_position_m"),
    ("wind.load_force_n=[0, -inf, 0]", "wind.load_force_n"),
    ("trajectory.period_s=1e-300", "trajectory.period_s"),
    ("load.mass_kg=1" + "0" * 400, "load.mass_kg"),                 # an integer no float holds
    ('name="a/../../x"', "name"),                                   # row 14: a log outside flights/
])
def test_absurd_values_are_refused_naming_the_key(command, override, key, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    line = refused(capsys, command, str(BASELINE), "--set", override)
    assert f"{BASELINE}: {key}:" in line, line
    assert not (tmp_path / "flights").exists()


def test_an_infinite_bound_is_still_allowed_where_it_means_no_bound(capsys):
    assert cli.main(["check", str(BASELINE), "--set", "controller.V_bar_1=inf", "--set", "plant.max_force_n=inf"]) == 0


@pytest.mark.parametrize("argv, what", [
    (["sim", str(BASELINE), "--duration", "inf"], "sim.duration_s: must be finite"),    # row 16
    (["sim", str(BASELINE), "--duration", "1e9"], "sim.duration_s: must be at most 3600"),
    (["fly", str(BASELINE), "--duration", "nan"], "sim.duration_s"),
    (["sim", str(BASELINE), "--rate", "inf"], "--rate"),
])
def test_durations_and_rates_that_cannot_run_are_refused(argv, what, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert what in refused(capsys, *argv)


def deep_arrays(depth: int) -> str:
    return "a = " + "[" * depth + "]" * depth + "\n"


def deep_tables(depth: int) -> str:
    return "[" + ".".join(["t"] * depth) + "]\nx = 1\n"


@pytest.mark.parametrize("content, what", [
    (deep_arrays(5000), "nested deeper than"),                  # row 16: RecursionError in the parser
    (deep_arrays(40), "nested deeper than"),
    (deep_tables(100), "nested deeper than"),
    (bytes(range(256)) * 8, "not UTF-8 text"),                  # row 16: binary garbage
    ("name = 'x'\n" + "#" * (2 << 20), "larger than 1048576 bytes"),
    ("[vehicle]\nmass_kg = 1.1\n[load]\nmass_kg = 0.4\ncable_length_m = 1.1\n[trajectory]\nradius_m = inf\n",
     "trajectory.radius_m: must be finite"),
])
def test_mission_files_that_are_no_missions_are_refused(content, what, tmp_path, capsys):
    path = tmp_path / "m.toml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    line = refused(capsys, "check", str(path))
    assert str(path) in line and what in line, line


def test_a_device_is_not_read_without_end(capsys):
    start = time.monotonic()
    assert "larger than" in refused(capsys, "check", "/dev/urandom")
    assert "larger than" in refused(capsys, "check", "/dev/zero")
    assert time.monotonic() - start < 10


def test_a_figure_that_comes_out_nan_is_an_error():
    """Preflight's own guard, behind the mission's: a trajectory whose figures are NaN (built here around the
    validation) is an error naming the section, never "OK: flyable"."""
    m = mission_mod.load(BASELINE)
    m = dataclasses.replace(m, trajectory=dataclasses.replace(m.trajectory, radius_m=math.inf))
    report = preflight.check(m)
    assert not report.verdict() and report.errors[0].key == "trajectory"
    assert "not finite" in report.errors[0].reason


@pytest.mark.slow
def test_no_input_ends_in_a_traceback(tmp_path):
    """As processes: the refusals above are one line and exit 2, never "internal" (rows 1, 13, 14 and 16)."""
    (tmp_path / "deep.toml").write_text(deep_arrays(5000))
    (tmp_path / "junk.toml").write_bytes(bytes(range(256)) * 8)
    (tmp_path / "M.toml").write_text(BASELINE.read_text())
    for argv in (["check", "/dev/urandom"], ["check", "deep.toml"], ["check", "junk.toml"],
                 ["sim", str(BASELINE), "--duration", "inf"], ["check", str(BASELINE), "--set", "load.mass_kg=inf"],
                 ["check", str(BASELINE), "--set", "trajectory.radius_m=inf"],
                 ["fly", str(BASELINE), "--set", "link.telemetry_timeout_s=inf"],
                 ["fly", "M.toml", "--log", "M.toml"], ["fly", "M.toml", "--log", "f.mcap", "--metrics", "f.tlog"]):
        out = subprocess.run([*SLUNGLOAD, *argv], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert out.returncode == 2 and "Traceback" not in out.stderr and "internal" not in out.stderr, argv
        assert len(out.stderr.strip().splitlines()) == 1, (argv, out.stderr)


# ---- 8. log paths (row 14) ------------------------------------------------------------------------------------
@pytest.mark.parametrize("argv, what", [
    (["--log", "f.tlog"], "which is also the log"),
    (["--log", "f.png"], "which is also the log"),
    (["--log", "M.toml"], "would overwrite the mission file"),
    (["--log", "f.mcap", "--metrics", "f.tlog"], "which is also its .tlog"),
    (["--log", "f.mcap", "--metrics", "M.toml"], "would overwrite the mission file"),
    (["--log", "old.mcap"], "exists"),
    (["--log", "flights"], "exists"),
    (["--log", "fresh.mcap"], "its .tlog fresh.tlog exists"),
])
def test_log_paths_that_collide_are_refused_before_take_off(argv, what, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    mission = tmp_path / "M.toml"
    mission.write_text(BASELINE.read_text())
    (tmp_path / "old.mcap").write_bytes(b"a log of yesterday")
    (tmp_path / "fresh.tlog").write_bytes(b"a tlog of yesterday")
    (tmp_path / "flights").mkdir()
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    line = refused(capsys, "fly", "M.toml", "--duration", "1", *argv)
    assert what in line, line
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == before  # nothing written
    assert not any((tmp_path / "flights").iterdir())


def test_a_mission_file_naming_itself_out_of_the_log_directory_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "M.toml").write_text('name = "a/../../x"\n' + BASELINE.read_text().replace('name = "baseline"', ""))
    assert "name: must be a plain file name" in refused(capsys, "fly", "M.toml", "--duration", "1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["M.toml"]


def test_the_default_log_path_never_reuses_a_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    m = mission_mod.load(BASELINE)
    first = cli.default_log_path(m)
    first.parent.mkdir()
    first.with_suffix(".tlog").write_bytes(b"")  # a flight of this second already wrote its .tlog
    second = cli.default_log_path(m)
    assert second != first and second.parent == first.parent and second.name.endswith("-baseline-2.mcap")


# ---- 8. a full disk stops the log, not the control (row 11) -----------------------------------------------------
class Disk:
    """A disk that fills on demand: once ``full``, every write to the flight log (the writer's os.write) and to
    the tlog fails with ENOSPC, as a real full disk's do."""

    def __init__(self) -> None:
        self.full = False

    def refuse(self) -> None:
        if self.full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def os(self) -> Any:
        disk = self

        class _Os:
            def __getattr__(self, name: str) -> Any:
                return getattr(os, name)

            @staticmethod
            def write(fd: int, data: Any) -> int:
                disk.refuse()
                return os.write(fd, data)

        return _Os()

    def tlog(self) -> type[link.Tlog]:
        disk = self

        class _File:
            def __init__(self, file: Any) -> None:
                self.file = file

            def write(self, data: bytes) -> int:
                disk.refuse()
                return int(self.file.write(data))

            def close(self) -> None:
                self.file.close()

        class FullTlog(link.Tlog):
            def __init__(self, path: str | Path, on_error: Any = None) -> None:
                super().__init__(path, on_error)
                self._file = _File(self._file)

        return FullTlog


def test_a_disk_that_fills_in_flight_stops_the_logs_not_the_flight(tmp_path, monkeypatch):
    disk = Disk()
    monkeypatch.setattr(writer, "os", disk.os())
    monkeypatch.setattr(link, "Tlog", disk.tlog())

    async def fill(bridge: MemoryBridge) -> None:
        await bridge.until(1.0)
        disk.full = True

    m = mission_mod.load(None, ["sim.duration_s=3.0"])
    result, bridge = asyncio.run(fly_in_memory(m, tmp_path / "f.mcap", fill))
    assert result.exit_code == 0 and result.failsafe is None, result.failsafe
    assert result.metrics["duration_s"] == pytest.approx(3.0)    # the control went on, and the metrics with it
    assert bridge.autopilot.time_s >= 3.0 and bridge.autopilot.mode_name == "HOLD" and not bridge.autopilot.armed
    assert len(result.host_faults) == 2 and all("No space left on device" in f for f in result.host_faults)
    found = read_stream(tmp_path / "f.mcap")            # the log up to the full disk: every complete chunk
    times = [json.loads(msg.data)["t"] for msg in found.messages if found.channels[msg.channel_id].topic == "/state"]
    assert not found.complete and times and 0.4 < max(times) < 1.6
    tlog = mavutil.mavlink_connection(str(tmp_path / "f.tlog"), dialect="common")
    count = 0
    while tlog.recv_match() is not None:
        count += 1
    tlog.close()
    assert count > 100


def test_a_full_disk_before_take_off_is_no_flight(tmp_path, monkeypatch):
    disk = Disk()
    disk.full = True
    monkeypatch.setattr(writer, "os", disk.os())
    m = mission_mod.load(None, ["sim.duration_s=3.0"])
    result, bridge = asyncio.run(fly_in_memory(m, tmp_path / "f.mcap"))
    assert result.exit_code == 1 and "not taking off" in str(result.failsafe)
    assert "No space left on device" in str(result.failsafe)
    assert bridge.autopilot.t0_boot_ms is None and not bridge.autopilot.armed


@pytest.mark.slow
def test_a_log_cut_anywhere_still_reads(tmp_path, rng):
    """A full disk cuts the log in the middle of a record (a kill -9 only between writes): every cut point
    reads as a truncated log, every complete chunk kept, never an exception."""
    from tests.flight_data import MISSION_TABLE, flight

    path = tmp_path / "whole.mcap"
    with writer.FlightLog.open(path, MISSION_TABLE, chunk_size=4096) as log:
        for sample in flight(1.0, rng=rng):
            log.record(sample)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    counts = []
    ends = [*range(8, len(data), max(1, len(data) // 211)), *range(len(data) - 8, len(data))]  # and in the magic
    for end in ends:
        cut.write_bytes(data[:end])
        found = read_stream(cut)
        assert not found.complete
        counts.append(len(found.messages))
    assert counts == sorted(counts) and counts[-1] > 0


def _limit_file_size(limit: int) -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # the write fails with EFBIG instead of killing the process
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


@pytest.mark.slow
def test_a_file_size_limit_in_a_real_flight_stops_the_logs_not_the_flight(tmp_path):
    """As processes, with the kernel refusing the writes (RLIMIT_FSIZE: EFBIG, as a full disk's ENOSPC): the
    lockstep flight completes, exit 0, the user is told on stderr, and the logs keep what they had."""
    limit = 2 << 20
    out = subprocess.run([*SLUNGLOAD, "fly", str(BASELINE), "--duration", "15", "--quiet", "--log", "f.mcap",
                          "--metrics", "m.json"], cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         preexec_fn=lambda: _limit_file_size(limit))
    assert out.returncode == 0, out.stderr
    assert "f.tlog stopped: File too large" in out.stderr and "f.mcap stopped: File too large" in out.stderr
    assert json.loads((tmp_path / "m.json").read_text())["duration_s"] == pytest.approx(15.0)
    assert (tmp_path / "f.tlog").stat().st_size <= limit and (tmp_path / "f.mcap").stat().st_size <= limit
    assert read_stream(tmp_path / "f.mcap").messages


# ---- 8. SIGTERM behaves as SIGINT (row 12) ------------------------------------------------------------------------
@pytest.mark.slow
def test_sigterm_in_flight_holds_and_keeps_a_complete_log(tmp_path):
    log = tmp_path / "term.mcap"
    process = subprocess.Popen([*SLUNGLOAD, "fly", str(BASELINE), "--duration", "3600", "--quiet", "--log", str(log)],
                               cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (log.exists() and log.stat().st_size > 100_000):
            time.sleep(0.2)
        process.send_signal(signal.SIGTERM)
        _, err = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 1 and "interrupted" in err and "Traceback" not in err, err
    found = read_stream(log)
    assert found.complete
    events = [json.loads(m.data)["message"] for m in found.messages if found.channels[m.channel_id].topic == "/log"]
    assert "interrupted by SIGTERM: HOLD sent" in events, events[-5:]


def test_sigterm_reaches_the_flight_in_process(tmp_path, monkeypatch):
    """cli.run_flight: SIGTERM cancels the flight's task with its name (what the app logs), and the command
    ends as Ctrl-C ends it (KeyboardInterrupt, exit 1 "interrupted")."""
    seen: list[str] = []

    async def flight() -> None:
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            await asyncio.sleep(30)
        except asyncio.CancelledError as exc:
            seen.append(str(exc.args[0]))
            raise

    with pytest.raises(KeyboardInterrupt):
        cli.run_flight(flight())
    assert seen == ["SIGTERM"] and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
