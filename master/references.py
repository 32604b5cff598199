"""Operator references r(t) in rad (paper §4), each a small frozen dataclass by `kind`.

Each kind's config gives the numbers (`ReferenceNumbers`) that
`reference_value`, the one compiled function for every kind, takes; the
master core calls it tick by tick and the compiled engines for a whole run
(`reference_values`). Angles are bounded by MAX_ANGLE_RAD, times by
MAX_TIME_S and frequencies by MAX_FREQUENCY_HZ; a table holds at most
MAX_POINTS points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np

from telemu.common.jit import FastCall, jit
from telemu.common.schema import Tagged, require, require_in
from telemu.common.tables import NO_TABLE, KindNumbers, check_points, interpolate, read_numbers_for, table_of

MAX_ANGLE_RAD = 1e3
MAX_TIME_S = 1e6
MAX_FREQUENCY_HZ = 1e3


STEPS, TRAPEZOID, SINE, CHIRP, TABLE = range(5)
"""The kinds, as `reference_value` tells them apart."""


ReferenceNumbers = KindNumbers
"""A reference as `reference_value` takes it; its table's rows are [t_s, theta_rad]: the steps, the
trapezoid's one cycle, or the points."""


@jit
def reference_value(ref, t):
    """r (rad) at time t (s) since the epoch, for every kind."""
    kind = ref.kind
    if kind == STEPS:  # the value of the last step at or before t; 0 before the first
        r = 0.0
        for j in range(ref.table.shape[0]):
            if t < ref.table[j, 0]:
                break
            r = ref.table[j, 1]
        return r
    if kind == TRAPEZOID:  # a = start_s; the table is one cycle
        return 0.0 if t < ref.a else interpolate(ref.table, (t - ref.a) % ref.table[-1, 0])
    if kind == SINE:  # offset a + amplitude b sin(2 pi f c t + phase d)
        return ref.a + ref.b * math.sin(2 * math.pi * ref.c * t + ref.d)
    if kind == CHIRP:  # amplitude a, f0 b, f1 c over sweep d, then steady at f1, phase-continuous
        if t <= ref.d:
            cycles = ref.b * t + (ref.c - ref.b) * t * t / (2 * ref.d)
        else:
            cycles = (ref.b + ref.c) * ref.d / 2 + ref.c * (t - ref.d)
        return ref.a * math.sin(2 * math.pi * cycles)
    return interpolate(ref.table, t)


@jit
def reference_values(ref, n, T):
    """r(k T) for k < n."""
    out = np.empty(n)
    for k in range(n):
        out[k] = reference_value(ref, k * T)
    return out


class Reference(Tagged):
    registry: ClassVar[dict[str, type]] = {}

    def numbers(self) -> ReferenceNumbers:
        """What `reference_value` takes for this reference."""
        raise NotImplementedError

    @cached_property
    def _numbers(self) -> ReferenceNumbers:
        return self.numbers()

    @cached_property
    def _value(self) -> FastCall:
        """`reference_value` on this reference's numbers, past numba's dispatch (common/jit.py)."""
        return FastCall(reference_value)

    def value(self, t: float) -> float:
        """Reference angle (rad) at time t (s) since the epoch."""
        return float(self._value(self._numbers, t))

    def values(self, n: int, T: float) -> np.ndarray:
        """r(k T) for k < n."""
        return reference_values(self._numbers, n, T)


@dataclass(frozen=True)
class StepSequence(Reference):
    """r jumps to theta at each [t_s, theta_rad] in `steps`; 0 before the first."""

    kind: ClassVar[str] = "steps"
    steps: tuple[tuple[float, float], ...] = ((1.0, 1.0),)

    def check(self) -> None:
        check_points(self.steps, "steps", MAX_TIME_S, MAX_ANGLE_RAD)

    def numbers(self) -> ReferenceNumbers:
        return ReferenceNumbers(STEPS, 0.0, 0.0, 0.0, 0.0, table_of(self.steps))


