"""The slave's side of the adaptive regulator (docs/adaptive.md): it takes the master's switches
of L_c and reports its own measured need, and which switch it applied, when.

The follower's rules are written once, compiled, over its record and the slave's own
RegulatorState (common/adaptive.py's `follower_valid`, `follower_take`, `follower_report`: the
compiled wire calls them too); `ScheduleFollower` is the cores' object over them.
"""

from __future__ import annotations

from telemu.common.adaptive import (
    NONE,
    follower_record,
    follower_report,
    follower_take,
    follower_valid,
    schedule_numbers,
)
from telemu.common.config import LoopTiming
from telemu.common.jit import FastCall


class ScheduleFollower:
    """The slave's follower: its numbers, its record, and the slave's regulator."""

    def __init__(self, timing: LoopTiming, regulator):
        self.numbers = schedule_numbers(timing.regulator.tuning, timing.tick_ms, timing.control_ticks,
                                        timing.feedback_ticks, timing.regulator.cells)
        self.regulator = regulator
        self.record = follower_record()
        self._valid, self._take, self._report = (FastCall(f) for f in (follower_valid, follower_take, follower_report))
        """What each tick or datagram calls, past numba's dispatch (common/jit.py)."""

    def valid(self, block: tuple[int, int, int], tick: int) -> bool:
        return bool(self._valid(self.numbers, *block, tick))

    def quiet_block(self) -> tuple[int, int, int]:
        n = self.numbers
        return NONE, n.base_control, n.base_feedback

    def take(self, block: tuple[int, int, int], tick: int) -> None:
        self._take(self.record, self.regulator.state, block[0], block[1])

    def report(self, k: int) -> tuple[int, int, int]:
        at, need, late_by = self._report(self.numbers, self.record, self.regulator.state, k)
        return int(at), int(need), int(late_by)
