"""The simulated world as the offline simulation sees it: the bridge's plant and winds for a mission.

The only door from ``offboard`` into ``sim_bridge`` besides the closed loops of this package.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from offboard.kernel.mission import Mission
from sim_bridge import scenario

Array = NDArray[np.float64]


def wind_samples(m: Mission, count: int = 2001) -> tuple[Array, Array]:
    """The simulated winds (w on the load, W on the vehicle), N, sampled over the flight: shapes (count, 3)."""
    model = scenario.wind(m)
    pairs = [model.forces(float(t)) for t in np.linspace(0.0, m.sim.duration_s, count)]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
