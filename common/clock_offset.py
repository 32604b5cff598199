"""The clock offset between master and slave, from the datagrams' own timestamps (docs/realtime.md).

The regulator assumes that tick k happens at the same moment on both sides,
which across hosts holds only as well as their clocks agree. Every datagram
carries its sender's clock at sending (`send_time_ns`), and its receiver
takes the delay as its own clock at arrival minus that. If the slave's clock
reads theta ahead of the master's, the control direction's delays read
D_c + theta and the feedback direction's D_f - theta. The smallest delay of
each direction over a window, its floor, approaches that direction's least
network delay; with the two floors equal (a symmetric path: netem with one
law both ways, or the same links each way), theta = (floor_c - floor_f) / 2:
the minimum-delay filter of NTP (RFC 5905, section 10) on one-way datagrams.

- `uncertainty_ms`: half the larger of the two directions' median spread of
  per-second floors above the window's floor. A window's floor overshoots
  the true one by about the per-second spread over the window's length,
  so this is the scale of the estimate's own error, under equal floors.
- `bound_ms`: (floor_c + floor_f) / 2. How unequal the two floors are
  cannot be seen from one-way timestamps at all; whatever it is, theta lies
  within offset +- bound (the true delays are not negative).

Sans-I/O: floors in, estimates out. The receivers keep each second's floor
in their session record (common/endpoint.py `accepted`); the launcher's
dashboard and summary, and `telemu offset`, call these functions.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

WINDOW_S = 10
"""Seconds of floors each estimate takes (fewer at the start of a run)."""
MIN_SECONDS = 2
"""An estimate needs both directions' floors for at least this many seconds of its window."""
MARGIN_FRACTION = 0.25
"""An offset is warned of once, beyond its uncertainty, it exceeds this fraction of the playout
margin of the direction it shortens (L T minus that direction's largest delay), and this fraction
of a tick: a sample is played at a tick, so an offset of a small part of one moves few of them."""


@dataclass(frozen=True)
class Estimate:
    second: int
    """The window's last second (the receivers' clocks, since the epoch)."""
    offset_ms: float
    """The slave's clock minus the master's."""
    uncertainty_ms: float
    bound_ms: float
    control_floor_ms: float
    feedback_floor_ms: float

    def row(self) -> tuple[int, float, float, float, float, float]:
        return (self.second, self.offset_ms, self.uncertainty_ms, self.bound_ms, self.control_floor_ms,
                self.feedback_floor_ms)


COLUMNS = ("second", "offset_ms", "uncertainty_ms", "bound_ms", "control_floor_ms", "feedback_floor_ms")
"""clock_offset.csv's columns: an Estimate per second."""


def estimate(control: Mapping[int, float], feedback: Mapping[int, float], second: int,
             window_s: int = WINDOW_S) -> Estimate | None:
    """The estimate over the window of seconds ending at `second`, from each direction's floor per
    second (ms, as received: the control direction's at the slave, the feedback's at the master);
    None without MIN_SECONDS of both."""
    seconds = range(second - window_s + 1, second + 1)
    c = np.array([control[s] for s in seconds if s in control and s in feedback])
    f = np.array([feedback[s] for s in seconds if s in control and s in feedback])
    if len(c) < MIN_SECONDS or not (np.all(np.isfinite(c)) and np.all(np.isfinite(f))):
        return None
    floor_c, floor_f = float(c.min()), float(f.min())
    spread = max(float(np.median(c - floor_c)), float(np.median(f - floor_f)))
    return Estimate(second, (floor_c - floor_f) / 2, spread / 2, abs(floor_c + floor_f) / 2, floor_c, floor_f)


def over_all(control: Mapping[int, float], feedback: Mapping[int, float]) -> Estimate | None:
    """One estimate over every second both directions have a floor in."""
    both = sorted(set(control) & set(feedback))
    return estimate(control, feedback, both[-1], both[-1] - both[0] + 1) if both else None


def per_second(control: Mapping[int, float], feedback: Mapping[int, float],
               window_s: int = WINDOW_S) -> list[Estimate]:
    """An estimate for every second both directions have a floor, each over the window ending there."""
    out = []
    for s in sorted(set(control) & set(feedback)):
        e = estimate(control, feedback, s, window_s)
        if e is not None:
            out.append(e)
    return out


def floors(arrival_ticks: np.ndarray, delays_ns: np.ndarray, delivered: np.ndarray,
           tick_s: float) -> dict[int, float]:
    """Each second's floor (ms) from an arrival log: the smallest delay of the datagrams delivered
    before that second's ticks."""
    ticks, delays = np.asarray(arrival_ticks)[delivered], np.asarray(delays_ns, dtype=np.float64)[delivered]
    if len(ticks) == 0:
        return {}
    seconds = np.floor(ticks * tick_s + 1e-9).astype(np.int64)
    order = np.lexsort((delays, seconds))
    seconds, delays = seconds[order], delays[order]
    first = np.flatnonzero(np.r_[True, seconds[1:] != seconds[:-1]])
    return {int(s): float(d) / 1e6 for s, d in zip(seconds[first], delays[first], strict=True)}


@dataclass(frozen=True)
class Margin:
    """What an offset does to one direction's playout margin."""

    direction: str
    margin_ms: float
    """L T minus the direction's largest delay, offset-corrected."""
    taken_ms: float
    """How much of it the offset takes (0 for the direction it lengthens)."""


def margins(e: Estimate, control_max_ms: float, feedback_max_ms: float, control_budget_ms: float,
            feedback_budget_ms: float) -> list[Margin]:
    """Each direction's playout margin, its largest delay corrected by the offset: a slave clock
    ahead by theta plays control theta early (the control margin shrinks by theta) and feedback
    reaches a master theta behind (the feedback margin grows by it)."""
    theta = e.offset_ms
    return [Margin("master_to_slave", control_budget_ms - (control_max_ms - theta), max(theta, 0.0)),
            Margin("slave_to_master", feedback_budget_ms - (feedback_max_ms + theta), max(-theta, 0.0))]


def warning(e: Estimate, found: list[Margin], tick_ms: float) -> str | None:
    """One line if the offset, beyond its uncertainty, takes more than MARGIN_FRACTION of a margin
    (and of a tick)."""
    for m in found:
        beyond = m.taken_ms - e.uncertainty_ms
        if beyond > MARGIN_FRACTION * max(m.margin_ms, tick_ms, 0.0):
            return (f"the clocks differ by {e.offset_ms:+.2f} +- {e.uncertainty_ms:.2f} ms (slave minus master): "
                    f"that takes {m.taken_ms:.2f} ms from {m.direction}'s playout margin of "
                    f"{max(m.margin_ms, 0.0):.2f} ms, so its datagrams that come within {m.taken_ms:.2f} ms "
                    "of their playout are late; synchronise the clocks (NTP, PTP)")
    return None
