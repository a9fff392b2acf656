"""The quadrotor's sizing from a mission (``vehicle.kind = "quadrotor"``): one definition of the defaults that
the bridge (its rotors and its emulated PX4) and preflight (the hover margin) both need.

* ``vehicle.max_rotor_thrust_n`` defaults to the thrust at which hover of the vehicle with its load hanging
  from it takes :data:`DEFAULT_HOVER_FRACTION` of the four rotors' total: ``4 T_max h = (M + m) g``.
* The bridge's true hover fraction is then ``(M + m) g / (4 T_max)``; PX4's MPC_THR_HOVER
  (``autopilot.mpc_thr_hover``), the hover thrust PX4 believes in, defaults to it (PX4 would learn it with its
  hover thrust estimator).
"""

from __future__ import annotations

from offboard.kernel.mission import Mission
from offboard.kernel.model import GRAVITY_M_S2

NUM_ROTORS = 4
DEFAULT_HOVER_FRACTION = 0.5
# At most this fraction of the total thrust for hover: PX4's MPC_THR_HOVER range ends at 0.8, and what is left
# (a quarter of hover) is what the vehicle has to accelerate, tilt and steer with.
MAX_HOVER_FRACTION = 0.8


def total_mass_kg(m: Mission) -> float:
    """What the rotors carry in hover: the vehicle and the load hanging from it, kg."""
    return m.vehicle.mass_kg + m.load.mass_kg


def max_rotor_thrust_n(m: Mission) -> float:
    """One rotor's maximum thrust, N: ``vehicle.max_rotor_thrust_n``, or the default sizing above."""
    given = m.vehicle.max_rotor_thrust_n
    if given is not None:
        return given
    return total_mass_kg(m) * GRAVITY_M_S2 / (NUM_ROTORS * DEFAULT_HOVER_FRACTION)


def true_hover_fraction(m: Mission) -> float:
    """The collective thrust (0..1 of the total) that carries vehicle and load: the bridge's truth."""
    return total_mass_kg(m) * GRAVITY_M_S2 / (NUM_ROTORS * max_rotor_thrust_n(m))


def believed_hover_thrust(m: Mission) -> float:
    """PX4's MPC_THR_HOVER: ``autopilot.mpc_thr_hover``, by default the true hover fraction."""
    given = m.autopilot.mpc_thr_hover
    return true_hover_fraction(m) if given is None else given
