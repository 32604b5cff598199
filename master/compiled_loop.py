"""The master's compiled real-time loop (docs/realtime.md): wait, read, tick and send, all compiled.

`run_ticks` runs ticks k..k_end-1 of the master at their deadlines with
libc's calls (common/compiled_io.py) and master/compiled.py's tick, and
returns to the driver (common/realtime_driver.py), which writes the batch's
records as `CompiledMaster` gives them (common/compiled_records.py).
`compiled_master` builds it.
"""

from __future__ import annotations

import socket
from typing import Any

import numpy as np

from telemu.common.adaptive import schedule
from telemu.common.codec import Kind
from telemu.common.compiled_batch import BATCH_END, BATCH_TICKS, Wire
from telemu.common.compiled_codes import STATES
from telemu.common.compiled_io import begin_tick, end_tick, now_ns
from telemu.common.compiled_records import CompiledEndpoint
from telemu.common.compiled_side import unsupported
from telemu.common.endpoint import session_state, watchdog_ticks
from telemu.common.jit import jit
from telemu.common.plant import model_record
from telemu.common.regulator import note_row, regulator_state
from telemu.master.adaptive import NO_DELAYED, delayed_model, leader_before_tick, leader_stats
from telemu.master.compiled import CONFIGURATIONS, MASTER_FLOATS, controller_params, master_tick, new_state
from telemu.master.config import MasterSetup
from telemu.master.core import MasterCore, MasterRow
from telemu.master.ideal import ideal_step
from telemu.master.schemes import SCHEMES


@jit
def run_ticks(k, k_end, phase, late, io, batch, wire, rx, ctl, state, timing, r_batch, history, ideal):
    """Ticks k..k_end-1 (phase 1: tick k has waited and read already, `late` ns late); returns
    (the next tick, why, the lateness of that tick if it has begun). The slave's loop is this one
    with its own tick: numba caches no function that takes another as an argument. `ideal` is
    the delay-free loop beside it (master/ideal.py), for the dashboard: its PID, its model, and
    theta_ideal for each tick of the batch."""
    wd, T = timing
    start = k
    while k < k_end:
        late, why = begin_tick(k, phase, late, io, batch, wire, rx)
        if why != BATCH_END:
            return k, why, late
        phase = 0
        j = k - start
        now = now_ns(io.clock, batch.scratch) - io.t0
        sched = wire.schedule
        if sched.on:  # the leader decides before the tick, as MasterCore.tick
            leader_before_tick(sched.numbers, sched.leader, sched.decisions, rx, sched.delayed, k)
        played, u = master_tick(k, T, ctl, state, rx, wd, r_batch[j], batch.rows[j], sched.delayed, sched.predicts)
        note_row(batch.row_ints[j], state.machine[0].state, played, rx)
        history[k % 32, 0] = u
        ideal_pid, ideal_model, theta_ideal = ideal
        theta_ideal[j] = ideal_step(ideal_pid[0], ctl.gains.zoh, ideal_model[0], r_batch[j])
        if end_tick(k, j, late, now, io, batch, wire, rx, history):
            return k + 1, BATCH_END, 0
        k += 1
    return k, BATCH_END, 0


class CompiledMaster(CompiledEndpoint):
    """The master's loop; r for each tick of a batch comes from the core, as MasterCore.tick takes it."""

    side_count = "nonfinite_u"
    row_floats = MASTER_FLOATS

    def __init__(self, core: MasterCore, setup: MasterSetup, sock: socket.socket, peer, side, clock: str,
                 t0: int, period_ns: int):
        timing = setup.timing
        inbound = timing.inbound(timing.feedback_ticks)
        self.core = core
        self.r = np.zeros(BATCH_TICKS)
        self.theta_ideal: float | None = None
        """The delay-free loop's angle at the last tick, if the core tracks it (for the dashboard)."""
        self._theta_ideal = np.zeros(BATCH_TICKS)
        """The delay-free loop's angle at each tick of the batch, as the loop computes it."""
        ctl = controller_params(setup, core.outbox.session)
        predicts = SCHEMES[setup.master.configuration].predicts
        self.schedule = schedule(timing, delayed_model(timing.control_ticks) if predicts else NO_DELAYED, predicts)
        wire = Wire(Kind.FEEDBACK.value, np.array(core.inbox.limits), inbound.fresh_ns, inbound.takeover_ns,
                    session_state(), core.outbox.session, self.schedule)
        loop_timing = (watchdog_ticks(setup.master.degraded_ms, timing.tick_ms), timing.T)
        rx = regulator_state(inbound.delay_ticks, 2, inbound.cells, inbound.mode, inbound.window_ticks)
        super().__init__(run_ticks, sock, peer, side, clock, t0, period_ns,
                         (wire, rx, ctl, new_state(ctl), loop_timing, self.r, np.zeros((32, 1)),
                          (ctl.pid.copy(), model_record(), self._theta_ideal)))

    def run(self, k: int, k_end: int, phase: int, late: int) -> tuple[int, int, int]:
        core, r = self.core, self.r
        override = core.operator_override
        for j in range(k_end - k):
            r[j] = core.reference.value((k + j) * core.T) if override is None else override
        reached, why, late = super().run(k, k_end, phase, late)
        if reached > k and core.tracks_ideal:
            self.theta_ideal = float(self._theta_ideal[reached - k - 1])
        return reached, why, late

    def rows(self, ticks: range, floats: list, ints: list, lateness_us: list) -> list[tuple]:
        rows = [(k, t, r, y_fb, theta_hat, u, STATES[state], omega_fb, seq, occupancy, underruns, late)
                for k, (t, r, y_fb, theta_hat, u, omega_fb), (state, seq, occupancy, underruns), late
                in zip(ticks, floats, ints, lateness_us, strict=True)]
        if rows:
            self.core.last = MasterRow(*rows[-1][:-1])  # the operator's hold takes r from it
        return rows

    def stats(self) -> dict[str, Any]:
        """MasterCore.stats: the endpoint's, and the leader's with the adaptive regulator."""
        out = super().stats()
        sched = self.schedule
        if sched.on:
            out.update(leader_stats(sched.leader, sched.decisions))
        return out

    def side_telemetry(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.last_row is not None:
            _, _, r, y_fb, theta_hat, u, *_ = self.last_row
            out.update(r=r, y_fb=y_fb, theta_hat=theta_hat, u=u)
        if self.theta_ideal is not None:
            out["theta_ideal"] = self.theta_ideal
        out["operator"] = self.core.operator_override
        return out


def compiled_master(core: MasterCore, setup: MasterSetup, key: bytes | None, **io) -> CompiledMaster | str:
    """The master's compiled loop for this setup, or why the cores' Python loop runs instead."""
    why = unsupported(key, io["sock"])
    if why is None and setup.master.configuration not in CONFIGURATIONS:
        why = f"master.configuration = {setup.master.configuration!r} runs only on the cores"
    return why or CompiledMaster(core, setup, **io)
