"""The slave's side of the adaptive regulator (docs/adaptive.md): it takes the master's switches
of L_c and reports its own measured need, and which switch it applied, when.

Written once, compiled (common/jit.py), over a follower's record (common/adaptive.py's
FOLLOWER_FIELDS) and the slave's own RegulatorState; `ScheduleFollower` is the cores' object
over them.
"""

from __future__ import annotations

import numpy as np

from telemu.common.adaptive import (
    FOLLOWER_FIELDS,
    MAX_SWITCHES_KEPT,
    NONE,
    playhead_schedule,
    schedule_numbers,
    window_quantile,
)
from telemu.common.config import LoopTiming
from telemu.common.jit import FastCall, RecordView, jit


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


_valid, _take, _report = (FastCall(f) for f in (follower_valid, follower_take, follower_report))
"""What the cores call each tick or datagram, past numba's dispatch (common/jit.py)."""


class ScheduleFollower:
    """The slave's follower: its numbers, its record, and the slave's regulator."""

    def __init__(self, timing: LoopTiming, regulator):
        self.numbers = schedule_numbers(timing.regulator.tuning, timing.tick_ms, timing.control_ticks,
                                        timing.feedback_ticks, timing.regulator.cells)
        self.regulator = regulator
        self.record = np.zeros(1, np.dtype(FOLLOWER_FIELDS))
        self.record[0]["taken"] = NONE

    _r = RecordView("record")

    @property
    def taken(self) -> int:
        """The newest K received (a switch pending or applied)."""
        return int(self._r["taken"])

    def valid(self, block: tuple[int, int, int], tick: int) -> bool:
        return bool(_valid(self.numbers, *block, tick))

    def quiet_block(self) -> tuple[int, int, int]:
        n = self.numbers
        return NONE, n.base_control, n.base_feedback

    def take(self, block: tuple[int, int, int], tick: int) -> None:
        _take(self.record, self.regulator.state, block[0], block[1])

    def report(self, k: int) -> tuple[int, int, int]:
        at, need, late_by = _report(self.numbers, self.record, self.regulator.state, k)
        return int(at), int(need), int(late_by)
