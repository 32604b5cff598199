"""Wave variables (Niemeyer and Slotine 1991; 2004): what master and slave share (docs/controllers.md).

With wave impedance b (N m s/rad), a port with force F and velocity xdot
sends and receives

    u = (b xdot + F) / sqrt(2b),     v = (b xdot - F) / sqrt(2b),

so that the power F xdot = (u^2 - v^2) / 2 flows as waves, and a channel that
only delays them stores energy and creates none, whatever the delay: the
classic passivity answer to delay. With the regulator the delay is also
constant, which is what the scheme's guarantee assumes.

In `master.configuration = "wave"` the control samples are u waves and the
feedback carries (theta, v) instead of (theta, omega); `slave.wave` makes the
slave a wave port (slave/wave.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from telemu.common.config import PlantConfig
from telemu.common.jit import jit
from telemu.common.schema import require

MAX_IMPEDANCE = 1e4


@dataclass(frozen=True)
class WaveConfig:
    """`master.wave` and `slave.wave`: the wave impedance, and the slave's local PD."""

    b: float = 1.0
    """Wave impedance, N m s/rad; master and slave must agree."""
    kp: float = 4.8
    """Slave only: the PD's stiffness, N m/rad (J w^2 for w = 20 rad/s on the nominal arm)."""
    kd: float = 0.34
    """Slave only: the PD's damping, N m s/rad (2 zeta w J, zeta = 0.7)."""

    def check(self) -> None:
        require(1e-6 <= self.b <= MAX_IMPEDANCE, "b", f"must be in [1e-6, {MAX_IMPEDANCE:g}] N m s/rad")
        for name in ("kp", "kd"):
            require(0 <= getattr(self, name) <= 1e6, name, "must be in [0, 1e6]")


def wave_bound(b: float, plant: PlantConfig) -> float:
    """The largest wave either side sends or accepts: twice what the fastest plausible motion
    against the largest torque makes, (b max_speed + K_t i_max) / sqrt(2b)."""
    return 2.0 * (b * plant.max_speed_rad_s + plant.Kt * plant.i_max_A) / math.sqrt(2.0 * b)


@jit
def clamp(x, limit):
    return limit if x > limit else -limit if x < -limit else x
