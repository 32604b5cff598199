"""The master core's tick for the compiled engines: the same functions MasterCore.tick calls
(master/core.py): the regulator's playout, the states, and every built-in scheme's `control`
(master/controllers.py), and with the adaptive regulator the predictor's model delay on the
slave's schedule (master/adaptive.py); the kernel steps the leader before it.

The state is `new_state(ctl)`: the state machine's record (MASTER_MACHINE), the scheme's CONTROL
record, and its delay rings.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from telemu.common.jit import jit
from telemu.common.regulator import play
from telemu.common.states import MACHINE_FIELDS, MASTER_TABLE, machine_record, step
from telemu.master.adaptive import delayed_push
from telemu.master.config import MasterSetup
from telemu.master.controllers import ControlGains, control, control_gains, control_record, rings
from telemu.master.core import feedback_limits
from telemu.master.schemes import SCHEMES

MASTER_FLOATS = np.dtype([(name, np.float64) for name in ("t", "r", "y_fb", "theta_hat", "u", "omega_fb")])
"""A master row's floats (MasterRow's, master/core.py), as `master_tick` writes them."""
MASTER_MACHINE = [*MACHINE_FIELDS, ("nonfinite_u", np.int64), ("value_seq", np.int64)]
"""The master's state machine, with the ticks whose u was not finite (sent as 0 A), and the slave
tick of the feedback value played now (held values keep theirs; -1 before the first)."""
CONFIGURATIONS = frozenset(SCHEMES)
"""master.configuration values the compiled engines run: every built-in scheme (not a plugin)."""


class MasterParams(NamedTuple):
    gains: ControlGains
    pid: np.ndarray
    """C at its start (a one-element PID_STATE array): the delay-free ideal loop's controller."""
    start: np.ndarray
    """The scheme's CONTROL record at tick 0."""
    limits: np.ndarray
    """The largest plausible feedback sample's components: angle, and speed or wave (master/core.py)."""
    session: int


def controller_params(setup: MasterSetup, session: int) -> MasterParams:
    """The master's numbers from its setup (master/config.py)."""
    start = control_record(setup)
    return MasterParams(control_gains(setup), start["pid"].copy(), start, np.array(feedback_limits(setup)), session)


def new_state(ctl: MasterParams) -> tuple:
    """The master's state at tick 0 for the params `ctl` (telemu/compiled_driver.py)."""
    machine = machine_record(MASTER_MACHINE)
    machine[0]["value_seq"] = -1
    return machine, ctl.start.copy(), rings(ctl.gains.round_trip)


@jit
def master_tick(k, T, ctl, state, rx, wd, r_k, row, delayed, scheduled):
    """Tick k: play the feedback (rx, the receiver's RegulatorState), run the scheme on r_k; returns
    (played seq, u). `row` is the tick's MASTER_FLOATS record. `scheduled`: the adaptive
    regulator moves the predictor's model delay, `delayed` (master/adaptive.py)."""
    machine, control_state, delay_rings = state
    s = control_state[0]
    m = machine[0]
    played, underrun = play(rx, k)
    step(MASTER_TABLE, machine, not underrun, wd, True)
    if played >= 0:
        m.value_seq = played
    theta_fb, second = rx.held[0], rx.held[1]
    y_then = delayed_push(delayed, s.model.theta, m.value_seq) if scheduled else 0.0
    u = control(ctl.gains, s, delay_rings, k, r_k, theta_fb, second, y_then, scheduled)
    if not math.isfinite(u):
        m.nonfinite_u += 1
        u = 0.0
    row.t, row.r, row.y_fb, row.theta_hat, row.u, row.omega_fb = k * T, r_k, theta_fb, s.theta_hat, u, second
    return played, u