@dataclass(frozen=True)
class Trapezoid(Reference):
    """Bidirectional trapezoid: 0 -> +A -> -A -> 0, ramps of `ramp_s`, holds of `hold_s`, then
    `rest_s` at 0, repeated. Each ramp between +A and -A takes 2 ramp_s."""

    kind: ClassVar[str] = "trapezoid"
    amplitude_rad: float = 1.0
    ramp_s: float = 1.0
    hold_s: float = 2.0
    rest_s: float = 2.0
    start_s: float = 1.0

    def check(self) -> None:
        require_in(self, "amplitude_rad", -MAX_ANGLE_RAD, MAX_ANGLE_RAD, "rad")
        require(0 < self.ramp_s <= MAX_TIME_S, "ramp_s", f"must be in (0, {MAX_TIME_S:g}] s")
        for name in ("hold_s", "rest_s", "start_s"):
            require_in(self, name, 0, MAX_TIME_S, "s")

    @cached_property
    def _cycle(self) -> tuple[tuple[float, float], ...]:
        a, ramp, hold = self.amplitude_rad, self.ramp_s, self.hold_s
        t, pts = 0.0, [(0.0, 0.0)]
        for dt, theta in ((ramp, a), (hold, a), (2 * ramp, -a), (hold, -a), (ramp, 0.0),
                          (self.rest_s, 0.0)):
            if dt > 0:
                t += dt
                pts.append((t, theta))
        return tuple(pts)

    def numbers(self) -> ReferenceNumbers:
        return ReferenceNumbers(TRAPEZOID, self.start_s, 0.0, 0.0, 0.0, table_of(self._cycle))


@dataclass(frozen=True)
class Sine(Reference):
    kind: ClassVar[str] = "sine"
    amplitude_rad: float = 1.0
    frequency_hz: float = 0.1
    phase_rad: float = 0.0
    offset_rad: float = 0.0

    def check(self) -> None:
        for name in ("amplitude_rad", "offset_rad", "phase_rad"):
            require_in(self, name, -MAX_ANGLE_RAD, MAX_ANGLE_RAD, "rad")
        require_in(self, "frequency_hz", 0, MAX_FREQUENCY_HZ, "Hz")

    def numbers(self) -> ReferenceNumbers:
        return ReferenceNumbers(SINE, self.offset_rad, self.amplitude_rad, self.frequency_hz, self.phase_rad,
                                NO_TABLE)


@dataclass(frozen=True)
class Chirp(Reference):
    """Linear chirp from f0 to f1 over `sweep_s`, then steady at f1, phase-continuous."""

    kind: ClassVar[str] = "chirp"
    amplitude_rad: float = 0.5
    f0_hz: float = 0.05
    f1_hz: float = 1.0
    sweep_s: float = 20.0

    def check(self) -> None:
        require_in(self, "amplitude_rad", -MAX_ANGLE_RAD, MAX_ANGLE_RAD, "rad")
        for name in ("f0_hz", "f1_hz"):
            require_in(self, name, 0, MAX_FREQUENCY_HZ, "Hz")
        require(0 < self.sweep_s <= MAX_TIME_S, "sweep_s", f"must be in (0, {MAX_TIME_S:g}] s")

    def numbers(self) -> ReferenceNumbers:
        return ReferenceNumbers(CHIRP, self.amplitude_rad, self.f0_hz, self.f1_hz, self.sweep_s, NO_TABLE)


@dataclass(frozen=True)
class Waypoints(Reference):
    """Piecewise-linear through `points` = [[t_s, theta_rad], ...], held at the ends."""

    kind: ClassVar[str] = "waypoints"
    points: tuple[tuple[float, float], ...] = ((0.0, 0.0),)

    def check(self) -> None:
        check_points(self.points, "points", MAX_TIME_S, MAX_ANGLE_RAD)

    def numbers(self) -> ReferenceNumbers:
        return ReferenceNumbers(TABLE, 0.0, 0.0, 0.0, 0.0, table_of(self.points))


@dataclass(frozen=True)
class CsvReference(Reference):
    """Piecewise-linear through a CSV file of `t, theta` rows (s, rad); a header is allowed."""

    kind: ClassVar[str] = "csv"
    path: str = ""

    def check(self) -> None:
        check_points(self._points, "path", MAX_TIME_S, MAX_ANGLE_RAD)

    @cached_property
    def _points(self) -> tuple[tuple[float, float], ...]:
        return tuple(read_numbers_for("path", self.path, 2))  # type: ignore[arg-type]

    def numbers(self) -> ReferenceNumbers:
        return ReferenceNumbers(TABLE, 0.0, 0.0, 0.0, 0.0, table_of(self._points))


class RecordedReference(Reference):
    """r(k) as a run recorded it, tick by tick; held after the last tick. Used by replay,
    so a run driven from the keyboard replays too. Not a config kind."""

    def __init__(self, values, T: float):
        self._values = values
        """A sequence of floats (a numpy array of a long run costs 8 bytes a tick)."""
        self._T = T

    def value(self, t: float) -> float:
        k = min(round(t / self._T), len(self._values) - 1)
        return float(self._values[k])  # a plain float: the CSV writer repr()s it

    def values(self, n: int, T: float) -> np.ndarray:
        return np.fromiter((self.value(k * T) for k in range(n)), dtype=float, count=n)
