"""The offline loop's per-period setpoint on plain floats against the numpy path it replaces, bit for bit."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from offboard.kernel import frames
from offboard.kernel.mavlink import setpoints


def bits(values: list[float] | tuple[float, ...]) -> bytes:
    """The float64 bytes of the values (a signed zero differs from the other)."""
    return struct.pack(f"<{len(values)}d", *values)


@pytest.mark.parametrize("seed", range(3))
def test_level_frame_gives_the_bits_of_numpys_matrix_products(seed: int) -> None:
    """LevelFrame.normalised: the bits, signs of zeros included, of frames.enu_to_ned and of frames.ned_to_frd
    followed by the division by the thrust limits, on random forces (some axes exactly +0.0 or -0.0, some
    forces all zeros) at random and at round headings."""
    rng = np.random.default_rng(seed)
    for trial in range(500):
        yaw = float(rng.choice([0.0, 90.0, -45.0, 180.0])) if trial % 3 == 0 else float(rng.uniform(-360.0, 360.0))
        limits = tuple(float(v) for v in rng.uniform(5.0, 50.0, 3))
        force = rng.normal(0.0, 20.0, 3) * (4.0 if trial % 4 == 0 else 1.0)
        zeros = rng.random(3) < (1.0 if trial % 10 == 0 else 0.3)
        force[zeros] = rng.choice([0.0, -0.0], size=int(zeros.sum()))
        ned, thrust_body = setpoints.level_frame(yaw, limits).normalised(force)
        expected_ned = frames.enu_to_ned(force)
        expected = frames.ned_to_frd(expected_ned, setpoints.level_attitude(yaw)) / np.asarray(limits)
        assert bits(ned) == bits(expected_ned.tolist())
        assert bits(thrust_body) == bits(expected.tolist())
