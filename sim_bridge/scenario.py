"""The mission as the bridge's world: its plant, its winds and its state at t = 0.

The one place where a mission becomes the simulated physics, so that :mod:`sim_bridge.plant` and
:mod:`sim_bridge.wind` know nothing of missions. The initial state needs the desired trajectory's p_*(0) and
p_*'(0) (the defaults of [initial]), which is why this module, and not the autopilot, loads the trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from offboard.kernel import mission as mission_mod
from offboard.kernel import trajectory
from offboard.kernel.mission import Mission
from sim_bridge.autopilot import Autopilot
from sim_bridge.plant import Plant, PlantParams
from sim_bridge.wind import ConstantWind, DrydenWind, SinusoidalWind, WindError, WindModel, dryden_scales


@dataclass(frozen=True)
class World:
    """What the bridge simulates: the plant's parameters, the winds and z(0) = (p, P, v, V), ENU, SI."""

    plant: PlantParams
    wind: WindModel
    z0: NDArray[np.float64]

    def new_plant(self) -> Plant:
        """A plant at the initial state."""
        plant = Plant(self.plant)
        z0 = self.z0
        plant.reset(z0[0:3], z0[3:6], z0[6:9], z0[9:12])
        return plant


def plant_params(m: Mission) -> PlantParams:
    """[vehicle], [load] and the [plant] section's cable model, force limit and lag."""
    return PlantParams(vehicle_mass_kg=m.vehicle.mass_kg, load_mass_kg=m.load.mass_kg,
                       cable_length_m=m.load.cable_length_m, max_force_n=m.plant.max_force_n,
                       actuator_time_constant_s=m.plant.actuator_time_constant_s,
                       cable_model=m.plant.cable_model)


def wind(m: Mission) -> WindModel:
    """The winds of [wind]: constant, the paper's sinusoidal winds of simulation (5), or Dryden turbulence."""
    cfg = m.wind
    if cfg.model == "constant":
        return ConstantWind(cfg.load_force_n, cfg.vehicle_force_n)
    if cfg.model == "sinusoidal":
        s = cfg.sinusoidal
        return SinusoidalWind(float(np.linalg.norm(cfg.load_force_n)), float(np.linalg.norm(cfg.vehicle_force_n)),
                              s.load_direction, s.vehicle_direction, s.amplitude, s.omega_rad_s)
    if cfg.model == "dryden":
        d = cfg.dryden
        return DrydenWind(cfg.load_force_n, cfg.vehicle_force_n, dryden_scales(d.wind_speed_m_s, d.altitude_m),
                          d.airspeed_m_s, d.load_drag_n_s_m, d.vehicle_drag_n_s_m, cfg.seed)
    raise WindError(f"unknown wind model {cfg.model!r}")


def world(m: Mission) -> World:
    """The mission's world: plant, winds and the initial state (the defaults of [initial] filled in)."""
    z0 = mission_mod.initial_state(m, trajectory.from_mission(m.trajectory))
    return World(plant_params(m), wind(m), z0)


def autopilot(m: Mission) -> Autopilot:
    """The emulated autopilot flying the mission's world."""
    w = world(m)
    return Autopilot(m, w.new_plant(), w.wind)
