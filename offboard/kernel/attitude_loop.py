"""PX4's attitude P loop, inverted: the attitude setpoint whose body-rate setpoint is a wanted one
(docs/inner_loop.md, section 10).

PX4's attitude controller (mc_att_control's AttitudeControl) maps the attitude q and the setpoint q_sp to a
body-rate setpoint: it first turns q's thrust axis onto q_sp's along the shortest arc (the reduced attitude
q_red), keeps only the fraction MC_YAW_WEIGHT of the yaw rotation from q_red to q_sp, and takes the error
quaternion q_e = q^-1 q_t of the attitude q_t so mixed (its scalar part >= 0); the rate setpoint is
2 Im(q_e) times (MC_ROLL_P, MC_PITCH_P, MC_YAW_P / MC_YAW_WEIGHT). The map is algebraic in q_sp, and this module
inverts it:

* the wanted rates omega give Im(q_e) = omega / (2 K), K the gains above, and Re(q_e) = sqrt(1 - |Im(q_e)|^2);
* q_t = q q_e; in body axes q_e is a swing (about a horizontal axis, the reduced attitude's turn) times a twist
  about body z by phi = 2 atan2(q_e,z, q_e,w) (the swing-twist decomposition: the reduced attitude of q_t is
  q times the swing, whose thrust axis is q_t's);
* PX4 keeps the fraction yaw_w of the setpoint's twist, so the setpoint's twist is phi / yaw_w: q_sp = q q_e
  twist(phi (1 / yaw_w - 1)).

The inverse exists where |Im(q_e)| < 1 and |phi| / yaw_w < pi (the twist a setpoint's canonical quaternion can
carry). Beyond, the wanted rates are scaled down along their direction into the domain (an error rotation of at
most :data:`MAX_ERROR_RAD`, the twist within a hair of pi), and the rates asked for are returned with the
setpoint. Below PX4's yaw weight threshold the yaw error is not acted on: the yaw rate cannot be asked for and
is zero. No yaw-rate feed-forward is assumed (the setpoint carries no body rates).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from offboard.kernel.frames import Array, quat_multiply

# How often the autopilot runs its attitude loop inside a held setpoint, Hz: the bridge's emulated rate loop
# (sim_bridge.vehicle.RATE_LOOP_HZ, a test checks they agree); PX4 runs it on each attitude estimate.
ATTITUDE_LOOP_HZ = 1000.0
# PX4 divides MC_YAW_P by the yaw weight, and acts on the yaw error, only above this weight.
YAW_WEIGHT_MIN = 1e-4
# The largest rotation of the error quaternion the inverse asks for: far from the half turn, where PX4 leaves
# the reduced attitude for the full one.
MAX_ERROR_RAD = 5.0 * math.pi / 6.0
# The setpoint's twist stays this fraction below a half turn (at the half turn its quaternion's sign is free).
TWIST_MARGIN = 1e-4
# Halvings of the rates' scale that keep a setpoint within the tilt limit (attitude_within_tilt): 2^-30 of it.
TILT_BISECTIONS = 30


def tilt_rad(q_frd_to_ned: Array) -> float:
    """The angle between the body z axis of the attitude q (FRD -> NED) and NED down: its tilt from level."""
    w, x, y, z = (float(c) for c in q_frd_to_ned)
    cos = 1.0 - 2.0 * (x * x + y * y) / (w * w + x * x + y * y + z * z)
    return math.acos(max(-1.0, min(1.0, cos)))


def attitude_within_tilt(q_frd_to_ned: Array, rates_frd_rad_s: Array, p_gains: Sequence[float], yaw_weight: float,
                         max_tilt_rad: float) -> tuple[Array, Array]:
    """:func:`attitude_for_rates`, with the setpoint's tilt at most ``max_tilt_rad``: the attitude sent leads the
    vehicle's by the error the P loop acts on, so a fast turn asked for near the limit would send an attitude beyond
    it (the setpoint guard refuses it). There the wanted rates are scaled down along their direction, by bisection,
    to the largest fraction whose setpoint keeps the limit, and the rates so asked for are returned. A vehicle
    already beyond the limit gets the setpoint of the wanted rates (the guard's to refuse)."""
    q_sp, asked = attitude_for_rates(q_frd_to_ned, rates_frd_rad_s, p_gains, yaw_weight)
    if tilt_rad(q_sp) <= max_tilt_rad or tilt_rad(q_frd_to_ned) >= max_tilt_rad:
        return q_sp, asked
    wanted = np.asarray(rates_frd_rad_s, dtype=float)
    keeps, breaks = 0.0, 1.0
    for _ in range(TILT_BISECTIONS):
        middle = 0.5 * (keeps + breaks)
        q_mid, _ = attitude_for_rates(q_frd_to_ned, middle * wanted, p_gains, yaw_weight)
        keeps, breaks = (middle, breaks) if tilt_rad(q_mid) <= max_tilt_rad else (keeps, middle)
    return attitude_for_rates(q_frd_to_ned, keeps * wanted, p_gains, yaw_weight)


def attitude_for_rates(q_frd_to_ned: Array, rates_frd_rad_s: Array, p_gains: Sequence[float],
                       yaw_weight: float) -> tuple[Array, Array]:
    """(q_sp, rates): the attitude setpoint (FRD -> NED quaternion, w >= 0) whose PX4 rate setpoint at the attitude
    q is ``rates`` (FRD, rad/s), and those rates: the wanted ones, or, outside the inverse's domain, the wanted ones
    scaled down to it (zero yaw rate where the yaw weight is below :data:`YAW_WEIGHT_MIN`). ``p_gains``:
    (MC_ROLL_P, MC_PITCH_P, MC_YAW_P), 1/s; ``yaw_weight``: MC_YAW_WEIGHT."""
    q = np.asarray(q_frd_to_ned, dtype=float)
    q = q / np.linalg.norm(q)
    weight = min(max(float(yaw_weight), 0.0), 1.0)
    on_yaw = weight > YAW_WEIGHT_MIN
    k = np.array(p_gains, dtype=float)
    wanted = np.array(rates_frd_rad_s, dtype=float)
    if on_yaw:
        k[2] /= weight
    else:
        wanted[2] = 0.0
    v = wanted / (2.0 * k)
    size2 = float(v @ v)
    largest = math.sin(MAX_ERROR_RAD / 2.0)
    scale = 1.0 if size2 <= largest * largest else largest / math.sqrt(size2)
    if on_yaw and weight < 1.0 and v[2] != 0.0:
        # |phi| < weight pi  <=>  |scale v_z| < t sqrt(1 - scale^2 |v|^2), t = tan(weight pi / 2)
        t = math.tan(weight * math.pi / 2.0) * (1.0 - TWIST_MARGIN)
        scale = min(scale, t / math.sqrt(float(v[2]) ** 2 + t * t * size2))
    v = scale * v
    w = math.sqrt(max(0.0, 1.0 - float(v @ v)))
    q_sp = quat_multiply(q, np.array([w, v[0], v[1], v[2]]))
    if on_yaw and weight < 1.0:
        half = math.atan2(float(v[2]), w) * (1.0 / weight - 1.0)   # half of phi (1 / weight - 1)
        q_sp = quat_multiply(q_sp, np.array([math.cos(half), 0.0, 0.0, math.sin(half)]))
    q_sp = q_sp / np.linalg.norm(q_sp)
    return (q_sp if q_sp[0] >= 0 else -q_sp), 2.0 * k * v


def mean_run_time(dt: float, loop_hz: float = ATTITUDE_LOOP_HZ) -> float:
    """The mean time (s, from the period's start) of the attitude loop's runs over a setpoint held for dt: n =
    ceil(dt loop_hz) runs at 0, dt/n, .., (n - 1) dt/n (the bridge's sub-steps), so (n - 1) dt / (2 n). PX4's rate
    setpoint is then, to second order in dt, the map of the attitude at that time: its mean over the period."""
    n = max(1, math.ceil(dt * loop_hz - 1e-9))
    return 0.5 * (n - 1) * dt / n
