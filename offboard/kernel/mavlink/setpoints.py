"""The controller's force u of (82) (newtons, ENU, the paper's frame) and what a real autopilot takes on the
wire, both ways (the app sends, the bridge receives), always through :mod:`offboard.kernel.frames`.

* ``thrust_body`` (fully actuated vehicle): SET_ATTITUDE_TARGET (82) with the level attitude of heading
  ``vehicle.yaw_deg`` and the MAVLink 2 extension ``thrust_body[3]``: the force in body FRD, divided per axis by
  ``vehicle.max_thrust_n`` (z negative is up). Type mask 39 = THRUST_BODY_SET (32) + ignore the body rates.
* ``acceleration`` (conventional multirotor with its own attitude loop): SET_POSITION_TARGET_LOCAL_NED in
  MAV_FRAME_LOCAL_NED with type mask 3135 (only afx, afy, afz used). The autopilot's mapping is taken as
  F = accel_mass_kg (a_sp - g), g = (0, 0, 9.81) NED, so the app sends a_sp = F_ned / accel_mass_kg + g.

An output mode (:func:`output_mode`) is the one object that turns a force into the mission's setpoint and says
what it sent; nothing else switches on ``vehicle.output``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from offboard.kernel import frames
from offboard.kernel.frames import Array
from offboard.kernel.mavlink import px4
from offboard.kernel.mavlink.codec import SetAttitudeTargetThrustBody
from offboard.kernel.mission import Mission
from offboard.kernel.model import GRAVITY_M_S2

GRAVITY_NED = np.array([0.0, 0.0, GRAVITY_M_S2])


def level_attitude(yaw_deg: float) -> Array:
    """The level attitude (body FRD -> NED quaternion w, x, y, z) of ENU heading yaw_deg."""
    return frames.quaternion_from_yaw_ned(frames.yaw_enu_to_ned(math.radians(yaw_deg)))


def force_to_thrust_body(force_enu_n: Array, yaw_deg: float, max_thrust_n: Sequence[float]) -> tuple[Array, Array]:
    """(q, thrust_body): the level attitude held and the force in its body FRD, normalised per axis.

    Not clipped: a component beyond -1..1 means the force exceeds the vehicle's configured thrust.
    """
    q = level_attitude(yaw_deg)
    force_frd = frames.ned_to_frd(frames.enu_to_ned(force_enu_n), q)
    return q, force_frd / np.asarray(max_thrust_n, dtype=float)


def thrust_body_to_force_ned(q_wxyz: Array, thrust_body: Array, max_thrust_n: Sequence[float] | Array) -> Array:
    """The world force (NED, newtons) of a normalised body thrust at attitude q."""
    return frames.frd_to_ned(np.asarray(thrust_body, dtype=float) * np.asarray(max_thrust_n, dtype=float), q_wxyz)


def force_to_acceleration_ned(force_enu_n: Array, accel_mass_kg: float) -> Array:
    """a_sp (NED, m/s^2) with F = accel_mass_kg (a_sp - g): a_sp = F_ned / accel_mass_kg + g."""
    return frames.enu_to_ned(force_enu_n) / accel_mass_kg + GRAVITY_NED


def acceleration_ned_to_force(accel_ned_m_s2: Array, accel_mass_kg: float) -> Array:
    """The force (NED, newtons) an acceleration setpoint asks for: accel_mass_kg (a_sp - g)."""
    return accel_mass_kg * (np.asarray(accel_ned_m_s2, dtype=float) - GRAVITY_NED)


def thrust_body_setpoint(force_enu_n: Array, yaw_deg: float, max_thrust_n: Sequence[float], time_boot_ms: int,
                         target_system: int, target_component: int) -> SetAttitudeTargetThrustBody:
    """SET_ATTITUDE_TARGET (mask 39) carrying the force as a level attitude and thrust_body (clipped to -1..1)."""
    q, thrust_body = force_to_thrust_body(force_enu_n, yaw_deg, max_thrust_n)
    thrust_body = np.clip(thrust_body, -1.0, 1.0)
    return SetAttitudeTargetThrustBody(int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component,
                                       px4.ATTITUDE_THRUST_BODY_MASK, [float(v) for v in q], 0.0, 0.0, 0.0,
                                       min(1.0, float(np.linalg.norm(thrust_body))), thrust_body)


def acceleration_setpoint(force_enu_n: Array, accel_mass_kg: float, time_boot_ms: int, target_system: int,
                          target_component: int) -> mavlink.MAVLink_set_position_target_local_ned_message:
    """SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED, mask 3135) with the acceleration that yields the force."""
    a = force_to_acceleration_ned(force_enu_n, accel_mass_kg)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, mavlink.MAV_FRAME_LOCAL_NED,
        px4.ACCELERATION_MASK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(a[0]), float(a[1]), float(a[2]), 0.0, 0.0)


@dataclass(frozen=True)
class Sent:
    """What a setpoint carried, for the log: ``setpoint_ned`` the force (thrust_body, N) or the acceleration
    (m/s^2) in NED, ``thrust_body_frd`` the normalised body thrust (None for acceleration setpoints)."""

    setpoint_ned: Array
    thrust_body_frd: Array | None


class OutputMode(Protocol):
    """How the force reaches the autopilot: ``setpoint(force_enu_n, time_boot_ms, target) -> (message, sent)``."""

    @property
    def name(self) -> str:  # read-only, as the frozen dataclasses below have it
        ...

    def setpoint(self, force_enu_n: Array, time_boot_ms: int,
                 target: tuple[int, int]) -> tuple[mavlink.MAVLink_message, Sent]: ...


@dataclass(frozen=True)
class ThrustBodyOutput:
    """SET_ATTITUDE_TARGET with a level attitude at ``yaw_deg`` and thrust_body normalised by ``max_thrust_n``."""

    yaw_deg: float
    max_thrust_n: tuple[float, float, float]
    name: str = "thrust_body"

    def setpoint(self, force_enu_n: Array, time_boot_ms: int,
                 target: tuple[int, int]) -> tuple[mavlink.MAVLink_message, Sent]:
        msg = thrust_body_setpoint(force_enu_n, self.yaw_deg, self.max_thrust_n, time_boot_ms, *target)
        return msg, Sent(frames.enu_to_ned(force_enu_n), np.asarray(msg.thrust_body, dtype=float))


@dataclass(frozen=True)
class AccelerationOutput:
    """SET_POSITION_TARGET_LOCAL_NED (mask 3135) with a_sp = F_ned / accel_mass_kg + g."""

    accel_mass_kg: float
    name: str = "acceleration"

    def setpoint(self, force_enu_n: Array, time_boot_ms: int,
                 target: tuple[int, int]) -> tuple[mavlink.MAVLink_message, Sent]:
        msg = acceleration_setpoint(force_enu_n, self.accel_mass_kg, time_boot_ms, *target)
        return msg, Sent(np.array([msg.afx, msg.afy, msg.afz]), None)


def output_mode(m: Mission) -> OutputMode:
    """The output mode a mission's ``vehicle.output`` names."""
    if m.vehicle.output == "thrust_body":
        return ThrustBodyOutput(m.vehicle.yaw_deg, tuple(m.vehicle.max_thrust_n))  # type: ignore[arg-type]
    return AccelerationOutput(m.autopilot.accel_mass_kg)
