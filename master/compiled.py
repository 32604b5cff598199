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

from telemu.common.jit import inline, jit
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


@inline
def master_play(k, machine, rx, wd):
    """Tick k's feedback: play it (rx, the receiver's RegulatorState), let the watchdog judge, and
    keep the played value's seq; returns (the played seq, theta_fb, its second component)."""
    played, underrun = play(rx, k)
    step(MASTER_TABLE, machine, not underrun, wd, True)
    if played >= 0:
        machine[0].value_seq = played
    return played, rx.held[0], rx.held[1]


@inline
def master_record(k, T, machine, row, r_k, theta_fb, second, theta_hat, u):
    """u as it goes out (a non-finite one counted and sent as 0 A) and the tick's MASTER_FLOATS
    `row`; returns that u."""
    if not math.isfinite(u):
        machine[0].nonfinite_u += 1
        u = 0.0
    row.t, row.r, row.y_fb, row.theta_hat, row.u, row.omega_fb = k * T, r_k, theta_fb, theta_hat, u, second
    return u


@jit
def master_tick(k, T, ctl, state, rx, wd, r_k, row, delayed, scheduled):
    """Tick k: play the feedback, run the scheme on r_k; returns (played seq, u). `row` is the
    tick's MASTER_FLOATS record. `scheduled`: the adaptive regulator moves the predictor's model
    delay, `delayed` (master/adaptive.py)."""
    played, theta_fb, second = master_play(k, state.machine, rx, wd)
    s = state.control[0]
    y_then = delayed_push(delayed, s.model.theta, state.machine[0].value_seq) if scheduled else 0.0
    u = control(ctl.gains, s, state.rings, k, r_k, theta_fb, second, y_then, scheduled)
    return played, master_record(k, T, state.machine, row, r_k, theta_fb, second, s.theta_hat, u)


@jit
def master_tick_at(k, T, ctl, state, rx, wd, r_k, rows, delayed, scheduled):
    """`master_tick` on `rows[0]`, as MasterCore.tick calls it for a built-in scheme (common/plant.py's
    `model_step_at`)."""
    return master_tick(k, T, ctl, state, rx, wd, r_k, rows[0], delayed, scheduled)


@jit
def master_play_at(k, machine, rx, wd):
    """`master_play` from Python: a plugin's tick, whose update is Python's, before it."""
    return master_play(k, machine, rx, wd)


@jit
def master_record_at(k, T, machine, rows, r_k, theta_fb, second, theta_hat, u):
    """`master_record` on `rows[0]`: a plugin's tick, after its update."""
    return master_record(k, T, machine, rows[0], r_k, theta_fb, second, theta_hat, u)
