"""The master's tick for a built-in scheme: what MasterCore.tick calls (master/core.py) and both
compiled engines run: the regulator's playout, the states, the scheme's `control`
(master/controllers.py), and with the adaptive regulator the predictor's model delay on the
slave's schedule (master/adaptive.py); the leader is stepped before it.

The state is a MasterState: the state machine's record (MASTER_MACHINE), the scheme's CONTROL
record, and its delay rings; the core's objects own the same arrays.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from telemu.common.jit import jit
from telemu.common.regulator import play
from telemu.common.states import MACHINE_FIELDS, MASTER_TABLE, machine_record, step
from telemu.master.adaptive import delayed_push
from telemu.master.config import MasterSetup, feedback_limits
from telemu.master.controllers import ControlGains, Rings, control, control_gains, control_record, rings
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


class MasterState(NamedTuple):
    """The master's records and rings: what `master_tick` steps."""

    machine: np.ndarray
    """The state machine's (MASTER_MACHINE), a one-element array."""
    control: np.ndarray
    """The scheme's CONTROL record, a one-element array."""
    rings: Rings
    """Its delay rings (master/controllers.py)."""


def master_machine() -> np.ndarray:
    """The master's state machine at tick 0: no feedback value played yet."""
    machine = machine_record(MASTER_MACHINE)
    machine[0]["value_seq"] = -1
    return machine


def new_state(ctl: MasterParams) -> MasterState:
    """The master's state at tick 0 for the params `ctl` (telemu/compiled_driver.py)."""
    return MasterState(master_machine(), ctl.start.copy(), rings(ctl.gains.round_trip))


@jit
def master_tick(k, T, ctl, state, rx, wd, r_k, row, delayed, scheduled):
    """Tick k: play the feedback (rx, the receiver's RegulatorState), run the scheme on r_k; returns
    (played seq, u). `row` is the tick's MASTER_FLOATS record. `scheduled`: the adaptive
    regulator moves the predictor's model delay, `delayed` (master/adaptive.py)."""
    s = state.control[0]
    m = state.machine[0]
    played, underrun = play(rx, k)
    step(MASTER_TABLE, state.machine, not underrun, wd, True)
    if played >= 0:
        m.value_seq = played
    theta_fb, second = rx.held[0], rx.held[1]
    y_then = delayed_push(delayed, s.model.theta, m.value_seq) if scheduled else 0.0
    u = control(ctl.gains, s, state.rings, k, r_k, theta_fb, second, y_then, scheduled)
    if not math.isfinite(u):
        m.nonfinite_u += 1
        u = 0.0
    row.t, row.r, row.y_fb, row.theta_hat, row.u, row.omega_fb = k * T, r_k, theta_fb, s.theta_hat, u, second
    return played, u


@jit
def master_tick_at(k, T, ctl, state, rx, wd, r_k, rows, delayed, scheduled):
    """`master_tick` on `rows[0]`, as MasterCore.tick calls it for a built-in scheme (common/plant.py's
    `model_step_at`)."""
    return master_tick(k, T, ctl, state, rx, wd, r_k, rows[0], delayed, scheduled)
