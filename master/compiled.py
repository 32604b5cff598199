"""The master core's tick, compiled by numba: what both compiled engines run (docs/performance.md).

`master_tick` is MasterCore.tick (master/core.py) for the built-in
configurations pid, sp, asp and smo (master/controllers.py), on a fixed or
threshold regulator, with state in arrays: every float operation in the
core's order, so u comes out bit for bit as the core's
(tests/test_compiled.py, tests/test_compiled_loop.py).

The state is `new_state(ctl)`: ints [state, missing, state_changes,
nonfinite_u], floats [last_eps, has_last_eps, u_o, sigma_prev], the PID, the
model, the observer and the predictor's delay rings of L_rt + 1 ticks.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from telemu.common.compiled_core import play
from telemu.common.jit import jit
from telemu.common.plant import Zoh, model_propagate, model_record, model_step, model_zoh, saturate
from telemu.common.states import MASTER_TABLE, RUNNING, fire, observe
from telemu.master.pid import pid_record, pid_update

PID, SP, ASP, SMO = 0, 1, 2, 3
CONFIGURATIONS = {"pid": PID, "sp": SP, "asp": ASP, "smo": SMO}
"""master.configuration, as the compiled engines number it."""


class ControllerParams(NamedTuple):
    kind: int
    pid: np.ndarray
    """C at its start: a one-element PID_STATE array (master/pid.py)."""
    asp: np.ndarray
    smo: np.ndarray
    zoh: Zoh
    round_trip: int
    offset: float
    i_max: float
    accel_per_amp: float
    session: int


def controller_params(m, plant, timing, session: int) -> ControllerParams:
    """The master's controller for its table `m` (master/config.py), the plant and the loop's timing."""
    nominal, T = plant.params, timing.T
    return ControllerParams(
        CONFIGURATIONS[m.configuration], pid_record(m.pid.kp, m.pid.ki, m.pid.kd, T, plant.i_max_A),
        np.array([m.asp.kpm, m.asp.kdm]), np.array([m.smo.c, m.smo.d]), model_zoh(nominal, T),
        timing.round_trip_ticks, m.smo.initial_offset_rad, plant.i_max_A, nominal.Kt / nominal.J, session)


def new_state(ctl) -> tuple:
    """The master's state at tick 0 for the controller params `ctl` (telemu/compiled_driver.py)."""
    ring = ctl.round_trip + 1
    ints = np.zeros(4, np.int64)
    ints[0] = RUNNING
    return (ints, np.zeros(4), ctl.pid.copy(), model_record(), model_record(ctl.offset), np.zeros(ring),
            np.zeros((ring, 2)), np.zeros(ring))


@jit
def master_tick(k, T, ctl, state, rx, delay, fixed, wd, r_k, row):
    """Tick k: play the feedback (rx, the receiver's arrays), run the controller on r_k; returns
    (played seq, u). row = [t, r, y_fb, theta_hat, u, omega_fb] (MasterRow's floats)."""
    ints, floats, pid_state, model_state, observer_state, delayed_y, delayed_x, delayed_u = state
    pid, model_m, observer = pid_state[0], model_state[0], observer_state[0]
    ri, cell_seq, cell_value, own, _seen, missed, held = rx
    played, underrun = play(ri, cell_seq, cell_value, own, missed, held, k, delay, fixed)
    event, ints[1] = observe(not underrun, ints[1], wd)
    new = fire(MASTER_TABLE, ints[0], event)
    if new != ints[0]:
        ints[2] += 1
        ints[0] = new
    theta_fb, omega_fb = held[0], held[1]
    kind, L_rt = ctl.kind, ctl.round_trip
    ring = L_rt + 1
    if kind == PID:
        theta_hat = theta_fb
        u = pid_update(pid, r_k - theta_fb)
    elif kind == SP or kind == ASP:  # _Delayed.push(y) is y(k - L_rt), 0 before the start
        y = model_m.theta
        delayed_y[k % ring] = y
        eps = theta_fb - delayed_y[(k + 1) % ring]
        theta_hat = y + eps
        if kind == SP:
            u = pid_update(pid, r_k - theta_hat)
            model_step(ctl.zoh, model_m, u)
        else:
            u_r = pid_update(pid, r_k - y)
            mm = ctl.asp[0] * eps + (0.0 if floats[1] == 0.0 else ctl.asp[1] * (eps - floats[0]) / T)
            floats[0], floats[1] = eps, 1.0
            model_step(ctl.zoh, model_m, u_r)
            u = saturate(u_r - mm, ctl.i_max)
    else:  # smo (eq. 15-30)
        e_o = theta_fb - observer.theta
        sigma = ctl.smo[0] * e_o + (omega_fb - observer.omega)
        floats[2] += ((1.0 + ctl.smo[1] * T) * sigma - floats[3]) / T
        floats[3] = sigma
        delayed_x[k % ring, 0], delayed_x[k % ring, 1] = model_m.theta, model_m.omega
        th_then, om_then = delayed_x[(k + 1) % ring, 0], delayed_x[(k + 1) % ring, 1]
        d_th, d_om = observer.theta - th_then, observer.omega - om_then
        d_theta, _ = model_propagate(ctl.zoh, d_th, d_om, L_rt)
        theta_hat = model_m.theta + d_theta
        u = pid_update(pid, r_k - theta_hat)
        delayed_u[k % ring] = u
        model_step(ctl.zoh, observer, delayed_u[(k + 1) % ring] + floats[2] / ctl.accel_per_amp)
        model_step(ctl.zoh, model_m, u)
    if not math.isfinite(u):
        ints[3] += 1
        u = 0.0
    row[0], row[1], row[2], row[3], row[4], row[5] = k * T, r_k, theta_fb, theta_hat, u, omega_fb
    return played, u
