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

from telemu.common.jit import jit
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


class IdealLoop:
    """The delay-free nominal loop, one tick at a time."""

    def __init__(self, setup: MasterSetup):
        self.model = LinearModel(setup.plant.params, setup.T)
        self._update = _ideal_controller(setup)

    def step(self, r: float) -> float:
        """theta_ideal at this tick (before r acts on it), then advance one tick."""
        model = self.model
        theta = model.theta
        model.step(self._update(r, theta, model.omega))
        return theta


def _ideal_controller(setup: MasterSetup) -> Callable[[float, float, float], float]:
    if setup.master.configuration == "plugin":
        undelayed = setup.undelayed()
        return PluginController(build_plugin(undelayed), setup.plant.i_max_A).update
    pid = make_pid(setup)
    return lambda r, theta, omega: pid.update(r - theta)
