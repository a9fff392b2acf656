"""The one place where the paper's frame meets MAVLink's.

Inside the package every vector is in the paper's frame, ENU (x East, y North, z Up), gravity -g e3.
MAVLink's local frame is NED (x North, y East, z Down), and its body frame is FRD (Forward, Right, Down).

    ENU (x, y, z)  ->  NED (north, east, down) = (y, x, -z)

The map is its own inverse (a reflection composed with a swap), so the same matrix converts both ways.
Body attitudes: a vehicle with yaw psi (ENU heading, counter-clockwise from East) has NED yaw
pi/2 - psi (clockwise from North).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

# ENU -> NED and back (the matrix is symmetric and orthogonal, hence its own inverse).
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def enu_to_ned(vector_enu: Array) -> Array:
    """A vector (or an array of vectors in the last axis) from ENU to NED."""
    return np.asarray(vector_enu, dtype=float) @ ENU_TO_NED.T


def ned_to_enu(vector_ned: Array) -> Array:
    """A vector (or an array of vectors in the last axis) from NED to ENU."""
    return np.asarray(vector_ned, dtype=float) @ ENU_TO_NED.T


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """ENU heading (counter-clockwise from East) to NED yaw (clockwise from North), wrapped to (-pi, pi]."""
    return float(np.angle(np.exp(1j * (np.pi / 2 - yaw_enu_rad))))


def quaternion_from_yaw_ned(yaw_ned_rad: float) -> Array:
    """The level attitude with this NED yaw, as MAVLink's quaternion (w, x, y, z): body FRD to local NED."""
    return np.array([np.cos(yaw_ned_rad / 2), 0.0, 0.0, np.sin(yaw_ned_rad / 2)])


def quaternion_to_matrix(q_wxyz: Array) -> Array:
    """Rotation matrix of a unit quaternion (w, x, y, z): maps body coordinates to world coordinates."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_multiply(a: ArrayLike, b: ArrayLike) -> Array:
    """The Hamilton product a * b of quaternions (w, x, y, z): the rotation b, then a."""
    aw, ax, ay, az = np.asarray(a, dtype=float)
    bw, bx, by, bz = np.asarray(b, dtype=float)
    return np.array([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw])


def ned_to_frd(vector_ned: Array, q_wxyz: Array) -> Array:
    """A NED vector in the body FRD frame of the attitude q (body FRD -> NED)."""
    return quaternion_to_matrix(q_wxyz).T @ np.asarray(vector_ned, dtype=float)


def frd_to_ned(vector_frd: Array, q_wxyz: Array) -> Array:
    """A body FRD vector in NED, for the attitude q (body FRD -> NED)."""
    return quaternion_to_matrix(q_wxyz) @ np.asarray(vector_frd, dtype=float)


@dataclass(frozen=True)
class BodyState:
    """Position and velocity of one body in the paper's frame (ENU), m and m/s."""

    position_m: Array
    velocity_m_s: Array

    def to_ned(self) -> tuple[Array, Array]:
        """(position, velocity) in MAVLink's local NED."""
        return enu_to_ned(self.position_m), enu_to_ned(self.velocity_m_s)

    @classmethod
    def from_ned(cls, position_ned_m: Array, velocity_ned_m_s: Array) -> "BodyState":
        """A body state from MAVLink's local NED position and velocity."""
        return cls(ned_to_enu(position_ned_m), ned_to_enu(velocity_ned_m_s))


def slung_state(load: BodyState, vehicle: BodyState) -> Array:
    """The paper's state z = (p, P, v, V) from the two bodies."""
    return np.concatenate([load.position_m, vehicle.position_m, load.velocity_m_s, vehicle.velocity_m_s])


def bodies(z: Array) -> tuple[BodyState, BodyState]:
    """(load, vehicle) body states from the paper's state z = (p, P, v, V)."""
    z = np.asarray(z, dtype=float)
    return BodyState(z[0:3], z[6:9]), BodyState(z[3:6], z[9:12])
