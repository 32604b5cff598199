"""The master's side of the adaptive regulator (docs/adaptive.md).

`ScheduleLeader` decides each switch of (L_c, L_f) from the slave's
measured need for L_c and its own for L_f (common/adaptive.py), announces it
in every control datagram until the slave acknowledges it, and switches its
own feedback regulator and the predictor's model delay at the same tick K.

`ScheduledDelay` is the predictor's delayed model output while L changes.
A Smith predictor compares the feedback with its delay-free model delayed
by the round trip, y_m(k - L_rt). Here the played feedback is the slave's
sample of tick s (its sequence), and the slave model at s has taken the
inputs up to the one the slave's playhead gave it at s - 1; so the
predictor compares it with y_m at that many inputs, c(s), on the slave's
own schedule (the same `Playhead`, fed the same announced switches). While
L is fixed and the feedback arrives this is y_m(k - L_rt) exactly. Across
a switch it is still the loop's real delay, and what a switch does to the
slave (the value held while L grows, the inputs skipped when it shrinks)
shows in the correction term, which the loop then removes like any other
disturbance.
"""

from __future__ import annotations

from typing import Any

from telemu.common.adaptive import NONE, AdaptivePolicy, Playhead
from telemu.common.regulator import DelayRegulator
from telemu.master.config import MasterSetup
from telemu.master.schemes import SCHEMES

KEPT_TICKS = 4096
"""Model outputs kept: more than the largest L_rt (cells <= 1024 each way) plus an outage's hold."""


class ScheduledDelay:
    """y_m at the inputs the played feedback's slave tick had taken; a `_Delayed` in adaptive mode."""

    def __init__(self, control_ticks: int):
        self.playhead = Playhead(control_ticks)
        """The slave's L_c schedule, as the master announced it."""
        self._y = [0.0] * KEPT_TICKS
        """y_m(j) by master tick j."""
        self._taken = [0] * KEPT_TICKS
        """c(s): the inputs the slave model had taken before slave tick s (negative: none yet)."""
        self._taken[0] = -control_ticks
        self._next = 0
        self._played = -1 - control_ticks
        """The sample the slave played last (negative before its first)."""
        self.feedback_seq = NONE
        """The slave tick of the feedback value the master plays now (set by the core each tick)."""

    def push(self, y: float) -> float:
        """y = y_m(k) at master tick k; returns y_m(c(s)) for the played feedback's tick s."""
        k = self._next
        self._y[k % KEPT_TICKS] = y
        due = self.playhead.due(k)  # what the slave plays at its tick k
        if due is not None:
            self._played = due
        self._taken[(k + 1) % KEPT_TICKS] = self._played + 1
        self._next = k + 1
        return self.model_output(self.feedback_seq)

    def model_output(self, seq: int) -> float:
        """y_m(c(seq)): 0 (the model's initial angle) before the first input, and within the kept range."""
        if seq < 0:
            return 0.0
        seq = min(max(seq, self._next - KEPT_TICKS + 1), self._next)
        taken = self._taken[seq % KEPT_TICKS]
        if taken < 0:
            return 0.0
        return self._y[max(taken, self._next - KEPT_TICKS) % KEPT_TICKS]


class ScheduleLeader:
    """Decides, announces and takes the switches; the slave follows (slave/core.py)."""

    def __init__(self, setup: MasterSetup, regulator: DelayRegulator, delayed: ScheduledDelay | None):
        timing = setup.timing
        adaptive = timing.regulator.tuning
        self.policy = AdaptivePolicy(adaptive, timing.tick_ms, timing.control_ticks, timing.feedback_ticks)
        self.quantile = adaptive.quantile
        if regulator.window is None or regulator.playhead is None:
            raise ValueError("the schedule leader needs an adaptive regulator (its window and playhead)")
        self.regulator = regulator
        self.window, self.playhead = regulator.window, regulator.playhead
        self.delayed = delayed
        self.current = (timing.control_ticks, timing.feedback_ticks)
        self.announced = (NONE, *self.current)
        """The schedule block every control datagram carries: (K, L_c, L_f) of the newest switch."""
        self.acknowledged = NONE
        self.slave_need: int | None = None
        self._cells = timing.regulator.cells
        self.late_switches = 0
        """Switches the slave took after K (its announcement came late): the model delay was off meanwhile."""
        self.decided: list[dict[str, int]] = []

    def valid(self, block: tuple[int, int, int], tick: int) -> bool:
        acked, need, late_by = block
        return (acked == NONE or 0 <= acked <= self.announced[0]) and need <= self._cells + 1 \
            and late_by <= 4 * self._cells

    def quiet_block(self) -> tuple[int, int, int]:
        return NONE, 0, 0

    def take(self, block: tuple[int, int, int], tick: int) -> None:
        acked, need, late_by = block
        self.slave_need = need - 1 if need else None
        if acked > self.acknowledged:
            self.acknowledged = acked
            if late_by:
                self.late_switches += 1

    def before_tick(self, k: int) -> None:
        """Decide at tick k; a new switch only once the last one is acknowledged."""
        if k % self.policy.every or (self.announced[0] != NONE and self.acknowledged < self.announced[0]):
            return
        own = self.window.quantile(self.quantile)
        decision = self.policy.decide(k, (self.slave_need, own), self.current)
        if decision is None:
            return
        at, control, feedback = decision
        self.announced = decision
        self.current = (control, feedback)
        self.playhead.schedule(at, feedback)
        if self.delayed is not None:
            self.delayed.playhead.schedule(at, control)
        if len(self.decided) < 1000:
            self.decided.append({"decided": k, "at": at, "control_ticks": control, "feedback_ticks": feedback})

    def stats(self) -> dict[str, Any]:
        return {"decided_switches": self.decided, "late_switches": self.late_switches,
                "slave_need_ticks": self.slave_need}


def scheduled_delay_for(setup: MasterSetup) -> ScheduledDelay | None:
    """The predictor's model delay, when the regulator is adaptive and the configuration predicts."""
    scheme = SCHEMES.get(setup.master.configuration)
    if setup.timing.regulator.mode != "adaptive" or scheme is None or not scheme.predicts:
        return None
    return ScheduledDelay(setup.timing.control_ticks)
