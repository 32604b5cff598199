"""Operator references r(t) in rad (paper §4), each a small frozen dataclass by `kind`.

Angles are bounded by MAX_ANGLE_RAD, times by MAX_TIME_S and frequencies by
MAX_FREQUENCY_HZ; a table holds at most MAX_POINTS points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

from telemu.common.schema import Tagged, require, require_in
from telemu.common.tables import check_points, interpolate, read_numbers_for

MAX_ANGLE_RAD = 1e3
MAX_TIME_S = 1e6
MAX_FREQUENCY_HZ = 1e3


class Reference(Tagged):
    registry: ClassVar[dict[str, type]] = {}

    def value(self, t: float) -> float:
        """Reference angle (rad) at time t (s) since the epoch."""
        raise NotImplementedError


@dataclass(frozen=True)
class StepSequence(Reference):
    """r jumps to theta at each [t_s, theta_rad] in `steps`; 0 before the first."""

    kind: ClassVar[str] = "steps"
    steps: tuple[tuple[float, float], ...] = ((1.0, 1.0),)

    def check(self) -> None:
        check_points(self.steps, "steps", MAX_TIME_S, MAX_ANGLE_RAD)

    def value(self, t: float) -> float:
        r = 0.0
        for t_step, theta in self.steps:
            if t < t_step:
                break
            r = theta
        return r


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

    def value(self, t: float) -> float:
        if t < self.start_s:
            return 0.0
        cycle = self._cycle
        return interpolate(cycle, (t - self.start_s) % cycle[-1][0])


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

    def value(self, t: float) -> float:
        return self.offset_rad + self.amplitude_rad * math.sin(
            2 * math.pi * self.frequency_hz * t + self.phase_rad)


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

    def value(self, t: float) -> float:
        d = self.sweep_s
        if t <= d:
            cycles = self.f0_hz * t + (self.f1_hz - self.f0_hz) * t * t / (2 * d)
        else:
            cycles = (self.f0_hz + self.f1_hz) * d / 2 + self.f1_hz * (t - d)
        return self.amplitude_rad * math.sin(2 * math.pi * cycles)


@dataclass(frozen=True)
class Waypoints(Reference):
    """Piecewise-linear through `points` = [[t_s, theta_rad], ...], held at the ends."""

    kind: ClassVar[str] = "waypoints"
    points: tuple[tuple[float, float], ...] = ((0.0, 0.0),)

    def check(self) -> None:
        check_points(self.points, "points", MAX_TIME_S, MAX_ANGLE_RAD)

    def value(self, t: float) -> float:
        return interpolate(self.points, t)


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

    def value(self, t: float) -> float:
        return interpolate(self._points, t)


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
