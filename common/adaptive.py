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
- the playhead: which sample a receiver plays at each tick while L changes;
  the regulators and the master's predictor share it, so they cannot disagree.
- the availability window: how many ticks after its own tick each recent
  sample first arrived; its quantile is the L that sample stream needs.
- `AdaptivePolicy`: the master's rule from those needs to the next switch.

The playhead and the window are written once, compiled (common/jit.py), over
named records (`PlayheadState`, `WindowState`): the regulator's own compiled
functions call them (common/regulator.py), and `Playhead` and
`AvailabilityWindow` are the cores' objects over the same records.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from telemu.common.config import AdaptiveConfig
from telemu.common.jit import jit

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


# --- the playhead ------------------------------------------------------------------------------

PLAYHEAD = np.dtype([
    ("delay", np.int64), ("pending", np.bool_), ("pending_at", np.int64), ("pending_delay", np.int64),
    ("hold_until", np.int64), ("switch_count", np.int64),
])
"""L now (ticks); the switch announced and not yet taken (at K, to L); the tick a raise holds until;
the switches taken so far."""


class PlayheadState(NamedTuple):
    head: np.ndarray
    """One PLAYHEAD record."""
    switches: np.ndarray
    """The last MAX_SWITCHES_KEPT switches taken, (at, applied, delay) rows, a ring by switch_count."""


def playhead_state(delay: int) -> PlayheadState:
    head = np.zeros(1, PLAYHEAD)
    head[0]["delay"] = delay
    return PlayheadState(head, np.zeros((MAX_SWITCHES_KEPT, 3), np.int64))


@jit
def playhead_schedule(ph, at_tick, delay):
    """From tick `at_tick` on, play with delay `delay` (replaces any switch not yet taken)."""
    h = ph.head[0]
    h.pending, h.pending_at, h.pending_delay = True, at_tick, delay


@jit
def playhead_due(ph, tick):
    """(holding, seq): the sequence to play at `tick`, unless holding for a raise. Ticks come in order.

    Raising L by d at tick A holds the last value for d ticks and then plays on from where it
    stopped: no sample is skipped or repeated. Lowering L by d skips d samples at once. Either
    way, after the switch sample k - L plays at tick k, as in fixed mode."""
    h = ph.head[0]
    if h.pending and tick >= h.pending_at:
        h.pending = False
        if h.pending_delay > h.delay:
            h.hold_until = tick + h.pending_delay - h.delay
        h.delay = h.pending_delay
        row = ph.switches[h.switch_count % MAX_SWITCHES_KEPT]
        row[0], row[1], row[2] = h.pending_at, tick, h.delay
        h.switch_count += 1
    if tick < h.hold_until:
        return True, 0
    return False, tick - h.delay


def switches_of(ph: PlayheadState) -> list[Switch]:
    """The switches kept, oldest first."""
    count = int(ph.head[0]["switch_count"])
    kept = min(count, MAX_SWITCHES_KEPT)
    rows = [ph.switches[i % MAX_SWITCHES_KEPT] for i in range(count - kept, count)]
    return [Switch(int(at), int(applied), int(delay)) for at, applied, delay in rows]


