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

Both are written once in the subset numba compiles, over records (`leader_*`
over common/adaptive.py's LEADER_FIELDS, `delayed_push` over a DelayedModel):
the objects here call them from the cores, telemu/compiled_kernel.py from
its loop.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from telemu.common.adaptive import (
    MAX_DECISIONS_KEPT,
    NONE,
    PLAYHEAD,
    Playhead,
    decide,
    leader_record,
    leader_take,
    leader_valid,
    playhead_due,
    playhead_schedule,
    schedule_numbers,
    switch_rows,
    window_quantile,
)
from telemu.common.jit import FastCall, RecordView, jit
from telemu.common.regulator import DelayRegulator
from telemu.master.config import MasterSetup
from telemu.master.schemes import SCHEMES

KEPT_TICKS = 4096
"""Model outputs kept: more than the largest L_rt (cells <= 1024 each way) plus an outage's hold."""


# --- the predictor's model delay ---------------------------------------------------------------

DELAYED_FIELDS = [("next", np.int64), ("played", np.int64), ("feedback_seq", np.int64)]
"""The next master tick; the sample the slave played last on its schedule (negative before its
first); the slave tick of the feedback value the master plays now (NONE before any)."""


class DelayedModel(NamedTuple):
    """y_m on the slave's schedule: the playhead of the slave's L_c as the master announced it, y_m(j)
    by master tick j, and c(s), the inputs the slave model had taken before slave tick s."""

    head: np.ndarray
    switches: np.ndarray
    y: np.ndarray
    taken: np.ndarray
    scalars: np.ndarray


def delayed_model(control_ticks: int) -> DelayedModel:
    head = np.zeros(1, PLAYHEAD)
    head[0]["delay"] = control_ticks
    taken = np.zeros(KEPT_TICKS, np.int64)
    taken[0] = -control_ticks
    scalars = np.zeros(1, np.dtype(DELAYED_FIELDS))
    scalars[0]["played"], scalars[0]["feedback_seq"] = -1 - control_ticks, NONE
    return DelayedModel(head, switch_rows(), np.zeros(KEPT_TICKS), taken, scalars)


@jit
def delayed_push(d, y, feedback_seq):
    """y = y_m(k) at master tick k, whose played feedback is the slave's sample of tick
    `feedback_seq`; returns y_m(c(feedback_seq))."""
    s = d.scalars[0]
    s.feedback_seq = feedback_seq
    k = s.next
    d.y[k % KEPT_TICKS] = y
    holding, due = playhead_due(d.head[0], d.switches, k)  # what the slave plays at its tick k
    if not holding:
        s.played = due
    d.taken[(k + 1) % KEPT_TICKS] = s.played + 1
    s.next = k + 1
    return delayed_output(d, s.feedback_seq)


@jit
def delayed_output(d, seq):
    """y_m(c(seq)): 0 (the model's initial angle) before the first input, and within the kept range."""
    if seq < 0:
        return 0.0
    now = d.scalars[0].next
    seq = min(max(seq, now - KEPT_TICKS + 1), now)
    taken = d.taken[seq % KEPT_TICKS]
    if taken < 0:
        return 0.0
    return d.y[max(taken, now - KEPT_TICKS) % KEPT_TICKS]


class ScheduledDelay:
    """y_m at the inputs the played feedback's slave tick had taken; a `_Delayed` in adaptive mode:
    the cores' object over a DelayedModel."""

    def __init__(self, control_ticks: int):
        self.model = delayed_model(control_ticks)
        self.playhead = Playhead(0, self.model.head, self.model.switches)
        """The slave's L_c schedule, as the master announced it."""
        self.feedback_seq = NONE
        """The slave tick of the feedback value played now, for `push` (Controller.update's callers set
        it; the master core's compiled tick passes its own to `delayed_push`)."""
        self._push = FastCall(delayed_push)
        """Each tick's call, past numba's dispatch (common/jit.py)."""

    def push(self, y: float) -> float:
        """y = y_m(k) at the next master tick; returns y_m(c(s)) for the played feedback's tick s."""
        return float(self._push(self.model, y, self.feedback_seq))


# --- the leader ------------------------------------------------------------------------------

@jit
def leader_before_tick(n, leader, decisions, rx, delayed, k):
    """Decide at tick k (one of every `every`), a new switch only once the last one is
    acknowledged; a switch decided is taken by the master's feedback regulator `rx` and by the
    predictor's model delay `delayed` (a DelayedModel; one with no head for a scheme without).
    True if one was."""
    m = leader[0]
    if k % n.every or (m.announced_at != NONE and m.acknowledged < m.announced_at):
        return False
    own = window_quantile(rx.scalars[0], rx.window, n.quantile)
    if not decide(n, leader, k, m.slave_need, own):
        return False
    playhead_schedule(rx.scalars[0], m.announced_at, m.announced_feedback)
    if len(delayed.head):
        playhead_schedule(delayed.head[0], m.announced_at, m.announced_control)
    if m.decisions < MAX_DECISIONS_KEPT:
        row = decisions[m.decisions]
        row[0], row[1], row[2], row[3] = k, m.announced_at, m.announced_control, m.announced_feedback
    m.decisions += 1
    return True


NO_DELAYED = DelayedModel(np.zeros(0, PLAYHEAD), switch_rows(), np.zeros(1), np.zeros(1, np.int64),
                          np.zeros(1, np.dtype(DELAYED_FIELDS)))
"""What `leader_before_tick` is given for a scheme that does not predict."""


class ScheduleLeader:
    """Decides, announces and takes the switches; the slave follows (slave/adaptive.py). The
    cores' object over a leader's record (common/adaptive.py's LEADER_FIELDS)."""

    def __init__(self, setup: MasterSetup, regulator: DelayRegulator, delayed: ScheduledDelay | None):
        timing = setup.timing
        if regulator.window is None or regulator.playhead is None:
            raise ValueError("the schedule leader needs an adaptive regulator (its window and playhead)")
        self.numbers = schedule_numbers(timing.regulator.tuning, timing.tick_ms, timing.control_ticks,
                                        timing.feedback_ticks, timing.regulator.cells)
        self.regulator = regulator
        self.delayed = delayed
        self.record = leader_record(timing.control_ticks, timing.feedback_ticks)
        self.announced = (NONE, timing.control_ticks, timing.feedback_ticks)
        """The schedule block every control datagram carries: (K, L_c, L_f) of the newest switch."""
        self.decisions = np.zeros((MAX_DECISIONS_KEPT, 4), np.int64)
        self._delayed_model = delayed.model if delayed is not None else NO_DELAYED
        self._valid, self._take, self._before_tick = (FastCall(f) for f in (leader_valid, leader_take,
                                                                             leader_before_tick))
        """What each tick or datagram calls, past numba's dispatch (common/jit.py)."""

    _r = RecordView("record")

    @property
    def late_switches(self) -> int:
        """Switches the slave took after K (its announcement came late): the model delay was off meanwhile."""
        return int(self._r["late_switches"])

    def valid(self, block: tuple[int, int, int], tick: int) -> bool:
        return bool(self._valid(self.numbers, self.record, *block))

    def quiet_block(self) -> tuple[int, int, int]:
        return NONE, 0, 0

    def take(self, block: tuple[int, int, int], tick: int) -> None:
        self._take(self.record, *block)

    def before_tick(self, k: int) -> None:
        """Decide at tick k; a new switch only once the last one is acknowledged."""
        if self._before_tick(self.numbers, self.record, self.decisions, self.regulator.state, self._delayed_model, k):
            r = self._r
            self.announced = (int(r["announced_at"]), int(r["announced_control"]), int(r["announced_feedback"]))

    def stats(self) -> dict[str, Any]:
        return leader_stats(self.record, self.decisions)


def leader_stats(leader: np.ndarray, decisions: np.ndarray) -> dict[str, Any]:
    """What the master's stats say of its leader: the switches decided (the first
    MAX_DECISIONS_KEPT), those the slave took late, and the slave's last need (None unknown)."""
    r = leader[0]
    kept = min(int(r["decisions"]), MAX_DECISIONS_KEPT)
    decided = [{"decided": k, "at": at, "control_ticks": control, "feedback_ticks": feedback}
               for k, at, control, feedback in decisions[:kept].tolist()]
    need = int(r["slave_need"])
    return {"decided_switches": decided, "late_switches": int(r["late_switches"]),
            "slave_need_ticks": None if need < 0 else need}


def scheduled_delay_for(setup: MasterSetup) -> ScheduledDelay | None:
    """The predictor's model delay, when the regulator is adaptive and the configuration predicts."""
    scheme = SCHEMES.get(setup.master.configuration)
    if setup.timing.regulator.mode != "adaptive" or scheme is None or not scheme.predicts:
        return None
    return ScheduledDelay(setup.timing.control_ticks)
