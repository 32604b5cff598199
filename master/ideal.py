"""The delay-free nominal closed loop: the yardstick of transparency (docs/recording.md, metrics).

theta_ideal is what the nominal arm would do under the same reference with
the same controller and no network at all. For the paper's configurations
that controller is C, the PID: with no delay every predictor reduces to it.
For a plugin it is the plugin itself, built for zero regulated delay and fed
the model's own state each tick. The loop is driven by the r that the master
actually used, so keyboard runs have an ideal too.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from telemu.common.jit import FastCall, jit
from telemu.common.plant import MODEL, LinearModel, model_step, model_zoh
from telemu.master.config import MasterSetup
from telemu.master.controllers import PluginController, make_pid
from telemu.master.pid import pid_update
from telemu.master.plugins import build_plugin


def ideal_trajectory(setup: MasterSetup, reference: Iterable[float]) -> np.ndarray:
    """theta_ideal(k) for each r(k), rad."""
    if setup.master.configuration == "plugin":
        loop = IdealLoop(setup)
        return np.fromiter((loop.step(float(r)) for r in reference), dtype=float)
    # The PID's loop, compiled whole: the same pid_update and model_step as IdealLoop's, without
    # calling them from Python once a tick.
    r = np.ascontiguousarray(np.fromiter(reference, dtype=float))
    return ideal_values(r, make_pid(setup).record, model_zoh(setup.plant.params, setup.T))


@jit
def ideal_values(reference, pid_state, zoh):
    """IdealLoop under C, the PID, compiled whole: theta_ideal(k) for each r(k). What the compiled
    kernel runs too (telemu/compiled_driver.py)."""
    states = np.zeros(1, MODEL)
    model, pid = states[0], pid_state[0]
    out = np.empty(len(reference))
    for k in range(len(reference)):
        out[k] = ideal_step(pid, zoh, model, reference[k])
    return out


@jit
def ideal_step(pid, zoh, model, r):
    """theta_ideal at this tick (before r acts on it), then the model one tick on under the PID:
    IdealLoop.step for C. The compiled master's loop calls it once a tick (master/compiled_loop.py)."""
    theta = model.theta
    model_step(zoh, model, pid_update(pid, r - theta))
    return theta


@jit
def ideal_step_at(pid_states, zoh, model_states, r):
    """`ideal_step` on the PID's and the model's one-element arrays, as IdealLoop calls it
    (common/plant.py's `model_step_at`)."""
    return ideal_step(pid_states[0], zoh, model_states[0], r)


class IdealLoop:
    """The delay-free nominal loop, one tick at a time: under C, `ideal_step` (what the compiled
    master's loop runs); under a plugin, its update in Python."""

    def __init__(self, setup: MasterSetup):
        self.model = LinearModel(setup.plant.params, setup.T)
        self._plugin: Callable[[float, float, float], float] | None = None
        if setup.master.configuration == "plugin":
            self._plugin = PluginController(build_plugin(setup.undelayed()), setup.plant.i_max_A).update
        else:
            self._pid = make_pid(setup)
            self._step = FastCall(ideal_step_at)

    def step(self, r: float) -> float:
        """theta_ideal at this tick (before r acts on it), then advance one tick."""
        model = self.model
        if self._plugin is None:
            return float(self._step(self._pid.record, model.zoh, model.array, r))
        theta = model.theta
        model.step(self._plugin(r, theta, model.omega))
        return theta