class Playhead:
    """The sample due at each tick, for a delay that changes at announced ticks: the cores'
    object over a PlayheadState, stepped by `playhead_due`."""

    __slots__ = ("state",)

    def __init__(self, delay: int, state: PlayheadState | None = None):
        self.state = state if state is not None else playhead_state(delay)

    @property
    def _head(self) -> np.void:
        """The record itself, each time: a view kept aside would come apart from it under copy.deepcopy."""
        return self.state.head[0]

    @classmethod
    def over(cls, state: PlayheadState) -> Playhead:
        """The object over an existing state (a regulator's own playhead)."""
        return cls(0, state)

    @property
    def delay(self) -> int:
        return int(self._head["delay"])

    @property
    def switch_count(self) -> int:
        return int(self._head["switch_count"])

    @property
    def pending(self) -> tuple[int, int] | None:
        """(K, L) announced and not yet taken."""
        h = self._head
        return (int(h["pending_at"]), int(h["pending_delay"])) if h["pending"] else None

    @property
    def switches(self) -> list[Switch]:
        return switches_of(self.state)

    @property
    def last_switch(self) -> Switch | None:
        count = self.switch_count
        if not count:
            return None
        at, applied, delay = self.state.switches[(count - 1) % MAX_SWITCHES_KEPT]
        return Switch(int(at), int(applied), int(delay))

    def schedule(self, at_tick: int, delay: int) -> None:
        playhead_schedule(self.state, at_tick, delay)

    def due(self, tick: int) -> int | None:
        """The sequence to play at `tick`, or None while holding for a raise. Ticks come in order."""
        holding, seq = playhead_due(self.state, tick)
        return None if holding else int(seq)


# --- the availability window --------------------------------------------------------------------

WINDOW = np.dtype([("size", np.int64), ("cap", np.int64), ("head", np.int64), ("length", np.int64)])
"""How many delays the window keeps, the largest it tells apart, where the oldest is, how many it holds."""


class WindowState(NamedTuple):
    scalars: np.ndarray
    """One WINDOW record."""
    ring: np.ndarray
    """The delays, in arrival order from `head` on."""
    counts: np.ndarray
    """counts[d]: how many of them are d ticks (cap + 1 bins)."""


def window_state(size: int, cap: int) -> WindowState:
    """A window of the last `size` availability delays, clipped to `cap` ticks; size 0 keeps none."""
    scalars = np.zeros(1, WINDOW)
    scalars[0]["size"], scalars[0]["cap"] = size, cap
    return WindowState(scalars, np.zeros(max(size, 1), np.int64), np.zeros(cap + 1, np.int64))


@jit
def window_add(w, ticks):
    """One sample's availability delay, in ticks (clipped to 0..cap)."""
    s = w.scalars[0]
    if s.size == 0:
        return
    d = min(max(ticks, 0), s.cap)
    if s.length == s.size:
        w.counts[w.ring[s.head]] -= 1
        w.ring[s.head] = d
        s.head = (s.head + 1) % s.size
    else:
        w.ring[(s.head + s.length) % s.size] = d
        s.length += 1
    w.counts[d] += 1


@jit
def window_quantile(w, q):
    """The least d with at least a share q of the window at or below it; -1 while it is less
    than a quarter full (too few samples to say)."""
    s = w.scalars[0]
    n = s.length
    if n < max(1, s.size // 4):
        return -1
    target = math.ceil(q * n)
    seen = 0
    for d in range(s.cap + 1):
        seen += w.counts[d]
        if seen >= target:
            return d
    return s.cap


class AvailabilityWindow:
    """Availability delays (ticks from a sample's own tick to its first arrival), the last `size`.

    A sample travels in 32 datagrams, so it is available when the first of
    them arrives: with redundancy, far earlier than the datagrams' own delays
    suggest. A delay is clipped to `cap` ticks, so the histogram is bounded.
    The cores' object over a WindowState.
    """

    __slots__ = ("state",)

    def __init__(self, size: int, cap: int, state: WindowState | None = None):
        self.state = state if state is not None else window_state(size, cap)

    @classmethod
    def over(cls, state: WindowState) -> AvailabilityWindow:
        """The object over an existing state (a regulator's own window)."""
        return cls(0, 0, state)

    def __len__(self) -> int:
        return int(self.state.scalars[0]["length"])

    def add(self, ticks: int) -> None:
        window_add(self.state, ticks)

    def quantile(self, q: float) -> int | None:
        """The least d with at least a share q of the window at or below it; None while it is
        less than a quarter full."""
        d = int(window_quantile(self.state, q))
        return None if d < 0 else d


# --- the master's rule --------------------------------------------------------------------------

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
