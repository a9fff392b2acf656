"""Codec.frame of Fields (the app's setpoint of every step) from one codec over many frames against pymavlink's own
pack: through the sequence number's wrap, payloads truncated to every length, and the sender's ids changed between
frames."""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as stock

from offboard.kernel.mavlink import codec

SAT = codec.FAST_TYPES[stock.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET]


def reference(c: codec.Codec, values: tuple[float | int, ...]) -> bytes:
    """pymavlink's pack of the message with these values from a stock codec in c's state."""
    ref = stock.MAVLink(None, srcSystem=c.srcSystem, srcComponent=c.srcComponent)
    ref.seq = c.seq
    return bytes(codec.SetAttitudeTargetThrustBody(**SAT.named(values)).pack(ref))


def test_fields_frames_from_one_codec_are_pymavlinks_bytes(rng: np.random.Generator) -> None:
    c = codec.Codec(1, 191)
    for k in range(600):
        floats = rng.normal(size=11).astype(np.float32).astype(float)
        zeros = int(rng.integers(0, 12))  # trailing zeros of the payload: MAVLink 2 truncates them
        if zeros:
            floats[-zeros:] = 0.0
        q, rates, thrust, body = floats[0:4], floats[4:7], floats[7], floats[8:11]
        values = (int(rng.integers(0, 2**32)), *q, *rates, float(thrust), 1, 1, 39, *body)
        if k == 300:
            c.srcSystem, c.srcComponent = 7, 3  # the frames take the ids as they are now
        expected, seq = reference(c, values), c.seq
        assert c.frame(codec.Fields(codec.SetAttitudeTargetThrustBody, values)) == expected
        assert c.seq == (seq + 1) % 256
