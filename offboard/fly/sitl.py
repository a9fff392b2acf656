"""`fly --sitl` and `sitl`: the SITL bridge as its own process, and the app flying against it on loopback.

The app never loads the emulator: the bridge is always a child process (``python -m sim_bridge``).

The app listens on a free loopback port (``udpin:127.0.0.1:0``); the bridge is started with
``--connect udpout:127.0.0.1:PORT`` and the same mission file and ``--set`` overrides, so both processes fly
one mission. The bridge prints a JSON "ready" line on stdout once bound; its stderr goes to
``<log>.sitl.txt`` beside the flight log, which the user is pointed to if the bridge fails.

``gcs`` (``slungload fly --sitl --gcs URL``, ``slungload sitl --gcs URL``) opens the bridge's second endpoint
for a ground station (MAVProxy, QGroundControl) to watch the flight; see ``python -m sim_bridge``.

In lockstep both processes wait for each other's datagrams with the bounded spin of
:meth:`offboard.kernel.mavlink.endpoint.Port.spin` (``SLUNGLOAD_LOCKSTEP_SPIN_S``, default 2 ms, 0: off; the
bridge inherits the variable); in real time neither spins.
"""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

from offboard.fly import app, link
from offboard.kernel import mission as mission_mod
from offboard.kernel.errors import BadInput
from offboard.kernel.mavlink import signing
from offboard.kernel.mavlink.endpoint import spin_bound_s

BRIDGE_START_TIMEOUT_S = 60.0
LOCKSTEP_STALE_FACTOR = 3.0  # lockstep: no fresh state for this many lockstep_timeout_s before the failsafe


class SitlError(BadInput):
    """The bridge could not be started."""


def bridge_command(mission_path: str | None, overrides: list[str], *, listen: str | None = None,
                   connect: str | None = None, lockstep: bool, gcs: str | None = None) -> list[str]:
    """The command line of ``python -m sim_bridge`` flying the same mission file and overrides."""
    args = [sys.executable, "-m", "sim_bridge", *([mission_path] if mission_path else [])]
    args += ["--listen", listen] if listen else ["--connect", str(connect)]
    args += ["--gcs", gcs] if gcs else []
    args.append("--lockstep" if lockstep else "--realtime")
    for assignment in overrides:
        args += ["--set", assignment]
    return args


async def start_bridge(mission_path: str | None, overrides: list[str], port: int, lockstep: bool,
                       stderr_path: Path, gcs: str | None = None) -> asyncio.subprocess.Process:
    """Start ``python -m sim_bridge`` sending to 127.0.0.1:port; return once it is bound. If it does not start
    (a bad ``gcs`` URL, its port in use), the bridge's own error line is the reason."""
    args = bridge_command(mission_path, overrides, connect=f"udpout:127.0.0.1:{port}", lockstep=lockstep,
                          gcs=gcs)
    stderr_path.parent.mkdir(parents=True, exist_ok=True)
    with open(stderr_path, "wb") as err:
        process = await asyncio.create_subprocess_exec(*args, stdout=asyncio.subprocess.PIPE, stderr=err)
    assert process.stdout is not None, "stdout is a pipe"
    try:
        line = await asyncio.wait_for(process.stdout.readline(), BRIDGE_START_TIMEOUT_S)
    except TimeoutError:
        line = b""
    if not line.strip().startswith(b"{") or json.loads(line).get("sitl") != "ready":
        await stop_bridge(process)
        raise SitlError(_why_not_started(stderr_path))
    return process


def _why_not_started(stderr_path: Path) -> str:
    """The bridge's own error line (a bad URL, a port in use), or where to look."""
    try:
        lines = stderr_path.read_text(errors="replace").splitlines()
    except OSError:
        lines = []
    last = lines[-1].strip() if lines else ""
    if last.startswith("error: "):
        return f"the SITL bridge did not start: {last[len('error: '):]}"
    return f"the SITL bridge did not start (see {stderr_path})"


async def stop_bridge(process: asyncio.subprocess.Process) -> None:
    """SIGTERM, then SIGKILL if it lingers."""
    if process.returncode is None:
        process.terminate()
        try:
            await asyncio.wait_for(process.wait(), 5.0)
        except TimeoutError:
            process.kill()
            await process.wait()


def lockstep_stale_s(m: mission_mod.Mission) -> float:
    """The app's staleness limit in lockstep, where the wall clock is not the flight's: well above the bridge's
    run-on (``autopilot.lockstep_timeout_s``, after which it steps in real time), so that the app never gives up
    at the moment the bridge would resume; a lost datagram is re-sent within a few periods anyway."""
    return max(m.link.telemetry_timeout_s, LOCKSTEP_STALE_FACTOR * m.autopilot.lockstep_timeout_s)


async def fly_in_sitl(m: mission_mod.Mission, mission_path: str | None, overrides: list[str], *, lockstep: bool,
                      log_path: Path, quiet: bool = False,
                      live: Callable[[str, int, bytes], None] | None = None,
                      gcs: str | None = None) -> app.FlightResult:
    """Start the bridge (with a ground station's endpoint at ``gcs``), fly the mission against it over UDP, stop
    the bridge (``live``: see :func:`app.fly`)."""
    key = signing.key_of(m)  # the bridge reads the same file (it flies the same mission)
    spin_s = spin_bound_s() if lockstep else 0.0  # before anything starts: a bad value is bad input
    vehicle_link = await link.Link.open("udpin:127.0.0.1:0", m.link.system_id, m.link.component_id)
    assert vehicle_link.local is not None, "an open link is bound"
    vehicle_link.spin_s = spin_s
    vehicle_link.hold()  # what the bridge sends between its ready line and the flight's subscription
    if key is not None:
        vehicle_link.enable_signing(key)
    stderr_path = log_path.with_suffix(".sitl.txt")
    try:
        process = await start_bridge(mission_path, overrides, vehicle_link.local[1], lockstep, stderr_path, gcs)
    except SitlError:
        vehicle_link.close()
        raise
    try:
        stale = lockstep_stale_s(m) if lockstep else None
        return await app.fly(m, "", log_path=log_path, hand_back=app.HandBack.HOLD_AND_DISARM,
                             truth=app.GroundTruth.of_sitl(m), stale_after_s=stale, quiet=quiet,
                             opened=vehicle_link, live=live)
    finally:
        await stop_bridge(process)
        if stderr_path.exists() and stderr_path.stat().st_size == 0:
            stderr_path.unlink()


def serve_alone(mission_path: str | None, overrides: list[str], listen: str | None, connect: str | None,
                lockstep: bool, gcs: str | None = None) -> int:
    """`slungload sitl`: the bridge in the foreground (its output on this terminal) until Ctrl-C; its exit code."""
    args = bridge_command(mission_path, overrides, listen=listen, connect=connect, lockstep=lockstep, gcs=gcs)
    process = subprocess.Popen(args)
    try:
        return process.wait()
    except KeyboardInterrupt:  # pass it on: a SIGINT sent to this process alone did not reach the bridge
        process.send_signal(signal.SIGINT)
        return process.wait()
