"""The adaptive regulator (docs/adaptive.md): L follows the measured delays, on both sides at once.

The paper leaves one problem open: a fixed L cannot handle delays beyond it.
Like a VoIP jitter buffer (RFC 3550's jitter estimate, WebRTC's NetEQ), the
adaptive mode measures how late samples become available and raises L when
too many would miss it, and lowers it again (never below the configured L)
once they have stayed early for a while. Unlike an audio buffer, a control
loop must know its own delay: the Smith predictor's model delay has to equal
the loop's. So the master decides, announces each switch for a tick K far
enough ahead that the announcement arrives first, and master, slave and
the master's predictor all switch at K.

Three sans-I/O parts:
- `Playhead`: which sample a receiver plays at each tick while L changes;
  the regulators and the master's predictor share it, so they cannot disagree.
- `AvailabilityWindow`: how many ticks after its own tick each recent sample
  first arrived; its quantile is the L that sample stream needs.
- `AdaptivePolicy`: the master's rule from those needs to the next switch.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

from telemu.common.config import AdaptiveConfig

NONE = -1
"""The schedule block's `tick` when there is no switch to announce or acknowledge."""
MAX_SWITCHES_KEPT = 1000
"""Switches kept for the stats (the count goes on)."""


class Switch(NamedTuple):
    """One change of L, as a receiver took it."""

    at: int
    """The tick it was announced for (K)."""
    applied: int
    """The tick it took effect (K, or later if the announcement came late)."""
    delay: int
    """L from then on, ticks."""


class Playhead:
    """The sample due at each tick, for a delay that changes at announced ticks.

    Raising L by d at tick A holds the last value for d ticks and then plays
    on from where it stopped: no sample is skipped or repeated. Lowering L by
    d skips d samples at once. Either way, after the switch sample k - L
    plays at tick k, as in fixed mode.
    """

    __slots__ = ("_hold_until", "_pending", "delay", "switch_count", "switches")

    def __init__(self, delay: int):
        self.delay = delay
        self._pending: tuple[int, int] | None = None
        self._hold_until = 0
        self.switches: deque[Switch] = deque(maxlen=MAX_SWITCHES_KEPT)
        self.switch_count = 0

    @property
    def pending(self) -> tuple[int, int] | None:
        """(K, L) announced and not yet taken."""
        return self._pending

    def schedule(self, at_tick: int, delay: int) -> None:
        """From tick `at_tick` on, play with delay `delay` (replaces any switch not yet taken)."""
        self._pending = (at_tick, delay)

    def due(self, tick: int) -> int | None:
        """The sequence to play at `tick`, or None while holding for a raise. Ticks come in order."""
        pending = self._pending
        if pending is not None and tick >= pending[0]:
            self._pending = None
            at, delay = pending
            if delay > self.delay:
                self._hold_until = tick + delay - self.delay
            self.delay = delay
            self.switches.append(Switch(at, tick, delay))
            self.switch_count += 1
        if tick < self._hold_until:
            return None
        return tick - self.delay


class AvailabilityWindow:
    """Availability delays (ticks from a sample's own tick to its first arrival), the last `size`.

    A sample travels in 32 datagrams, so it is available when the first of
    them arrives: with redundancy, far earlier than the datagrams' own delays
    suggest. A delay is clipped to `cap` ticks, so the histogram is bounded.
    """

    __slots__ = ("_cap", "_counts", "_ring", "_size")

    def __init__(self, size: int, cap: int):
        self._size = size
        self._ring: deque[int] = deque(maxlen=size)
        self._counts = [0] * (cap + 1)
        self._cap = cap

    def __len__(self) -> int:
        return len(self._ring)

    def add(self, ticks: int) -> None:
        d = min(max(ticks, 0), self._cap)
        ring = self._ring
        if len(ring) == self._size:
            self._counts[ring[0]] -= 1
        ring.append(d)
        self._counts[d] += 1

    def quantile(self, q: float) -> int | None:
        """The least d with at least a share q of the window at or below it; None while it is
        less than a quarter full (too few samples to say)."""
        n = len(self._ring)
        if n < max(1, self._size // 4):
            return None
        target = math.ceil(q * n)
        seen = 0
        for d, count in enumerate(self._counts):
            seen += count
            if seen >= target:
                return d
        return self._cap


class AdaptivePolicy:
    """The master's rule: raise L as soon as the need exceeds it, lower it after a calm spell.

    A need is the window's quantile plus the margin, rounded up to a whole
    step; L stays within [the configured L, max_ms]. One switch is in flight
    at a time: the next is decided only after the slave has acknowledged it.
    """

    def __init__(self, config: AdaptiveConfig, tick_ms: float, base_control: int, base_feedback: int):
        self.quantile = config.quantile
        self.margin = math.ceil(config.margin_ms / tick_ms)
        self.step = max(1, round(config.step_ms / tick_ms))
        self.max = int(config.max_ms / tick_ms)
        self.lead = math.ceil(config.lead_ms / tick_ms)
        self.every = max(1, round(config.decide_every_ms / tick_ms))
        self.lower_after = max(1, round(config.lower_after_ms / config.decide_every_ms))
        self.base = (base_control, base_feedback)
        self._calm = [0, 0]

    def target(self, need: int | None, base: int, current: int) -> int:
        if need is None:
            return current
        wanted = self.step * math.ceil((need + self.margin) / self.step)
        return min(max(base, wanted), self.max)

    def decide(self, k: int, needs: tuple[int | None, int | None],
               current: tuple[int, int]) -> tuple[int, int, int] | None:
        """At tick k (one of every `every`), with the needs and the current (L_c, L_f):
        (K, L_c, L_f) to announce, or None."""
        new = list(current)
        for i in (0, 1):
            t = self.target(needs[i], self.base[i], current[i])
            if t > current[i]:
                new[i], self._calm[i] = t, 0
            elif t < current[i]:
                self._calm[i] += 1
                if self._calm[i] >= self.lower_after:
                    new[i], self._calm[i] = t, 0
            else:
                self._calm[i] = 0
        if tuple(new) == tuple(current):
            return None
        # The announcement travels on the control path: it must arrive before K even if the
        # control delay is already at the larger of the two L_c's.
        return k + max(current[0], new[0]) + self.lead, new[0], new[1]


def furthest_switch(config: AdaptiveConfig, tick_ms: float) -> int:
    """The furthest ahead of its receiver a switch's K may lie: the largest L_c plus the lead."""
    return int(config.max_ms / tick_ms) + math.ceil(config.lead_ms / tick_ms)
