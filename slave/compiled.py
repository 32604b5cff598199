"""The slave's tick, compiled by numba: what SlaveCore.tick calls (slave/core.py) and both
compiled engines run.

`slave_tick` checks the model and arm, plays u, runs the wave port, the MTC, the model and the
arm (common/plant.py, common/loads.py, slave/mtc.py, slave/wave.py), on every regulator (the
kernel takes the adaptive follower's report after it). A MuJoCo arm is stepped by MuJoCo in
Python: its core calls `slave_control`, the same tick without the arm's step.

The state is a SlaveState: the state machine's record (SLAVE_MACHINE), the MTC's record, the
model's, the arm's and the wave port's; the core's objects own the same arrays.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from telemu.common.contact import WallNumbers, contact_torque, penetration, wall_numbers
from telemu.common.jit import inline, jit
from telemu.common.loads import LoadNumbers, load_torque
from telemu.common.plant import ArmNumbers, Zoh, arm_step, model_record, model_step, model_zoh, saturate
from telemu.common.regulator import play
from telemu.common.states import MACHINE_FIELDS, SAFE_HOLD, SLAVE_TABLE, machine_record, step
from telemu.common.wave import WaveConfig, wave_bound
from telemu.slave.mtc import MTC_STATE, MtcGains, mtc_advance, mtc_gains, mtc_output
from telemu.slave.wave import WAVE_PORT, WaveGains, wave_gains, wave_hold, wave_step

SLAVE_FLOATS = np.dtype([(name, np.float64) for name in (
    "t", "u_slv", "theta_model", "omega_model", "theta_act", "omega_act", "u_aux", "load", "u_arm", "contact_Nm",
    "penetration_rad")])
"""A slave row's floats (SlaveRow's, slave/core.py), as `slave_tick` writes them."""
SLAVE_MACHINE = [*MACHINE_FIELDS, ("invalid_ticks", np.int64)]
"""The slave's state machine, with the ticks its model or arm left the plausible range."""


class SlaveParams(NamedTuple):
    zoh: Zoh
    mtc: MtcGains
    wave: WaveGains
    has_wave: bool
    """With wave variables the control samples are waves and the slave a wave port (slave/wave.py)."""
    limits: np.ndarray
    """The largest plausible control sample: i_max, or with wave variables the largest wave."""
    actual: ArmNumbers
    load: LoadNumbers
    wall: WallNumbers
    substeps: int
    theta0: float
    i_max: float
    max_angle: float
    max_speed: float
    send_actual: bool
    session: int


def slave_params(setup, session: int) -> SlaveParams:
    """The slave's numbers from its setup (slave/config.py)."""
    s, plant, T = setup.slave, setup.plant, setup.T
    nominal, actual = plant.params, setup.actual_params
    bound = wave_bound(s.wave.b, plant) if s.wave is not None else plant.i_max_A
    wave = wave_gains(s.wave or WaveConfig(), nominal, T, plant.i_max_A, bound)
    return SlaveParams(model_zoh(nominal, T), mtc_gains(nominal, s.mtc.k, T, s.mtc.law), wave, s.wave is not None,
                       np.array([bound]), ArmNumbers(actual.Kt, actual.J, actual.B), s.load.numbers(),
                       wall_numbers(s.wall), s.rk4_substeps,
                       s.theta0_rad,
                       plant.i_max_A, plant.max_angle_rad, plant.max_speed_rad_s, s.feedback == "actual", session)


class SlaveState(NamedTuple):
    """The slave's records, each a one-element array: what `slave_tick` steps."""

    machine: np.ndarray
    """The state machine's (SLAVE_MACHINE)."""
    mtc: np.ndarray
    model: np.ndarray
    arm: np.ndarray
    """The actual arm's (MODEL); a MuJoCo arm's state is copied into it before each tick."""
    wave: np.ndarray
    """The wave port's (WAVE_PORT), stepped only with wave variables."""


