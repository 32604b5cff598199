"""The slave's compiled real-time loop (docs/realtime.md): wait, read, tick and send, all compiled.

`run_ticks` runs ticks k..k_end-1 of the slave at their deadlines with
libc's calls (common/compiled_io.py) and slave/compiled.py's tick, and
returns to the driver (common/realtime_driver.py), which hands every
datagram and every tick to the SlaveCore as well and checks that the core
sent, byte for byte, what the loop sent. `compiled_slave` builds it.
"""

from __future__ import annotations

import numba
import numpy as np

from common.codec import Kind
from common.compiled_core import receiver
from common.compiled_batch import BATCH_END, C_ARRIVALS, DRAIN_LIMIT, PYTHON
from common.compiled_io import drain, now_ns, send, wait_until
from common.compiled_side import CompiledSide, unsupported
from common.compiled_wire import encode
from common.endpoint import watchdog_ticks
from slave.compiled import new_state, slave_params, slave_tick
from slave.config import SlaveSetup
from slave.core import SlaveCore


@numba.njit(cache=True)
def run_ticks(k, k_end, phase, late, io, batch, wire, rx, sl, state, timing, history):
    """Ticks k..k_end-1 (phase 1: tick k has waited and read already, `late` ns late); returns
    (the next tick, why, the lateness of that tick if it has begun)."""
    fd, peer, _, clock, t0, period = io
    kind, limits, fresh_ns, takeover_ns, session, own_session = wire
    delay, fixed, wd, T = timing
    sent, tick_meta, counts, scratch = batch[2], batch[3], batch[4], batch[5]
    start = k
    row = np.zeros(9)
    sample = np.zeros(2)
    while k < k_end:
        if phase == 0:
            late = wait_until(clock, t0 + k * period, scratch)
            if drain(fd, peer, clock, t0, k, batch, kind, limits, fresh_ns, takeover_ns, session, rx):
                return k, PYTHON, late
        phase = 0
        j = k - start
        now = now_ns(clock, scratch) - t0
        slave_tick(k, T, sl, state, rx, delay, fixed, wd, row, sample)
        history[k % 32, 0], history[k % 32, 1] = sample[0], sample[1]
        n = encode((sent[0][j], sent[1][j], sent[2][j], sent[3][j]), Kind.FEEDBACK.value, own_session, k, now,
                   history, k)
        send(fd, peer, batch, j, n)
        tick_meta[j, 0], tick_meta[j, 1], tick_meta[j, 2] = late, now, n
        k += 1
        if counts[C_ARRIVALS] + DRAIN_LIMIT > len(batch[1]):
            break  # the next tick's datagrams might not fit
    return k, BATCH_END, 0


def compiled_slave(core: SlaveCore, setup: SlaveSetup, key: bytes | None, **io) -> CompiledSide | str:
    """The slave's compiled loop for this setup, or why the cores' Python loop runs instead."""
    why = unsupported(key, setup.timing.regulator.mode)
    if why is None and setup.slave.wave is not None:
        why = "wave variables run only on the cores"
    if why is not None:
        return why
    try:
        sl = slave_params(setup, core.outbox.session)
    except ValueError as e:
        return f"{e}: the slave runs on the cores"
    timing, plant = setup.timing, setup.plant
    inbound = timing.inbound(timing.control_ticks)
    wire = (Kind.CONTROL.value, np.array([plant.i_max_A]), inbound.fresh_ns, inbound.takeover_ns,
            np.zeros(3, np.int64), core.outbox.session)
    loop_timing = (inbound.delay_ticks, inbound.mode == "fixed",
                   watchdog_ticks(setup.slave.watchdog_ms, timing.tick_ms), timing.T)
    return CompiledSide(run_ticks, **io,
                        arguments=(wire, receiver(inbound.cells, 1, inbound.mode == "fixed"), sl, new_state(sl),
                                   loop_timing, np.zeros((32, 2))))
