"""Benchmark of the flight-log writer: microseconds per record (one control period), bytes per second.

    .venv/bin/python tools/bench_log.py [--records N] [--rate HZ]

Writes a log of N records of a hovering, taut slung load with every optional channel filled, and prints
the mean and the 99th percentile of the time one ``FlightLog.record`` call takes, the time per chunk
finish, and the file size per second of flight.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from offboard.log.schema import LinkHealth, LogSample
from offboard.log.writer import FlightLog


def make_samples(count: int, rate_hz: float, rng: np.random.Generator) -> list[LogSample]:
    """Hover at 1 m with small noise, every optional field given."""
    samples = []
    for k in range(count):
        t = k / rate_hz
        p = np.array([0.0, 0.0, 1.0]) + 0.01 * rng.standard_normal(3)
        z = np.concatenate([p, p + [0.0, 0.0, 1.1], 0.01 * rng.standard_normal(6)])
        jet = np.zeros((6, 3))
        jet[0] = [0.0, 0.0, 1.0]
        samples.append(LogSample(
            t=t, z=z, p_star=jet, u_enu=np.array([0.0, 0.0, 14.7]) + rng.standard_normal(3), xi=rng.standard_normal(12),
            setpoint_ned=rng.standard_normal(3), d_true=np.ones(3), D_true=np.ones(3), tension_true=3.9,
            tension_predicted=3.9, v6=1e-3, link=LinkHealth(rx=2 * k, tx=k, setpoints_sent=k, telemetry_gaps=0,
                                                            telemetry_age_s=0.004, loop_period_s=1 / rate_hz)))
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=15000)
    parser.add_argument("--rate", type=float, default=250.0)
    args = parser.parse_args()
    samples = make_samples(args.records, args.rate, np.random.default_rng(0))
    costs = np.empty(len(samples))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        with FlightLog.open(path, {"name": "bench"}, desired_path_m=np.zeros((200, 3))) as log:
            for k, sample in enumerate(samples):
                start = time.perf_counter()
                log.record(sample)
                costs[k] = time.perf_counter() - start
        size = path.stat().st_size
    flight_s = args.records / args.rate
    print(f"records: {args.records} at {args.rate:g} Hz ({flight_s:g} s of flight)")
    print(f"record(): mean {1e6 * costs.mean():.1f} us, median {1e6 * np.median(costs):.1f} us, "
          f"p99 {1e6 * np.percentile(costs, 99):.1f} us, max {1e6 * costs.max():.0f} us")
    print(f"share of one control period at {args.rate:g} Hz: {100 * costs.mean() * args.rate:.1f} %")
    print(f"file: {size / 1e6:.2f} MB, {size / flight_s / 1e3:.1f} kB per second of flight")


if __name__ == "__main__":
    main()