def new_state(sl) -> SlaveState:
    """The slave's state at tick 0 for the slave params `sl` (telemu/compiled_driver.py)."""
    return SlaveState(machine_record(SLAVE_MACHINE), np.zeros(1, MTC_STATE), model_record(), model_record(sl.theta0),
                      np.zeros(1, WAVE_PORT))


@inline
def slave_control(k, T, sl, state, rx, wd, row, sample):
    """Tick k but the arm's step: check the model and arm, play u (rx, the receiver's
    RegulatorState), run the wave port, the MTC and the model; returns (the played seq, the arm's
    current). `row` is the tick's SLAVE_FLOATS record; sample = the feedback sample to send."""
    m = state.machine[0]
    mtc, model_s, arm, port = state.mtc[0], state.model[0], state.arm[0], state.wave[0]
    lim, spd = sl.max_angle, sl.max_speed
    valid = (abs(model_s.theta) <= lim and abs(model_s.omega) <= spd and abs(arm.theta) <= lim
             and abs(arm.omega) <= spd)
    if not valid:
        m.invalid_ticks += 1
        if not (abs(model_s.theta) <= lim and abs(model_s.omega) <= spd):
            model_s.theta = arm.theta if abs(arm.theta) <= lim else 0.0
            model_s.omega = 0.0
            mtc.z, mtc.z_dot = 0.0, 0.0
    played, underrun = play(rx, k)
    step(SLAVE_TABLE, state.machine, not underrun, wd, valid)
    t = k * T
    holding = m.state == SAFE_HOLD
    u_slv = 0.0 if holding else rx.held[0]
    theta_m, omega_m = model_s.theta, model_s.omega
    v_s = 0.0
    if sl.has_wave:
        if holding:
            u_slv, v_s = 0.0, wave_hold(port, theta_m)
        else:
            u_slv, v_s = wave_step(sl.wave, port, u_slv, theta_m, omega_m)
    theta_a, omega_a = arm.theta, arm.omega
    e = theta_a - theta_m
    u_aux = mtc_output(sl.mtc, mtc, e)
    u_arm = saturate(u_slv + u_aux, sl.i_max)
    mtc_advance(sl.mtc, mtc, e, u_arm != u_slv + u_aux)
    load_now = load_torque(sl.load, t, theta_a)
    contact_now = contact_torque(sl.wall, theta_a, omega_a)
    depth = penetration(sl.wall, theta_a)
    if sl.send_actual:
        sample[0], sample[1] = theta_a, omega_a
    else:
        sample[0], sample[1] = theta_m, omega_m
    if sl.has_wave:
        sample[1] = v_s
    model_step(sl.zoh, model_s, u_slv)
    row.t, row.u_slv, row.theta_model, row.omega_model, row.theta_act, row.omega_act = \
        t, u_slv, theta_m, omega_m, theta_a, omega_a
    row.u_aux, row.load, row.u_arm, row.contact_Nm, row.penetration_rad = u_aux, load_now, u_arm, contact_now, depth
    return played, u_arm


@jit
def slave_tick(k, T, sl, state, rx, wd, row, sample):
    """Tick k: `slave_control`, then the arm's RK4 over the tick with its current held. Returns
    the played seq. What SlaveCore.tick runs for telemu's arm, and both compiled engines."""
    played, u_arm = slave_control(k, T, sl, state, rx, wd, row, sample)
    arm_step(sl.actual, sl.load, sl.wall, T / sl.substeps, sl.substeps, state.arm[0], u_arm, k * T)
    return played


@jit
def slave_control_at(k, T, sl, state, rx, wd, rows, sample):
    """`slave_control` on `rows[0]`: a MuJoCo arm's tick, whose step is MuJoCo's, in Python
    (common/plant.py's `model_step_at`)."""
    return slave_control(k, T, sl, state, rx, wd, rows[0], sample)


@jit
def slave_tick_at(k, T, sl, state, rx, wd, rows, sample):
    """`slave_tick` on `rows[0]`, as SlaveCore.tick calls it."""
    return slave_tick(k, T, sl, state, rx, wd, rows[0], sample)
