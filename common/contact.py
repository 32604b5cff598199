"""A wall the slave's arm can press on: a unilateral spring-damper (docs/contact.md).

With s = +1 for a wall above its position (it stops theta from rising past
it) and s = -1 for one below, the penetration and the wall's torque on the
arm are

    p   = max(0, s (theta - position))
    T_w = s max(0, K p + D s omega)     while p > 0, else 0

so the wall pushes and never pulls (a fast retreat unloads it to zero rather
than sucking the arm back), and in contact, while it pushes, the arm obeys

    J p'' + (B + D) p' + K p = s (K_t u - T_L)

a linear oscillator: natural frequency sqrt(K/J), damping ratio
(B + D) / (2 sqrt(K J)), and at rest under a constant torque tau,
p = tau / K. `contact_torque` is written once, compiled (common/jit.py); the
arm's RK4 (common/plant.py) calls it at every stage, in every engine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

from telemu.common.jit import jit
from telemu.common.schema import ConfigError, require, require_in

MAX_STIFFNESS = 1e7
"""N m/rad: far stiffer than any arm's wall; RK4's step bounds it long before."""
MAX_DAMPING = 1e5
"""N m s/rad."""
RK4_STABLE_H_LAMBDA = 2.5
"""RK4 is stable for |lambda| h up to 2.785 on the real axis and 2.83 on the imaginary one; stay inside."""


@dataclass(frozen=True)
class Wall:
    """The [slave.wall] table: where the wall is, and how it gives."""

    position_rad: float = 0.8
    side: Literal["above", "below"] = "above"
    """"above": the wall stops the arm from rising past position_rad; "below": from falling past it."""
    stiffness_Nm_per_rad: float = 500.0
    """K: the torque per radian of penetration."""
    damping_Nms_per_rad: float = 1.0
    """D: the torque per rad/s of penetration speed, while in contact."""

    def check(self) -> None:
        require_in(self, "position_rad", -1e3, 1e3, "rad")
        require(0 < self.stiffness_Nm_per_rad <= MAX_STIFFNESS, "stiffness_Nm_per_rad",
                f"must be in (0, {MAX_STIFFNESS:g}] N m/rad")
        require_in(self, "damping_Nms_per_rad", 0, MAX_DAMPING, "N m s/rad")

    @property
    def sign(self) -> float:
        return 1.0 if self.side == "above" else -1.0

    def numbers(self) -> WallNumbers:
        return WallNumbers(True, self.position_rad, self.sign, self.stiffness_Nm_per_rad, self.damping_Nms_per_rad)

    def contact_mode(self, J: float, B: float) -> tuple[float, float]:
        """The arm against the wall, J p'' + (B + D) p' + K p = 0: its natural frequency (rad/s) and
        damping ratio."""
        K, D = self.stiffness_Nm_per_rad, self.damping_Nms_per_rad
        return math.sqrt(K / J), (B + D) / (2.0 * math.sqrt(K * J))

    def check_step(self, J: float, B: float, T: float, substeps: int) -> None:
        """RK4 must be stable in contact as well: the contact mode's |lambda| h within its interval."""
        K, D = self.stiffness_Nm_per_rad, self.damping_Nms_per_rad
        a, b = (B + D) / J, K / J
        disc = a * a - 4.0 * b
        fastest = (a + math.sqrt(disc)) / 2.0 if disc > 0 else math.sqrt(b)  # |lambda| of the two roots
        needed = int(fastest * T / RK4_STABLE_H_LAMBDA) + 1
        if substeps < needed:
            raise ConfigError("slave.wall", f"the arm against this wall has a mode of |lambda| = {fastest:.4g} "
                                            f"1/s; RK4 needs slave.rk4_substeps >= {needed} per "
                                            f"{T * 1e3:g} ms tick for it (or a softer wall)")


class WallNumbers(NamedTuple):
    """A wall as `contact_torque` takes it; `on` False is no wall at all."""

    on: bool
    position: float
    sign: float
    K: float
    D: float


NO_WALL = WallNumbers(False, 0.0, 1.0, 0.0, 0.0)


def wall_numbers(wall: Wall | None) -> WallNumbers:
    return NO_WALL if wall is None else wall.numbers()


@jit
def penetration(w, theta):
    """How far (rad) the arm is into the wall; 0 out of contact or without a wall."""
    if not w.on:
        return 0.0
    p = w.sign * (theta - w.position)
    return p if p > 0.0 else 0.0


@jit
def contact_torque(w, theta, omega):
    """The wall's torque (N m) on the arm at (theta, omega), in the arm's own sign: it enters
    omega' = (K_t u - B omega - T_L - T_w) / J."""
    p = penetration(w, theta)
    if p == 0.0:
        return 0.0
    push = w.K * p + w.D * w.sign * omega
    return w.sign * push if push > 0.0 else 0.0
