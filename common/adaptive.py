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
the named fields of a record (PLAYHEAD_FIELDS, WINDOW_FIELDS) and an array:
the regulator's own record has both (common/regulator.py), and `Playhead`
and `AvailabilityWindow` are the cores' objects over the same state.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from telemu.common.config import AdaptiveConfig
from telemu.common.jit import inline, jit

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

PLAYHEAD_FIELDS = [
    ("delay", np.int64), ("pending", np.bool_), ("pending_at", np.int64), ("pending_delay", np.int64),
    ("hold_until", np.int64), ("switch_count", np.int64),
]
"""A playhead's scalars: L now (ticks); the switch announced and not yet taken (at K, to L); the tick
a raise holds until; the switches taken so far. A record with these fields, and an array of the
last MAX_SWITCHES_KEPT switches taken ((at, applied, delay) rows, a ring by switch_count), is a
playhead: the regulator's own record has them (common/regulator.py), and PLAYHEAD is one alone
(the master's predictor, master/adaptive.py)."""
PLAYHEAD = np.dtype(PLAYHEAD_FIELDS)


def switch_rows() -> np.ndarray:
    return np.zeros((MAX_SWITCHES_KEPT, 3), np.int64)


@jit
def playhead_schedule(h, at_tick, delay):
    """From tick `at_tick` on, play with delay `delay` (replaces any switch not yet taken)."""
    h.pending, h.pending_at, h.pending_delay = True, at_tick, delay


@inline
def playhead_due(h, switches, tick):
    """(holding, seq): the sequence to play at `tick`, unless holding for a raise. Ticks come in order.

    Raising L by d at tick A holds the last value for d ticks and then plays on from where it
    stopped: no sample is skipped or repeated. Lowering L by d skips d samples at once. Either
    way, after the switch sample k - L plays at tick k, as in fixed mode."""
    if h.pending and tick >= h.pending_at:
        h.pending = False
        if h.pending_delay > h.delay:
            h.hold_until = tick + h.pending_delay - h.delay
        h.delay = h.pending_delay
        row = switches[h.switch_count % MAX_SWITCHES_KEPT]
        row[0], row[1], row[2] = h.pending_at, tick, h.delay
        h.switch_count += 1
    if tick < h.hold_until:
        return True, 0
    return False, tick - h.delay


class Playhead:
    """The sample due at each tick, for a delay that changes at announced ticks: the cores'
    object over a playhead's record (`head`, one element of an array with PLAYHEAD_FIELDS) and
    its switches, stepped by `playhead_due`."""

    __slots__ = ("head", "switch_rows")

    def __init__(self, delay: int, head: np.ndarray | None = None, switches: np.ndarray | None = None):
        if head is None:
            head = np.zeros(1, PLAYHEAD)
            head[0]["delay"] = delay
        self.head = head
        self.switch_rows = switches if switches is not None else switch_rows()

    @property
    def _head(self) -> np.void:
        return self.head[0]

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
        """The switches kept, oldest first."""
        count = self.switch_count
        kept = min(count, MAX_SWITCHES_KEPT)
        rows = self.switch_rows[[i % MAX_SWITCHES_KEPT for i in range(count - kept, count)]].tolist()
        return [Switch(at, applied, delay) for at, applied, delay in rows]

    @property
    def last_switch(self) -> Switch | None:
        count = self.switch_count
        if not count:
            return None
        at, applied, delay = self.switch_rows[(count - 1) % MAX_SWITCHES_KEPT].tolist()
        return Switch(at, applied, delay)

    def schedule(self, at_tick: int, delay: int) -> None:
        playhead_schedule(self._head, at_tick, delay)

    def due(self, tick: int) -> int | None:
        """The sequence to play at `tick`, or None while holding for a raise. Ticks come in order."""
        holding, seq = playhead_due(self._head, self.switch_rows, tick)
        return None if holding else int(seq)


# --- the availability window --------------------------------------------------------------------

WINDOW_FIELDS = [("window_size", np.int64), ("window_cap", np.int64), ("window_head", np.int64),
                 ("window_length", np.int64)]
