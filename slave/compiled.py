"""The slave core's tick, compiled by numba: what both compiled engines run (docs/performance.md).

`slave_tick` is SlaveCore.tick (slave/core.py) without wave variables, on a
fixed or threshold regulator, with state in arrays: every float operation in
the core's order, so the arm, the model and the feedback come out bit for
bit as the core's (tests/test_compiled.py, tests/test_compiled_loop.py).

The state is `new_state(sl)`: ints [state, missing, state_changes,
invalid_ticks], the MTC's [z, z_dot], the model and the arm.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from telemu.common.compiled_core import arm_step, load_torque, model_step, play, saturate, zoh_array
from telemu.common.jit import jit
from telemu.common.loads import GravityLoad, NoLoad, SineLoad, StepLoad, TableLoad
from telemu.common.plant import zoh
from telemu.common.states import INVALID, RUNNING, SAFE_HOLD, SLAVE_TABLE, fire, observe

CORRECTED, PAPER_EQ57, OFF = 0, 1, 2
LAWS = {"corrected": CORRECTED, "paper-eq57": PAPER_EQ57, "off": OFF}
"""slave.mtc.law, as the compiled engines number it."""


class SlaveParams(NamedTuple):
    zoh: np.ndarray
    law: int
    gain: float
    k: float
    mtc_zoh: np.ndarray
    actual: np.ndarray
    """The actual arm's [Kt, J, B]."""
    load: np.ndarray
    table: np.ndarray
    substeps: int
    theta0: float
    i_max: float
    max_angle: float
    max_speed: float
    send_actual: bool
    session: int


def slave_params(setup, session: int) -> SlaveParams:
    """The slave's numbers from its setup (slave/config.py); ValueError for a load it has no kernel for."""
    s, plant, T = setup.slave, setup.plant, setup.T
    nominal, actual = plant.params, setup.actual_params
    load, table = load_params(s.load)
    return SlaveParams(zoh_array(nominal, T), LAWS[s.mtc.law], nominal.J * s.mtc.k / nominal.Kt, s.mtc.k,
                       np.array(zoh(nominal.B / nominal.J, 1.0, T)), np.array([actual.Kt, actual.J, actual.B]),
                       load, table, s.rk4_substeps, s.theta0_rad, plant.i_max_A, plant.max_angle_rad,
                       plant.max_speed_rad_s, s.feedback == "actual", session)


def load_params(load) -> tuple[np.ndarray, np.ndarray]:
    """A load (common/loads.py) as compiled_core.load_torque takes it: [kind, a, b, c, d] and a table."""
    table = np.zeros((1, 2))
    if isinstance(load, NoLoad):
        return np.array([0.0, 0, 0, 0, 0]), table
    if isinstance(load, GravityLoad):
        return np.array([1.0, load.amplitude_Nm, 0, 0, 0]), table
    if isinstance(load, SineLoad):
        return np.array([2.0, load.amplitude_Nm, load.frequency_hz, load.phase_rad, load.offset_Nm]), table
    if isinstance(load, StepLoad):
        return np.array([3.0, load.time_s, load.torque_Nm, 0, 0]), table
    if isinstance(load, TableLoad):
        return np.array([4.0, 0, 0, 0, 0]), np.array(load.points, dtype=float)
    raise ValueError(f"no kernel for the load {load.kind!r}")


def new_state(sl) -> tuple:
    """The slave's state at tick 0 for the slave params `sl` (telemu/compiled_driver.py)."""
    ints = np.zeros(4, np.int64)
    ints[0] = RUNNING
    return ints, np.zeros(2), np.zeros(2), np.array([sl.theta0, 0.0])


@jit
def slave_tick(k, T, sl, state, rx, delay, fixed, wd, row, sample):
    """Tick k: check the model and arm, play u (rx, the receiver's arrays), run the MTC and the
    arm; returns the played seq. row = SlaveRow's floats [t, u_slv, theta_model, omega_model,
    theta_act, omega_act, u_aux, load, u_arm]; sample = the feedback sample to send."""
    ints, mtc, model_s, arm = state
    ri, cell_seq, cell_value, own, _seen, missed, held = rx
    lim, spd = sl.max_angle, sl.max_speed
    valid = (abs(model_s[0]) <= lim and abs(model_s[1]) <= spd and abs(arm[0]) <= lim
             and abs(arm[1]) <= spd)
    if not valid:
        ints[3] += 1
        if not (abs(model_s[0]) <= lim and abs(model_s[1]) <= spd):
            model_s[0] = arm[0] if abs(arm[0]) <= lim else 0.0
            model_s[1] = 0.0
            mtc[0], mtc[1] = 0.0, 0.0
    played, underrun = play(ri, cell_seq, cell_value, own, missed, held, k, delay, fixed)
    event, ints[1] = observe(not underrun, ints[1], wd)
    if not valid:
        event = INVALID
    new = fire(SLAVE_TABLE, ints[0], event)
    if new != ints[0]:
        ints[2] += 1
        ints[0] = new
    t = k * T
    u_slv = 0.0 if ints[0] == SAFE_HOLD else held[0]
    theta_m, omega_m = model_s[0], model_s[1]
    theta_a, omega_a = arm[0], arm[1]
    e = theta_a - theta_m
    z, z_dot = mtc[0], mtc[1]
    if sl.law == CORRECTED:
        u_aux = -sl.gain * (2.0 * e + sl.k * z)
    elif sl.law == PAPER_EQ57:
        u_aux = sl.gain * sl.k * z
    else:
        u_aux = 0.0
    u_arm = saturate(u_slv + u_aux, sl.i_max)
    if u_arm == u_slv + u_aux:
        mtc[0], mtc[1] = z + sl.mtc_zoh[0] * z_dot + sl.mtc_zoh[2] * e, sl.mtc_zoh[1] * z_dot + sl.mtc_zoh[3] * e
    load_now = load_torque(sl.load, sl.table, t, theta_a)
    if sl.send_actual:
        sample[0], sample[1] = theta_a, omega_a
    else:
        sample[0], sample[1] = theta_m, omega_m
    model_step(model_s, sl.zoh, u_slv)
    arm_step(arm, sl.actual, sl.load, sl.table, T / sl.substeps, sl.substeps, u_arm, t)
    row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7], row[8] = \
        t, u_slv, theta_m, omega_m, theta_a, omega_a, u_aux, load_now, u_arm
    return played
