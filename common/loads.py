"""Load torques T_L(t, theta) on the actual arm (paper eq. 2, Table 1), in N m.

Each load is a small frozen dataclass, registered by `kind`, that is both
its config and its behaviour. Torques are bounded by MAX_TORQUE_NM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from telemu.common.schema import Tagged, require_in
from telemu.common.tables import check_points, interpolate

MAX_TORQUE_NM = 1e4
MAX_TIME_S = 1e6


class Load(Tagged):
    registry: ClassVar[dict[str, type]] = {}

    def torque(self, t: float, theta: float) -> float:
        """Load torque (N m) at time t (s) and angle theta (rad)."""
        raise NotImplementedError


@dataclass(frozen=True)
class NoLoad(Load):
    kind: ClassVar[str] = "none"

    def torque(self, t: float, theta: float) -> float:
        return 0.0


@dataclass(frozen=True)
class GravityLoad(Load):
    """T_L = A sin(theta): the paper's Table 1 load, with A = 10 N m."""

    kind: ClassVar[str] = "gravity"
    amplitude_Nm: float = 10.0

    def check(self) -> None:
        require_in(self, "amplitude_Nm", -MAX_TORQUE_NM, MAX_TORQUE_NM, "N m")

    def torque(self, t: float, theta: float) -> float:
        return self.amplitude_Nm * math.sin(theta)


@dataclass(frozen=True)
class SineLoad(Load):
    """T_L = offset + A sin(2 pi f t + phase): a load varying in time."""

    kind: ClassVar[str] = "sine"
    amplitude_Nm: float = 1.0
    frequency_hz: float = 0.5
    phase_rad: float = 0.0
    offset_Nm: float = 0.0

    def check(self) -> None:
        for name in ("amplitude_Nm", "offset_Nm"):
            require_in(self, name, -MAX_TORQUE_NM, MAX_TORQUE_NM, "N m")
        require_in(self, "phase_rad", -1e3, 1e3, "rad")
        require_in(self, "frequency_hz", 0, 1e3, "Hz")

    def torque(self, t: float, theta: float) -> float:
        return self.offset_Nm + self.amplitude_Nm * math.sin(
            2.0 * math.pi * self.frequency_hz * t + self.phase_rad)


@dataclass(frozen=True)
class StepLoad(Load):
    """T_L jumps from 0 to `torque_Nm` at `time_s`."""

    kind: ClassVar[str] = "step"
    time_s: float = 1.0
    torque_Nm: float = 1.0

    def check(self) -> None:
        require_in(self, "time_s", 0, MAX_TIME_S, "s")
        require_in(self, "torque_Nm", -MAX_TORQUE_NM, MAX_TORQUE_NM, "N m")

    def torque(self, t: float, theta: float) -> float:
        return self.torque_Nm if t >= self.time_s else 0.0


@dataclass(frozen=True)
class TableLoad(Load):
    """Piecewise-linear in time through `points` = [[t_s, torque_Nm], ...], held at the ends."""

    kind: ClassVar[str] = "table"
    points: tuple[tuple[float, float], ...] = ((0.0, 0.0),)

    def check(self) -> None:
        check_points(self.points, "points", MAX_TIME_S, MAX_TORQUE_NM)

    def torque(self, t: float, theta: float) -> float:
        return interpolate(self.points, t)
