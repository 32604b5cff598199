"""The operator's input device (docs/realtime.md): an axis of a joystick or gamepad mapped to r.
Sans-I/O: events and times in, r out; telemu/device_input.py reads the device.

The axis' raw value v in [minimum, maximum] (the device's own absinfo) is
normalised to x in [-1, 1]; |x| within the dead band is 0, and beyond it the
rest of the span is stretched back to [-1, 1], so that r moves continuously
off the dead band. x then maps linearly onto range_rad (inverted if asked),
and r follows that target at no more than rate_limit_rad_s. A value outside
the device's own range is clamped and counted; an event of another axis or
type is ignored and counted.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from telemu.common.schema import require
from telemu.master.operator import MAX_OPERATOR_RAD

EV_SYN, EV_ABS = 0, 3
SYN_DROPPED = 3
"""The kernel's word that its buffer for this reader overflowed and events were dropped."""
AXES = {"ABS_X": 0, "ABS_Y": 1, "ABS_Z": 2, "ABS_RX": 3, "ABS_RY": 4, "ABS_RZ": 5, "ABS_THROTTLE": 6,
        "ABS_RUDDER": 7, "ABS_WHEEL": 8, "ABS_GAS": 9, "ABS_BRAKE": 10, "ABS_HAT0X": 16, "ABS_HAT0Y": 17}
"""The absolute axes an operator may map, by their linux/input-event-codes.h names."""
MAX_EVENTS_PER_READ = 256
"""Events taken from the device per wake-up; a flood beyond it waits in the kernel's bounded buffer,
which drops the excess and says so (SYN_DROPPED, counted)."""


@dataclass(frozen=True)
class OperatorDevice:
    """The [operator] table: the device that drives r in `telemu run` (absent: the keyboard only)."""

    device: str = ""
    """The evdev node, e.g. /dev/input/event5 (or a /dev/input/by-id/ link)."""
    axis: str = "ABS_X"
    range_rad: tuple[float, float] = (-1.0, 1.0)
    """r at the axis' two ends."""
    dead_band: float = 0.05
    """Around the centre, as a fraction of the half-span: r stays at the range's middle."""
    rate_limit_rad_s: float = 2.0
    invert: bool = False

    def check(self) -> None:
        require(0 < len(self.device) <= 4096 and self.device.isprintable(), "device",
                "must be the path of an input device, e.g. /dev/input/event5")
        require(self.axis in AXES, "axis", f"must be one of {', '.join(AXES)}")
        lo, hi = self.range_rad
        require(all(math.isfinite(v) and abs(v) <= MAX_OPERATOR_RAD for v in (lo, hi)) and lo < hi, "range_rad",
                f"must be [low, high] rad, low < high, within ±{MAX_OPERATOR_RAD:g}")
        require(0 <= self.dead_band <= 0.9, "dead_band", "must be in [0, 0.9]")
        require(0 < self.rate_limit_rad_s <= 1e3, "rate_limit_rad_s", "must be in (0, 1000] rad/s")


class AxisReference:
    """r from one axis' events, rate-limited, with its counts."""

    def __init__(self, config: OperatorDevice, minimum: int, maximum: int, start_rad: float = 0.0):
        if not maximum > minimum:
            raise ValueError(f"the device says its {config.axis} spans [{minimum}, {maximum}]")
        self.config = config
        self.code = AXES[config.axis]
        self.minimum, self.maximum = minimum, maximum
        lo, hi = config.range_rad
        self.middle, self.half = (lo + hi) / 2.0, (hi - lo) / 2.0
        self.target = start_rad
        """Where the axis says r should be."""
        self.output = start_rad
        self._at: float | None = None
        self.events = 0
        self.out_of_range = 0
        """Values beyond the device's own range, clamped."""
        self.ignored = 0
        """Events of other axes or types (buttons, other sticks, SYN reports)."""
        self.dropped_by_kernel = 0
        """SYN_DROPPED reports: the kernel's buffer overflowed (a flood) and it dropped events."""
        self.moved = False
        """The axis has reported a value: until then r stays where it started."""

    def feed(self, events: Iterable[tuple[int, int, int]]) -> None:
        """Take (type, code, value) events, in order."""
        for kind, code, value in events:
            self.events += 1
            if kind == EV_SYN and code == SYN_DROPPED:
                self.dropped_by_kernel += 1
            elif kind != EV_ABS or code != self.code:
                self.ignored += 1
            else:
                if not self.minimum <= value <= self.maximum:
                    self.out_of_range += 1
                    value = min(max(value, self.minimum), self.maximum)
                self.target = self.rad(value)
                self.moved = True

    def rad(self, value: int) -> float:
        """The axis value's r, with the dead band and the inversion."""
        x = 2.0 * (value - self.minimum) / (self.maximum - self.minimum) - 1.0
        band = self.config.dead_band
        x = 0.0 if abs(x) <= band else math.copysign((abs(x) - band) / (1.0 - band), x)
        return self.middle + (-x if self.config.invert else x) * self.half

    def resume(self, r: float, now_s: float) -> None:
        """Drive r on from `r` (where the keyboard left it), at the rate limit."""
        self.output, self._at = r, now_s

    def r(self, now_s: float) -> float:
        """r at time now_s (s, any monotonic clock): toward the target, at the rate limit."""
        if self._at is not None:
            step = self.config.rate_limit_rad_s * max(0.0, now_s - self._at)
            self.output += min(max(self.target - self.output, -step), step)
        self._at = now_s
        return self.output

    def counts(self) -> dict[str, int]:
        return {"events": self.events, "out_of_range": self.out_of_range, "ignored": self.ignored,
                "dropped_by_kernel": self.dropped_by_kernel}
