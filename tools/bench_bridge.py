"""Benchmark of the SITL bridge in lockstep at 250 Hz: its real-time factor and its memory over 10 minutes.

The bridge's own stepping loop is timed: each step is the autopilot and plant step with the encoding of
its telemetry (``Bridge.step``), then the decoding and handling of the setpoint that answers it
(``Bridge._parse``). The peer answers at once, in the same process, and its work (decoding the telemetry,
building the setpoint) is not counted; neither are the socket calls. The memory run flies 10 minutes of
simulated time and samples the resident set size and the number of live Python objects each minute.

    python tools/bench_bridge.py [--seconds 60] [--memory-minutes 10] [--mission PATH]

Prints the figures; exits 0.
"""

from __future__ import annotations

import argparse
import gc
import os
import time

import numpy as np

from offboard.fly import link
from offboard.kernel.mavlink import codec, setpoints
from pymavlink.dialects.v20 import common as mavlink
from offboard.kernel.mission import Mission, load
from sim_bridge.server import Bridge

MAV = mavlink


class Harness:
    """A bridge without sockets (frames captured) and a peer that answers each telemetry sample at once."""

    def __init__(self, mission: Mission) -> None:
        self.mission = mission
        self.bridge = Bridge(mission, "udpin:127.0.0.1:0", None, lockstep=True)
        self.out: list[bytes] = []
        self.datagrams = 0
        self.bridge._outgoing = self.capture  # type: ignore[attr-defined]  (no socket: capture the datagrams)
        self.peer = codec.Codec(1, 191)
        self.hover = (mission.vehicle.mass_kg + mission.load.mass_kg) * 9.81 * np.array([0.0, 0.0, 1.0]) \
            - np.array(mission.wind.vehicle_force_n) - np.array(mission.wind.load_force_n)
        self.bridge_s = 0.0

    def capture(self, data: bytes) -> None:
        self.out.append(data)
        self.datagrams += 1

    def answer(self) -> bytes | None:
        """The peer: decode the step's datagrams, answer the latest vehicle stamp with a setpoint."""
        stamp = None
        for data in self.out:
            for msg in self.peer.parse_buffer(data) or []:
                if msg.get_type() == "LOCAL_POSITION_NED":
                    stamp = msg.time_boot_ms
        self.out.clear()
        if stamp is None:
            return None
        sp, _ = setpoints.output_mode(self.mission).setpoint(self.hover, stamp, (1, 1))
        return sp.pack(self.peer)

    def command(self, command: int, *params: float) -> None:
        values = list(params) + [0.0] * (7 - len(params))
        self.bridge._parse(MAV.MAVLink_command_long_message(1, 1, command, 0, *values).pack(self.peer))
        self.out.clear()

    def take_off(self) -> None:
        """Stream, arm, OFFBOARD: the flight starts (t = 0)."""
        for _ in range(5):
            self.cycle()
        self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        self.command(MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        while not self.bridge.autopilot.flying:
            self.cycle()
        self.bridge_s = 0.0

    def cycle(self) -> None:
        """One lockstep step: the bridge steps, the peer answers, the bridge takes the answer."""
        t = time.perf_counter()
        self.bridge.step()
        self.bridge_s += time.perf_counter() - t
        reply = self.answer()
        if reply is not None:
            t = time.perf_counter()
            self.bridge._parse(reply)
            self.bridge_s += time.perf_counter() - t
        if self.bridge.autopilot.awaiting_setpoint():
            raise RuntimeError("the answer did not release the lockstep gate")


def rss_mb() -> float:
    with open(f"/proc/{os.getpid()}/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds of the timing run")
    parser.add_argument("--memory-minutes", type=float, default=10.0, help="simulated minutes of the memory run")
    parser.add_argument("--mission", default=None, help="mission TOML (default: the embedded default)")
    args = parser.parse_args()
    mission = load(args.mission, ["autopilot.telemetry_hz=250.0"])

    harness = Harness(mission)
    harness.take_off()
    steps = round(args.seconds * mission.autopilot.telemetry_hz)
    wall = time.perf_counter()
    for _ in range(steps):
        harness.cycle()
    wall = time.perf_counter() - wall
    sim_s = harness.bridge.autopilot.time_s
    print(f"lockstep at {mission.autopilot.telemetry_hz:g} Hz, {sim_s:.1f} s simulated ({steps} steps)")
    print(f"  bridge stepping loop: {harness.bridge_s:.2f} s, {1e6 * harness.bridge_s / steps:.0f} us/step, "
          f"real-time factor {sim_s / harness.bridge_s:.1f}x (target >= 20x)")
    print(f"  with the in-process peer: {wall:.2f} s, real-time factor {sim_s / wall:.1f}x")
    print(f"  datagrams out {harness.datagrams}, messages in {harness.bridge.stats.rx}, "
          f"drops {harness.bridge.stats.drops}")

    harness = Harness(mission)
    harness.take_off()
    per_minute = round(60 * mission.autopilot.telemetry_hz)
    print(f"memory over {args.memory_minutes:g} simulated minutes (RSS MB, live objects):")
    samples = []
    for minute in range(int(args.memory_minutes) + 1):
        if minute:
            for _ in range(per_minute):
                harness.cycle()
        gc.collect()
        samples.append((rss_mb(), len(gc.get_objects())))
        print(f"  t = {minute:2d} min: {samples[-1][0]:7.1f} MB, {samples[-1][1]} objects")
    if len(samples) > 2:
        growth = samples[-1][0] - samples[1][0]
        print(f"  growth from minute 1 to the end: {growth:+.1f} MB, {samples[-1][1] - samples[1][1]:+d} objects")
    print(udp_figures(args.mission, min(args.seconds, 20.0)))


def udp_figures(mission_path: str | None, seconds: float) -> str:
    """Two processes over loopback UDP: the bridge (lockstep) and a peer answering each sample at once."""
    import asyncio
    import json
    import subprocess
    import sys

    async def fly() -> str:
        args = [sys.executable, "-m", "sim_bridge"] + ([mission_path] if mission_path else []) + [
            "--listen", "udpin:127.0.0.1:0", "--lockstep", "--duration", str(seconds),
            "--set", "autopilot.telemetry_hz=250.0"]
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True)
        try:
            port = int(json.loads(proc.stdout.readline())["local"].rsplit(":", 1)[1])  # type: ignore[union-attr]
            mission = load(mission_path)
            hover = (mission.vehicle.mass_kg + mission.load.mass_kg) * 9.81 * np.array([0.0, 0.0, 1.0]) \
                - np.array(mission.wind.vehicle_force_n) - np.array(mission.wind.load_force_n)
            lk = await link.Link.open(f"udpout:127.0.0.1:{port}", 1, 191)
            output = setpoints.output_mode(mission)
            lk.subscribe(lambda m: lk.send(output.setpoint(hover, m.time_boot_ms, (1, 1))[0])
                         if m.get_type() == "LOCAL_POSITION_NED" else None)
            lk.send(link.heartbeat_onboard())
            await asyncio.sleep(0.3)
            await lk.command_long(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            await lk.command_long(1, 1, MAV.MAV_CMD_DO_SET_MODE, MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
            wall = time.perf_counter()
            loop = asyncio.get_running_loop()
            summary = json.loads(await loop.run_in_executor(None, proc.stdout.readline))  # type: ignore[union-attr]
            wall = time.perf_counter() - wall
            lk.close()
            return (f"two processes over loopback UDP, lockstep, a peer answering at once: "
                    f"{summary['flight_time_s']:.1f} s simulated in {wall:.2f} s wall, "
                    f"real-time factor {summary['flight_time_s'] / wall:.1f}x, "
                    f"lockstep timeouts {summary['lockstep_timeouts']}")
        finally:
            proc.terminate()
            proc.wait(10)

    return asyncio.run(fly())


if __name__ == "__main__":
    main()
