"""The flight log's messages: each message a plain dict (its builder below names its fields once), written as
JSON by orjson.

A record of a control period holds ~80 numbers, and what the record costs is turning them into text: orjson
writes each float as its shortest text that reads back as the same float (what ``json.dumps`` writes, in the
same few microseconds that the standard library spends on three numbers), and NaN and infinities as null (JSON has
neither). numpy arrays and scalars are taken as they are.
"""

from __future__ import annotations

from typing import Any

import orjson

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def encode(message: Any) -> bytes:
    """JSON bytes of a message; NaN and infinities (not JSON) become null."""
    return orjson.dumps(message, option=_OPTIONS)


# --------------------------------------------------------------------------------------------- the messages

def state(t: Any, wall_s: Any, z: list[Any]) -> dict[str, Any]:
    """/state: z = (p, P, v, V)."""
    return {"t": t, "wall_s": wall_s, "p": z[0:3], "P": z[3:6], "v": z[6:9], "V": z[9:12]}


def desired(t: Any, p_star: Any, jet: Any, error: Any, error_m: Any) -> dict[str, Any]:
    """/desired: the jet, its first row p_*, the load's error and its norm."""
    return {"t": t, "p_star": p_star, "jet": jet, "error_enu_m": error, "error_m": error_m}


def control(t: Any, u: Any, output: Any, setpoint_ned: Any, thrust_body_frd: Any) -> dict[str, Any]:
    """/control: the force and the setpoint as sent."""
    return {"t": t, "u_enu_n": u, "output": output, "setpoint_ned": setpoint_ned, "thrust_body_frd": thrust_body_frd}


def estimates(t: Any, xi: list[Any], d_true: Any, D_true: Any) -> dict[str, Any]:  # noqa: N803 - the paper's D
    """/estimates: xi = (d_T, D_T, d_tau, D_tau) and the truth."""
    return {"t": t, "d_T": xi[0:3], "D_T": xi[3:6], "d_tau": xi[6:9], "D_tau": xi[9:12], "d_true": d_true,
            "D_true": D_true}


def tension(t: Any, true_n: Any, slack: Any, predicted_n: Any) -> dict[str, Any]:
    """/tension."""
    return {"t": t, "true_n": true_n, "slack": slack, "predicted_n": predicted_n}


def lyapunov(t: Any, v6: Any) -> dict[str, Any]:
    """/lyapunov."""
    return {"t": t, "V6": v6}


def link(t: Any, rx: Any, tx: Any, sent: Any, age: Any, drops: Any, gaps: Any, period: Any,
         failsafe: Any) -> dict[str, Any]:
    """/link: the link counters and health."""
    return {"t": t, "rx": rx, "tx": tx, "setpoints_sent": sent, "telemetry_age_s": age, "drops": drops,
            "telemetry_gaps": gaps, "loop_period_s": period, "failsafe": failsafe}