"""A window's scalars: how many delays it keeps, the largest it tells apart, where the oldest is, how
many it holds. With an int64 array of window_size + window_cap + 1 (the delays, in arrival order
from window_head on, then how many of them are d ticks for each d), a record with these fields is a
window (the regulator's own, common/regulator.py)."""


def window_array(size: int, cap: int) -> np.ndarray:
    return np.zeros(size + cap + 1, np.int64)


@inline
def window_add(w, window, ticks):
    """One sample's availability delay, in ticks (clipped to 0..cap); nothing for a size-0 window."""
    size = w.window_size
    if size == 0:
        return
    d = min(max(ticks, 0), w.window_cap)
    if w.window_length == size:
        window[size + window[w.window_head]] -= 1
        window[w.window_head] = d
        w.window_head = (w.window_head + 1) % size
    else:
        window[(w.window_head + w.window_length) % size] = d
        w.window_length += 1
    window[size + d] += 1


@jit
def window_quantile(w, window, q):
    """The least d with at least a share q of the window at or below it; -1 while it is less
    than a quarter full (too few samples to say)."""
    size, n = w.window_size, w.window_length
    if n < max(1, size // 4):
        return -1
    target = math.ceil(q * n)
    seen = 0
    for d in range(w.window_cap + 1):
        seen += window[size + d]
        if seen >= target:
            return d
    return w.window_cap


class AvailabilityWindow:
    """Availability delays (ticks from a sample's own tick to its first arrival), the last `size`.

    A sample travels in 32 datagrams, so it is available when the first of
    them arrives: with redundancy, far earlier than the datagrams' own delays
    suggest. A delay is clipped to `cap` ticks, so the histogram is bounded.
    The cores' object over a window's record and array.
    """

    __slots__ = ("record", "window")

    def __init__(self, size: int, cap: int, record: np.ndarray | None = None, window: np.ndarray | None = None):
        if record is None:
            record = np.zeros(1, np.dtype(WINDOW_FIELDS))
            record[0]["window_size"], record[0]["window_cap"] = size, cap
        self.record = record
        self.window = window if window is not None else window_array(size, cap)

    def __len__(self) -> int:
        return int(self.record[0]["window_length"])

    def add(self, ticks: int) -> None:
        window_add(self.record[0], self.window, ticks)

    def quantile(self, q: float) -> int | None:
        """The least d with at least a share q of the window at or below it; None while it is
        less than a quarter full."""
        d = int(window_quantile(self.record[0], self.window, q))
        return None if d < 0 else d


# --- the schedule: the master's rule, and what each side's block says ---------------------------

class ScheduleNumbers(NamedTuple):
    """The adaptive regulator's numbers in ticks (common/config.py's AdaptiveConfig), for both sides."""

    quantile: float
    """The share of a stream's samples that must be available in time: its window's quantile is its need."""
    margin: int
    """Added to a need before it is rounded up to a step."""
    step: int
    most: int
    """The largest L either way."""
    lead: int
    """A switch takes effect this long after the larger L_c could deliver its announcement."""
    every: int
    """Decide (and measure the slave's need) every this many ticks."""
    lower_after: int
    """Decisions in a row with a lower need before L is lowered."""
    base_control: int
    base_feedback: int
    """The configured L_c and L_f: L never goes below them."""
    furthest: int
    """The furthest ahead of its receiver a switch's K may lie: the largest L_c plus the lead."""
    cells: int
    """The regulator's cells, the bound of a plausible need."""


def schedule_numbers(config: AdaptiveConfig, tick_ms: float, base_control: int, base_feedback: int,
                     cells: int) -> ScheduleNumbers:
    most = int(config.max_ms / tick_ms)
    lead = math.ceil(config.lead_ms / tick_ms)
    return ScheduleNumbers(
        quantile=config.quantile, margin=math.ceil(config.margin_ms / tick_ms),
        step=max(1, round(config.step_ms / tick_ms)), most=most, lead=lead,
        every=max(1, round(config.decide_every_ms / tick_ms)),
        lower_after=max(1, round(config.lower_after_ms / config.decide_every_ms)),
        base_control=base_control, base_feedback=base_feedback, furthest=most + lead, cells=cells)


LEADER_FIELDS = [
    ("control", np.int64), ("feedback", np.int64), ("announced_at", np.int64), ("announced_control", np.int64),
    ("announced_feedback", np.int64), ("acknowledged", np.int64), ("slave_need", np.int64),
    ("late_switches", np.int64), ("calm_control", np.int64), ("calm_feedback", np.int64), ("decisions", np.int64),
]
"""The master's side of the schedule: (L_c, L_f) now; the block every control datagram carries, (K,
L_c, L_f) of the newest switch (K = NONE before the first); the newest K the slave acknowledged; the
slave's need for L_c (-1 while unknown); switches the slave took after K; each direction's decisions
in a row with a lower need; the switches decided. With an array of the first MAX_DECISIONS_KEPT
decisions ((decided, K, L_c, L_f) rows), a record with these fields is a leader (master/adaptive.py)."""
MAX_DECISIONS_KEPT = 1000


def leader_record(control_ticks: int, feedback_ticks: int) -> np.ndarray:
    """A leader at the configured (L_c, L_f), with nothing announced, acknowledged or measured yet."""
    out = np.zeros(1, np.dtype(LEADER_FIELDS))
    r = out[0]
    r["control"], r["announced_control"] = control_ticks, control_ticks
    r["feedback"], r["announced_feedback"] = feedback_ticks, feedback_ticks
    r["announced_at"], r["acknowledged"], r["slave_need"] = NONE, NONE, -1
    return out

FOLLOWER_FIELDS = [("taken", np.int64), ("need", np.int64)]
"""The slave's side: the newest K received (a switch pending or applied), and its need for L_c as
its blocks report it (the quantile + 1; 0 while unknown)."""


@inline
def target(n, need, base, current):
    """The L a need asks for (need < 0: unknown, keep `current`): the need plus the margin, rounded
    up to a whole step, within [base, most]."""
    if need < 0:
        return current
    wanted = n.step * math.ceil((need + n.margin) / n.step)
    return min(max(base, wanted), n.most)


@inline
def _moved(n, wanted, current, calm):
    """(L, calm) after a decision: raised at once, lowered after lower_after calm decisions."""
    if wanted > current:
        return wanted, 0
    if wanted < current:
        calm += 1
        if calm >= n.lower_after:
            return wanted, 0
        return current, calm
    return current, 0


@jit
def decide(n, leader, k, need_control, need_feedback):
    """The master's rule at tick k, one of every `every`, with each direction's need (-1 unknown):
    raise L as soon as the need exceeds it, lower it after a calm spell. A switch decided is
    announced (K, L_c, L_f) and becomes the current (L_c, L_f); True if one was."""
    m = leader[0]
    control, m.calm_control = _moved(n, target(n, need_control, n.base_control, m.control), m.control,
                                     m.calm_control)
    feedback, m.calm_feedback = _moved(n, target(n, need_feedback, n.base_feedback, m.feedback), m.feedback,
                                       m.calm_feedback)
    if control == m.control and feedback == m.feedback:
        return False
    # The announcement travels on the control path: it must arrive before K even if the
    # control delay is already at the larger of the two L_c's.
    m.announced_at = k + max(m.control, control) + n.lead
    m.announced_control, m.announced_feedback = control, feedback
    m.control, m.feedback = control, feedback
    return True


# --- what each side's schedule block says ---------------------------------------------------------
# The master's control datagrams carry (K, L_c, L_f), the slave's feedback (K acknowledged, need + 1,
# how late it was applied); each receiver judges a block before the samples and takes it after them
# (common/endpoint.py's Inbox, the compiled wire and the kernel alike).

@jit
def leader_valid(n, leader, acked, need, late_by):
    """Whether a feedback datagram's block (the K acknowledged, the need + 1, how late) is in range."""
    m = leader[0]
    return (acked == NONE or 0 <= acked <= m.announced_at) and need <= n.cells + 1 and late_by <= 4 * n.cells


@jit
def leader_take(leader, acked, need, late_by):
    """A valid feedback block: the slave's need, and the newest K it acknowledged (late or not)."""
    m = leader[0]
    m.slave_need = need - 1 if need else -1
    if acked > m.acknowledged:
        m.acknowledged = acked
        if late_by:
            m.late_switches += 1


@jit
def follower_valid(n, at, control, feedback, tick):
    """Whether a control datagram's block (K, L_c, L_f) is in range before slave tick `tick`."""
    if not (n.base_control <= control <= n.most and n.base_feedback <= feedback <= n.most):
        return False
    return at == NONE or 0 <= at <= tick + n.furthest


@jit
def follower_take(follower, rx, at, control):
    """A valid block: a newer switch is scheduled; repeats and reordered older ones change nothing."""
    f = follower[0]
    if at > f.taken:
        f.taken = at
        playhead_schedule(rx.scalars[0], at, control)


@jit
def follower_report(n, follower, rx, k):
    """The feedback's schedule block at tick k: the K of the newest switch applied, the need for L_c
    (+1, 0 unknown), and how late it was applied. The need is measured as often as the master
    decides. Acknowledging only what has been applied keeps the master from announcing the next
    switch while this one is still pending."""
    f = follower[0]
    r = rx.scalars[0]
    if k % n.every == 0:
        need = window_quantile(r, rx.window, n.quantile)
        f.need = 0 if need < 0 else need + 1
    if r.switch_count == 0:
        return NONE, f.need, 0
    last = rx.switches[(r.switch_count - 1) % MAX_SWITCHES_KEPT]
    return last[0], f.need, last[1] - last[0]


class Schedule(NamedTuple):
    """The adaptive regulator as a compiled engine runs it (docs/adaptive.md): its numbers, the
    master's leader (with its decisions and the predictor's model delay, master/adaptive.py), the
    slave's follower, and, in virtual time, the block each sender put in each datagram, by seq.
    `on` False in fixed mode, where nothing else is read."""

    on: bool
    numbers: tuple
    """ScheduleNumbers."""
    leader: np.ndarray
    decisions: np.ndarray
    delayed: tuple
    """The predictor's DelayedModel (master/adaptive.py); NO_DELAYED for a scheme that does not predict."""
    predicts: bool
    follower: np.ndarray
    control_blocks: np.ndarray
    feedback_blocks: np.ndarray
    """(K, L_c, L_f) the master sent; (K acknowledged, need + 1, late by) the slave sent (the kernel's)."""


def schedule(timing: Any, delayed: tuple = (), predicts: bool = False, blocks: int = 1) -> Schedule:
    """A compiled engine's Schedule for `timing` (common/config.py's LoopTiming): the adaptive
    regulator's records as the cores' objects start them, or, in fixed mode, ones never read.
    `delayed` is the master's model delay (master/adaptive.py) when its scheme `predicts`;
    `blocks` the ticks whose blocks the kernel keeps."""
    on = timing.regulator.mode == "adaptive"
    rows = blocks if on else 1
    return Schedule(on, schedule_numbers(timing.regulator.tuning, timing.tick_ms, timing.control_ticks,
                                         timing.feedback_ticks, timing.regulator.cells),
                    leader_record(timing.control_ticks, timing.feedback_ticks),
                    np.zeros((MAX_DECISIONS_KEPT, 4), np.int64), delayed, on and predicts, follower_record(),
                    np.zeros((rows, 3), np.int64), np.zeros((rows, 3), np.int64))


def follower_record() -> np.ndarray:
    """A follower that has taken no switch yet."""
    out = np.zeros(1, np.dtype(FOLLOWER_FIELDS))
    out[0]["taken"] = NONE
    return out


@inline
def block_valid(sched, receives_control, a, b, c, tick):
    """Whether a block is in range for its receiver: the slave (`receives_control`) or the master."""
    if receives_control:
        return follower_valid(sched.numbers, a, b, c, tick)
    return leader_valid(sched.numbers, sched.leader, a, b, c)


@inline
def take_block(sched, receives_control, a, b, c, rx):
    """An accepted datagram's block, taken by the slave's follower (its regulator rx) or the master's leader."""
    if receives_control:
        follower_take(sched.follower, rx, a, b)
    else:
        leader_take(sched.leader, a, b, c)
