"""Synthetic but physically shaped flights for the log, review and metrics tests (no controller needed).

The desired load path is a circle with exact derivatives; the load converges to it from an offset with
a decaying, turning error; the vehicle hangs one cable length above the load along the direction of the
cable force m (p'' + g e3) - w (so the cable is taut), with a short episode of negative tension; the
estimates converge to the true disturbances of (11); link counters behave as an app's would.
"""

from __future__ import annotations

import numpy as np

from offboard.kernel.frames import enu_to_ned
from offboard.log.schema import LinkHealth, LogSample
from offboard.kernel.model import E3, Params, disturbances

PARAMS = Params(vehicle_mass_kg=1.1, load_mass_kg=0.4, cable_length_m=1.1)
W_LOAD = np.array([0.2774687, 0.0, -0.2774687])
W_VEHICLE = np.array([0.7194, 0.7194, 0.3597])
RADIUS, HEIGHT, OMEGA = 2.0, 0.5, 2 * np.pi / 12.0
SLACK_WINDOW_S = (3.0, 3.2)
MISSION_TABLE = {
    "name": "synthetic",
    "vehicle": {"mass_kg": 1.1, "output": "acceleration"},
    "load": {"mass_kg": 0.4, "cable_length_m": 1.1},
    "wind": {"model": "constant", "vehicle_force_n": W_VEHICLE.tolist(), "load_force_n": W_LOAD.tolist()},
    "trajectory": {"kind": "circle", "period_s": 12.0, "radius_m": RADIUS, "height_m": HEIGHT,
                   "tilt_deg": [0.0, 0.0]},
    "sim": {"duration_s": 30.0},
}


def circle_jet(t: np.ndarray, order: int = 5) -> np.ndarray:
    """(order+1, N, 3): p_* = r (cos wt, sin wt, 0) + h e3 and its derivatives, exactly."""
    rows = []
    for k in range(order + 1):
        c, s = np.cos(OMEGA * t + k * np.pi / 2), np.sin(OMEGA * t + k * np.pi / 2)
        row = RADIUS * OMEGA**k * np.stack([c, s, np.zeros_like(t)], axis=-1)
        if k == 0:
            row = row + HEIGHT * E3
        rows.append(row)
    return np.stack(rows)


def _error(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The load's error p - p_* and its first two derivatives, in the horizontal plane the complex
    number (e0x + i e0y) exp(lam t), lam = -1/tau + i c (a decaying, turning offset); vertically e0z exp(-t/tau).
    (The same formula before t = 0, so that the samples stay smooth.)"""
    e0, tau, c = np.array([1.5, -1.0, 0.8]), 5.0, 0.7
    lam = -1.0 / tau + 1j * c
    rows = []
    for k in range(3):
        planar = lam**k * (e0[0] + 1j * e0[1]) * np.exp(lam * t)
        vertical = (-1.0 / tau) ** k * e0[2] * np.exp(-t / tau)
        rows.append(np.column_stack([planar.real, planar.imag, vertical]))
    return rows[0], rows[1], rows[2]


def flight(duration_s: float = 30.0, rate_hz: float = 250.0, *, rng: np.random.Generator, t_start: float = -0.2,
           link: bool = True, failsafe_at: float | None = None) -> list[LogSample]:
    """The samples of one synthetic flight, from t_start (< 0: records before OFFBOARD) to duration_s."""
    t = np.arange(round(t_start * rate_hz), round(duration_s * rate_hz) + 1) / rate_hz
    jet = circle_jet(t)
    error, error_v, error_a = _error(t)
    p, v, a = jet[0] + error, jet[1] + error_v, jet[2] + error_a
    cable = PARAMS.m * (a + PARAMS.g * E3) - W_LOAD
    tension = np.linalg.norm(cable, axis=1)
    n = cable / tension[:, None]
    P = p + PARAMS.l * n
    V = np.gradient(P, t, axis=0)
    A = np.gradient(V, t, axis=0)
    u = PARAMS.M * (A + PARAMS.g * E3) + tension[:, None] * n - W_VEHICLE
    p = p + 1e-4 * rng.standard_normal(p.shape)  # measurement noise, after the physics
    slack = (t >= SLACK_WINDOW_S[0]) & (t < SLACK_WINDOW_S[1])
    tension = np.where(slack, -0.05, tension)
    d, D = disturbances(PARAMS, W_LOAD, W_VEHICLE)
    conv = (1 - np.exp(-np.clip(t, 0, None) / 4.0))[:, None]
    xi = np.concatenate([d * conv, D * conv, 0.8 * d * conv, 0.5 * D * conv], axis=1)
    periods = 1.0 / rate_hz + 2e-4 * rng.standard_normal(t.size)
    gaps = np.cumsum((t >= 10.0) & (np.roll(t, 1) < 10.0))
    samples = []
    for k, tk in enumerate(t):
        health = None
        if link:
            reason = "link lost" if failsafe_at is not None and tk >= failsafe_at else None
            health = LinkHealth(rx=2 * k + 100, tx=k + 60, setpoints_sent=k + 50, telemetry_gaps=int(gaps[k]),
                                drops=k // 500, telemetry_age_s=0.004 if tk < 10.0 else 0.15,
                                loop_period_s=None if k == 0 else float(periods[k]), failsafe=reason)
        samples.append(LogSample(
            t=float(tk), z=np.concatenate([p[k], P[k], v[k], V[k]]), p_star=jet[:, k, :], u_enu=u[k], xi=xi[k],
            setpoint_ned=enu_to_ned(u[k] / 1.5 - PARAMS.g * E3), d_true=d, D_true=D,
            tension_true=float(tension[k]), tension_predicted=float(tension[k]) + 0.01,
            v6=float(np.sum(error[k] ** 2)), link=health))
    return samples
