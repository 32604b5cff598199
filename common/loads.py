"""Load torques T_L(t, theta) on the actual arm (paper eq. 2, Table 1), in N m.

Each load is a small frozen dataclass, registered by `kind`: its config, and
the numbers (`LoadNumbers`) that `load_torque`, the one compiled function that
computes every kind's torque, takes. Torques are bounded by MAX_TORQUE_NM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

from telemu.common.jit import FastCall, jit
from telemu.common.schema import Tagged, require_in
from telemu.common.tables import NO_TABLE, KindNumbers, check_points, interpolate, table_of

MAX_TORQUE_NM = 1e4
MAX_TIME_S = 1e6
NONE, GRAVITY, SINE, STEP, TABLE = 0, 1, 2, 3, 4
"""The kinds, as `load_torque` tells them apart."""


LoadNumbers = KindNumbers
"""A load as `load_torque` takes it; its table's rows are [t_s, torque_Nm], for TABLE."""


@jit
def load_torque(load, t, theta):
    """T_L (N m) at time t (s) and angle theta (rad), for every kind."""
    kind = load.kind
    if kind == GRAVITY:  # a sin(theta)
        return load.a * math.sin(theta)
    if kind == SINE:  # d + a sin(2 pi b t + c)
        return load.d + load.a * math.sin(2.0 * math.pi * load.b * t + load.c)
    if kind == STEP:  # b from time a on
        return load.b if t >= load.a else 0.0
    if kind == TABLE:
        return interpolate(load.table, t)
    return 0.0


class Load(Tagged):
    registry: ClassVar[dict[str, type]] = {}

    def numbers(self) -> LoadNumbers:
        """What `load_torque` takes for this load."""
        raise NotImplementedError

    @cached_property
    def _numbers(self) -> LoadNumbers:
        return self.numbers()

    @cached_property
    def _torque(self) -> FastCall:
        """`load_torque` on this load's numbers, past numba's dispatch (common/jit.py)."""
        return FastCall(load_torque)

    def torque(self, t: float, theta: float) -> float:
        """Load torque (N m) at time t (s) and angle theta (rad)."""
        return float(self._torque(self._numbers, t, theta))


@dataclass(frozen=True)
class NoLoad(Load):
    kind: ClassVar[str] = "none"

    def numbers(self) -> LoadNumbers:
        return LoadNumbers(NONE, 0.0, 0.0, 0.0, 0.0, NO_TABLE)


@dataclass(frozen=True)
class GravityLoad(Load):
    """T_L = A sin(theta): the paper's Table 1 load, with A = 10 N m."""

    kind: ClassVar[str] = "gravity"
    amplitude_Nm: float = 10.0

    def check(self) -> None:
        require_in(self, "amplitude_Nm", -MAX_TORQUE_NM, MAX_TORQUE_NM, "N m")

    def numbers(self) -> LoadNumbers:
        return LoadNumbers(GRAVITY, self.amplitude_Nm, 0.0, 0.0, 0.0, NO_TABLE)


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

    def numbers(self) -> LoadNumbers:
        return LoadNumbers(SINE, self.amplitude_Nm, self.frequency_hz, self.phase_rad, self.offset_Nm, NO_TABLE)


@dataclass(frozen=True)
class StepLoad(Load):
    """T_L jumps from 0 to `torque_Nm` at `time_s`."""

    kind: ClassVar[str] = "step"
    time_s: float = 1.0
    torque_Nm: float = 1.0

    def check(self) -> None:
        require_in(self, "time_s", 0, MAX_TIME_S, "s")
        require_in(self, "torque_Nm", -MAX_TORQUE_NM, MAX_TORQUE_NM, "N m")

    def numbers(self) -> LoadNumbers:
        return LoadNumbers(STEP, self.time_s, self.torque_Nm, 0.0, 0.0, NO_TABLE)


@dataclass(frozen=True)
class TableLoad(Load):
    """Piecewise-linear in time through `points` = [[t_s, torque_Nm], ...], held at the ends."""

    kind: ClassVar[str] = "table"
    points: tuple[tuple[float, float], ...] = ((0.0, 0.0),)

    def check(self) -> None:
        check_points(self.points, "points", MAX_TIME_S, MAX_TORQUE_NM)

    def numbers(self) -> LoadNumbers:
        return LoadNumbers(TABLE, 0.0, 0.0, 0.0, 0.0, table_of(self.points))
