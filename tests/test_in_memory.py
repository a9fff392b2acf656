"""The app's and the bridge's state machines against each other in one process, over an in-memory transport.

The real codec on both sides (every message is packed to MAVLink 2 bytes and parsed back), the real
:class:`offboard.fly.app.Flight` and the real :class:`sim_bridge.autopilot.Autopilot` (sans-IO: ``handle`` and
``tick``), with the bridge's two clocks: real time before the flight, lockstep in OFFBOARD. No sockets and no
processes, so these run in seconds; the same flights over UDP between two processes are in test_app.py.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from offboard.fly import app, link
from offboard.kernel import mission as mission_mod
from offboard.kernel.mavlink import px4
from offboard.kernel.mavlink.codec import Codec, parse_datagram
from offboard.sim import closed_loop
from sim_bridge import scenario
from sim_bridge.autopilot import Autopilot

LOCKSTEP_WAIT_S = 5.0


class MemoryBridge:
    """The emulated autopilot behind an in-memory datagram transport: what the app sends is parsed and handled at
    once; what the autopilot sends reaches the app's link on the next turn of the loop, in order."""

    def __init__(self, m: mission_mod.Mission) -> None:
        self.autopilot: Autopilot = scenario.autopilot(m)
        self.parser = Codec(255, 0)
        self.link: link.Link | None = None
        self.answering = True       # False: the bridge goes silent (a dead autopilot)
        self.received = 0
        self._waits: list[tuple[float, asyncio.Future[None]]] = []   # (flight time, its waiter): until()

    async def until(self, t_s: float) -> None:
        """Return once the flight's clock has reached t_s: the step that reaches it wakes the waiter before the
        next step, so what a test does then happens at that step on a fast machine or a slow one (a wall-clock
        poll would let the lockstep flight run on by as much as the machine does in the poll's period)."""
        if self.autopilot.time_s >= t_s:
            return
        future: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._waits.append((t_s, future))
        await future

    def _wake(self) -> None:
        t = self.autopilot.time_s
        for wait in [w for w in self._waits if t >= w[0]]:
            self._waits.remove(wait)
            if not wait[1].done():
                wait[1].set_result(None)

    # the transport the app's link writes to
    def sendto(self, data: bytes, addr: object = None) -> None:
        for msg in parse_datagram(self.parser, data).messages:
            self.received += 1
            self._deliver(self.autopilot.handle(msg))

    def close(self) -> None:
        self.answering = False

    def _deliver(self, frames: list[bytes]) -> None:
        loop = asyncio.get_running_loop()
        for frame in frames:
            if self.answering and self.link is not None:
                loop.call_soon(self.link.feed, frame)

    async def run(self) -> None:
        """The bridge's clock: a step per telemetry period of wall time, except in OFFBOARD flight, where a step
        waits for the setpoint that answers the latest state sample (lockstep), and before the flight, where a
        step comes as soon as the app has answered the latest sample (its setpoint stream before arming)."""
        ap = self.autopilot
        while self.answering:
            self._deliver(ap.tick())
            self._wake()
            if not ap.offboard_flight:
                if ap.t0_boot_ms is None:
                    await asyncio.sleep(0)  # the app's answer, if it streams, comes on this turn of the loop
                    if 0 < ap.telemetry_stamp_ms <= ap.setpoint_stamp_ms:
                        continue
                await asyncio.sleep(ap.dt)
                continue
            deadline = time.monotonic() + LOCKSTEP_WAIT_S
            while ap.awaiting_setpoint() and self.answering:
                if time.monotonic() > deadline:
                    raise AssertionError(f"lockstep: no answer to the sample of {ap.telemetry_stamp_ms} ms")
                await asyncio.sleep(0)


async def fly_in_memory(m: mission_mod.Mission, log_path: Path, during: object = None,
                        bridge: MemoryBridge | None = None,
                        live: Callable[[str, int, bytes], None] | None = None) -> tuple[app.FlightResult, MemoryBridge]:
    """Fly m in memory; ``during(bridge)`` runs alongside; ``bridge``: a MemoryBridge (subclass) of m to fly;
    ``live``: app.fly's second sink of the log's messages."""
    bridge = bridge or MemoryBridge(m)
    lk = link.Link.over(bridge, m.link.system_id, m.link.component_id)
    bridge.link = lk
    clock = asyncio.create_task(bridge.run())
    meddle = asyncio.create_task(during(bridge)) if callable(during) else None
    try:
        result = await app.fly(m, "", log_path=log_path, hand_back=app.HandBack.HOLD_AND_DISARM,
                               truth=app.GroundTruth.of_sitl(m), stale_after_s=m.autopilot.lockstep_timeout_s,
                               quiet=True, opened=lk, live=live)
    finally:
        bridge.answering = False
        for task in filter(None, (clock, meddle)):
            task.cancel()
        await asyncio.gather(clock, *filter(None, (meddle,)), return_exceptions=True)
    return result, bridge


def test_a_flight_in_memory_is_the_sampled_simulation_to_float32(tmp_path):
    """Connect, rates, arm, OFFBOARD at t = 0, 4 s of the default mission, HOLD, disarm: exit 0, and the same
    trajectory as sim --rate (the app's period and the bridge's plant in one process) to MAVLink's float32."""
    m = mission_mod.load(None, ["sim.duration_s=4.0"])
    result, bridge = asyncio.run(fly_in_memory(m, tmp_path / "f.mcap"))
    assert result.exit_code == 0 and result.failsafe is None, result.failsafe
    metrics = result.metrics
    assert metrics["duration_s"] == pytest.approx(4.0) and metrics["telemetry_gaps"] == 0
    assert not bridge.autopilot.armed and bridge.autopilot.mode_name == "HOLD"
    sim = closed_loop.simulate_sampled(m, m.link.rate_hz)
    assert metrics["final_error_m"] == pytest.approx(float(sim.error_m[-1]), rel=1e-4, abs=1e-6)
    for k, name in enumerate(("d_T", "D_T", "d_tau", "D_tau")):
        np.testing.assert_allclose(metrics[name], sim.xi[-1, 3 * k:3 * k + 3], atol=1e-5)


@pytest.mark.slow
def test_the_autopilot_going_silent_in_flight_is_a_failsafe(tmp_path):
    async def silence(bridge: MemoryBridge) -> None:
        await bridge.until(1.0)
        bridge.answering = False

    m = mission_mod.load(None, ["sim.duration_s=5.0"])
    result, _ = asyncio.run(fly_in_memory(m, tmp_path / "f.mcap", silence))
    assert result.exit_code == 3 and "no fresh vehicle or load state" in str(result.failsafe)
    assert 0.9 < result.metrics["duration_s"] < 1.2


def test_the_autopilot_leaving_offboard_is_a_failsafe(tmp_path):
    async def take_over(bridge: MemoryBridge) -> None:   # a ground station switches to HOLD at t = 1 s
        await bridge.until(1.0)
        station = Codec(255, 190)
        bridge.sendto(station.frame(mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *px4.MODE_HOLD,
            0, 0, 0, 0)))

    # The app learns of the mode at the next HEARTBEAT (1 Hz); until then the law's force grows against the hold
    # controller, and with the default thrust the setpoint guard would refuse it first (also exit 3).
    m = mission_mod.load(None, ["sim.duration_s=5.0", "vehicle.max_thrust_n=[200, 200, 200]"])
    result, _ = asyncio.run(fly_in_memory(m, tmp_path / "f.mcap", take_over))
    assert result.exit_code == 3 and "left OFFBOARD" in str(result.failsafe)
