"""The slave's compiled real-time loop (docs/realtime.md): the master's (master/compiled_loop.py)
with slave/compiled.py's tick, and no side input. `compiled_slave` builds it."""

from __future__ import annotations

from typing import Any

import numpy as np

from telemu.common.adaptive import schedule
from telemu.common.codec import Kind
from telemu.common.compiled_batch import BATCH_END, Wire
from telemu.common.compiled_codes import STATES
from telemu.common.compiled_io import begin_tick, end_tick, now_ns
from telemu.common.compiled_records import CompiledEndpoint
from telemu.common.compiled_side import unsupported
from telemu.common.endpoint import session_state, watchdog_ticks
from telemu.common.jit import jit
from telemu.common.regulator import note_row, regulator_state
from telemu.slave.compiled import SLAVE_FLOATS, new_state, slave_params, slave_tick
from telemu.slave.config import SlaveSetup
from telemu.slave.core import SlaveCore


@jit
def run_ticks(k, k_end, phase, late, io, batch, wire, rx, sl, state, timing, history):
    """Ticks k..k_end-1 (phase 1: tick k has waited and read already, `late` ns late); returns
    (the next tick, why, the lateness of that tick if it has begun)."""
    wd, T = timing
    start = k
    sample = np.zeros(2)
    while k < k_end:
        late, why = begin_tick(k, phase, late, io, batch, wire, rx)
        if why != BATCH_END:
            return k, why, late
        phase = 0
        j = k - start
        now = now_ns(io.clock, batch.scratch) - io.t0
        played = slave_tick(k, T, sl, state, rx, wd, batch.rows[j], sample)
        note_row(batch.row_ints[j], state.machine[0].state, played, rx)
        history[k % 32, 0], history[k % 32, 1] = sample[0], sample[1]
        if end_tick(k, j, late, now, io, batch, wire, rx, history):
            return k + 1, BATCH_END, 0
        k += 1
    return k, BATCH_END, 0


class CompiledSlave(CompiledEndpoint):
    """The slave's loop."""

    side_count = "invalid_ticks"
    row_floats = SLAVE_FLOATS

    def rows(self, ticks: range, floats: list, ints: list, lateness_us: list) -> list[tuple]:
        return [(k, t, u_slv, theta_m, omega_m, theta_a, omega_a, u_aux, load, STATES[state], u_arm, seq,
                 occupancy, underruns, contact, depth, int(depth > 0.0), late)
                for k, (t, u_slv, theta_m, omega_m, theta_a, omega_a, u_aux, load, u_arm, contact, depth),
                (state, seq, occupancy, underruns), late in zip(ticks, floats, ints, lateness_us, strict=True)]

    def side_telemetry(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.last_row is not None:
            _, _, u_slv, theta_model, _, theta_act, _, u_aux, load, *_, contact, _, _, _ = self.last_row
            out.update(u_slv=u_slv, theta_model=theta_model, theta_act=theta_act, u_aux=u_aux, load=load,
                       contact_Nm=contact)
        out["invalid_ticks"] = int(self._machine["invalid_ticks"])
        return out


def compiled_slave(core: SlaveCore, setup: SlaveSetup, key: bytes | None, **io) -> CompiledSlave | str:
    """The slave's compiled loop for this setup, or why the cores' Python loop runs instead."""
    why = unsupported(key, io["sock"])
    if why is not None:
        return why
    if setup.slave.mujoco:
        return "slave.plant.kind = 'mujoco' steps MuJoCo from Python"
    sl = slave_params(setup, core.outbox.session)
    timing = setup.timing
    inbound = timing.inbound(timing.control_ticks)
    wire = Wire(Kind.CONTROL.value, sl.limits, inbound.fresh_ns, inbound.takeover_ns, session_state(),
                core.outbox.session, schedule(timing))
    loop_timing = (watchdog_ticks(setup.slave.watchdog_ms, timing.tick_ms), timing.T)
    rx = regulator_state(inbound.delay_ticks, 1, inbound.cells, inbound.mode, inbound.window_ticks)
    return CompiledSlave(run_ticks, **io, arguments=(wire, rx, sl, new_state(sl), loop_timing, np.zeros((32, 2))))
