"""Benchmark of the bridge's physics: microseconds per 4 ms plant step (250 Hz), with each wind model.

Run: ``.venv/bin/python tools/bench_plant.py [--steps N]``. Prints one line per case; the bridge's budget
for the physics is well under 200 us per step (20x real time at 250 Hz including MAVLink encoding).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from offboard.kernel import mission as mission_mod
from sim_bridge import scenario
from sim_bridge import wind as wind_mod
from sim_bridge.plant import Plant, PlantParams

DT = 1.0 / 250.0


def force(t: float) -> np.ndarray:
    """A varying force that keeps the cable taut (about the hover force plus a few newtons)."""
    return np.array([2.0 * math.sin(0.9 * t), 1.5 * math.sin(1.7 * t), 14.7 + 2.0 * math.cos(1.1 * t)])


def run(plant: Plant, wind: wind_mod.WindModel, steps: int, command: "np.ndarray | None" = None) -> float:
    """Microseconds per step of `steps` plant steps (wind evaluated once per step, as the bridge does)."""
    plant.reset((0.0, 0.0, 0.0), (0.3, 0.0, math.sqrt(1.1**2 - 0.09)))
    start = time.perf_counter()
    for k in range(steps):
        t = k * DT
        w, W = wind.forces(t)
        plant.step(DT, force(t) if command is None else command, w, W)
    return (time.perf_counter() - start) / steps * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=15000, help="plant steps per case (15000 = 60 s)")
    steps = parser.parse_args().steps
    base = mission_mod.load(None)
    params = scenario.plant_params(base)
    winds = {name: scenario.wind(mission_mod.load(None, [f"wind.model={name}"]))
             for name in ("constant", "sinusoidal", "dryden")}
    cases = [
        ("taut, constant wind", Plant(params), winds["constant"], None),
        ("taut, sinusoidal wind", Plant(params), winds["sinusoidal"], None),
        ("taut, Dryden wind", Plant(params), winds["dryden"], None),
        ("taut, lag 0.05 s, limit 30 N", Plant(PlantParams(1.1, 0.4, 1.1, max_force_n=30.0,
                                                           actuator_time_constant_s=0.05)),
         winds["constant"], None),
        ("rigid model", Plant(PlantParams(1.1, 0.4, 1.1, cable_model="rigid")), winds["constant"], None),
    ]
    for name, plant, wind, command in cases:
        us = run(plant, wind, steps, command)
        print(f"{name:32s} {us:8.1f} us/step  ({DT * 1e6 / us:6.0f}x real time), slack {plant.slack_time_s:.3f} s")
    slack = Plant(params)
    us = run(slack, winds["constant"], min(steps, 500), np.array([0.0, 0.0, -3.0]))
    print(f"{'slack (free fall, events)':32s} {us:8.1f} us/step  ({DT * 1e6 / us:6.0f}x real time), "
          f"slack {slack.slack_time_s:.3f} s")
    wind = winds["dryden"]
    start = time.perf_counter()
    for k in range(steps):
        wind.forces(k * DT)
    print(f"{'Dryden forces(t) alone':32s} {(time.perf_counter() - start) / steps * 1e6:8.1f} us/call")


if __name__ == "__main__":
    main()
