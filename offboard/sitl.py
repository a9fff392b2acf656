"""`fly --sitl` and `sitl`: the SITL bridge as its own process on loopback, and the app flying against it.

The app listens on a free loopback port (``udpin:127.0.0.1:0``); the bridge is started with
``--connect udpout:127.0.0.1:PORT`` and the same mission file and ``--set`` overrides, so both processes fly
one mission. The bridge prints a JSON "ready" line on stdout once bound; its stderr goes to
``<log>.sitl.txt`` beside the flight log, which the user is pointed to if the bridge fails.
"""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

from offboard import app, link
from offboard import mission as mission_mod

BRIDGE_START_TIMEOUT_S = 60.0


class SitlError(RuntimeError):
    """The bridge could not be started."""


async def start_bridge(mission_path: str | None, overrides: list[str], port: int, lockstep: bool,
                       stderr_path: Path) -> asyncio.subprocess.Process:
    """Start ``python -m sim_bridge`` sending to 127.0.0.1:port; return once it is bound."""
    args = [sys.executable, "-m", "sim_bridge", *([mission_path] if mission_path else []),
            "--connect", f"udpout:127.0.0.1:{port}", "--lockstep" if lockstep else "--realtime"]
    for assignment in overrides:
        args += ["--set", assignment]
    stderr_path.parent.mkdir(parents=True, exist_ok=True)
    with open(stderr_path, "wb") as err:
        process = await asyncio.create_subprocess_exec(*args, stdout=asyncio.subprocess.PIPE, stderr=err)
    try:
        line = await asyncio.wait_for(process.stdout.readline(), BRIDGE_START_TIMEOUT_S)
    except TimeoutError:
        line = b""
    if not line.strip().startswith(b"{") or json.loads(line).get("sitl") != "ready":
        await stop_bridge(process)
        raise SitlError(f"the SITL bridge did not start (see {stderr_path})")
    return process


async def stop_bridge(process: asyncio.subprocess.Process) -> None:
    """SIGTERM, then SIGKILL if it lingers."""
    if process.returncode is None:
        process.terminate()
        try:
            await asyncio.wait_for(process.wait(), 5.0)
        except TimeoutError:
            process.kill()
            await process.wait()


async def fly_in_sitl(m: mission_mod.Mission, mission_path: str | None, overrides: list[str], *, lockstep: bool,
                      log_path: Path, quiet: bool = False) -> app.FlightResult:
    """Start the bridge, fly the mission against it over UDP, stop the bridge."""
    vehicle_link = await link.Link.open("udpin:127.0.0.1:0", m.link.system_id, m.link.component_id)
    stderr_path = log_path.with_suffix(".sitl.txt")
    try:
        process = await start_bridge(mission_path, overrides, vehicle_link.local[1], lockstep, stderr_path)
    except SitlError:
        vehicle_link.close()
        raise
    try:
        return await app.fly(m, "", log_path=log_path, lockstep=lockstep, sitl=True, quiet=quiet,
                             opened=vehicle_link)
    finally:
        await stop_bridge(process)
        if stderr_path.exists() and stderr_path.stat().st_size == 0:
            stderr_path.unlink()


async def serve_alone(m: mission_mod.Mission, listen: str | None, connect: str | None, lockstep: bool) -> int:
    """`slungload sitl`: the bridge in this process until Ctrl-C."""
    from sim_bridge.server import print_ready, serve

    ready = print_ready({"remote": connect, "lockstep": lockstep, "system_id": m.autopilot.system_id,
                         "load_component_id": m.autopilot.load_component_id})
    summary = await serve(m, listen, connect, lockstep, None, ready)
    print(json.dumps(summary), flush=True)
    return 0


def summary_figure(log_path: Path) -> Path | None:
    """The one-page review figure beside a flight log (None when the log has no flight in it)."""
    from offboard import review
    from offboard.log import LogError

    try:
        data = review.load(log_path)
        return review.summary(data, log_path.with_suffix(".png"))
    except (LogError, ValueError):
        return None
