"""The master's side of the adaptive regulator (docs/adaptive.md).

`ScheduleLeader` decides each switch of (L_c, L_f) from the slave's
measured need for L_c and its own for L_f (common/adaptive.py), announces it
in every control datagram until the slave acknowledges it, and switches its
own feedback regulator and the replica at the same tick K.

`SlaveReplica` is the predictor's delay-free model as the slave would run
it: the nominal model driven by the same input (u for the Smith predictor,
u_r for the ASP) through the slave's L_c schedule, held and skipped exactly
as the slave's playhead does. The predictor subtracts the replica's angle at
the tick the played feedback was measured (its sequence), instead of
y_m(k - L_rt): equal while L is fixed and the feedback arrives, and still the
loop's real delay while L changes.
"""

from __future__ import annotations

from typing import Any

from common.adaptive import NONE, AdaptivePolicy, Playhead
from common.plant import ArmParams, LinearModel
from common.regulator import DelayRegulator
from master.config import MasterSetup

REPLICA_TICKS = 4096
"""Replica angles kept: more than the largest L_rt (cells <= 1024 each way) plus an outage's hold."""


class SlaveReplica:
    """The model's angle at each slave tick, as its input through the announced L_c schedule makes it."""

    def __init__(self, nominal: ArmParams, T: float, control_ticks: int):
        self.model = LinearModel(nominal, T)
        self.playhead = Playhead(control_ticks)
        self._u = [0.0] * REPLICA_TICKS
        self._theta = [0.0] * REPLICA_TICKS
        self._held = 0.0
        self._next = 0
        self.feedback_seq = NONE
        """The slave tick of the feedback value the master plays now (set by the core each tick)."""

    def theta_at(self, seq: int) -> float:
        """The replica's angle at slave tick `seq` (its initial 0 before tick 0), within the kept range."""
        if seq < 0:
            return 0.0
        seq = min(max(seq, self._next - REPLICA_TICKS), self._next - 1)
        return self._theta[seq % REPLICA_TICKS] if seq >= 0 else 0.0

    def advance(self, k: int, u: float) -> None:
        """u(k) drove the delay-free model at master tick k: run slave tick k on the replica."""
        self._u[k % REPLICA_TICKS] = u
        self._theta[k % REPLICA_TICKS] = self.model.theta
        due = self.playhead.due(k)
        if due is not None:
            self._held = self._u[due % REPLICA_TICKS] if due >= 0 else 0.0
        self.model.step(self._held)
        self._next = k + 1


class ReplicaDelay:
    """A predictor's delayed model output from the replica: y at the played feedback's own tick."""

    __slots__ = ("replica",)

    def __init__(self, replica: SlaveReplica):
        self.replica = replica

    def push(self, y: float) -> float:
        replica = self.replica
        return replica.theta_at(replica.feedback_seq)


class ScheduleLeader:
    """Decides, announces and takes the switches; the slave follows (slave/core.py)."""

    def __init__(self, setup: MasterSetup, regulator: DelayRegulator, replica: SlaveReplica | None):
        timing = setup.timing
        adaptive = timing.regulator.tuning
        self.policy = AdaptivePolicy(adaptive, timing.tick_ms, timing.control_ticks, timing.feedback_ticks)
        self.quantile = adaptive.quantile
        self.regulator = regulator
        self.replica = replica
        self.current = (timing.control_ticks, timing.feedback_ticks)
        self.announced = (NONE, *self.current)
        """The schedule block every control datagram carries: (K, L_c, L_f) of the newest switch."""
        self.acknowledged = NONE
        self.slave_need: int | None = None
        self._cells = timing.regulator.cells
        self.late_switches = 0
        """Switches the slave took after K (its announcement came late): the replica was off meanwhile."""
        self.decided: list[dict[str, int]] = []

    def valid(self, block: tuple[int, int, int], tick: int) -> bool:
        acked, need, late_by = block
        return (acked == NONE or 0 <= acked <= self.announced[0]) and need <= self._cells + 1 \
            and late_by <= 4 * self._cells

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
        own = self.regulator.window.quantile(self.quantile)
        decision = self.policy.decide(k, (self.slave_need, own), self.current)
        if decision is None:
            return
        at, control, feedback = decision
        self.announced = decision
        self.current = (control, feedback)
        self.regulator.playhead.schedule(at, feedback)
        if self.replica is not None:
            self.replica.playhead.schedule(at, control)
        if len(self.decided) < 1000:
            self.decided.append({"decided": k, "at": at, "control_ticks": control, "feedback_ticks": feedback})

    def stats(self) -> dict[str, Any]:
        return {"decided_switches": self.decided, "late_switches": self.late_switches,
                "slave_need_ticks": self.slave_need}


def replica_for(setup: MasterSetup) -> SlaveReplica | None:
    """The replica, when the regulator is adaptive and the configuration predicts (sp, asp)."""
    if setup.timing.regulator.mode != "adaptive" or setup.master.configuration not in ("sp", "asp"):
        return None
    return SlaveReplica(setup.plant.params, setup.T, setup.timing.control_ticks)

