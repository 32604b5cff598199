"""The delay-free nominal closed loop: the yardstick of transparency (SPEC §9).

theta_ideal is what the nominal arm would do under the same reference with
the same controller and no network at all. For the paper's configurations
that controller is C, the PID: with no delay every predictor reduces to it.
For a plugin it is the plugin itself, built for zero regulated delay and fed
the model's own state each tick. The loop is driven by the r that the master
actually used, so keyboard runs have an ideal too.
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

import numpy as np

from common.config import Config, load_plugin
from common.plant import LinearModel
from master.pid import PID


def ideal_trajectory(config: Config, reference: Iterable[float]) -> np.ndarray:
    """theta_ideal(k) for each r(k), rad."""
    model = LinearModel(config.plant.params, config.T)
    update = _ideal_controller(config)
    out = []
    for r in reference:
        theta = model.theta
        out.append(theta)
        model.step(update(float(r), theta, model.omega))
    return np.array(out)


def _ideal_controller(config: Config):
    if config.master.configuration == "plugin":
        from master.controllers import PluginController

        undelayed = dataclasses.replace(config, regulator=dataclasses.replace(
            config.regulator, control_delay_ms=0.0, feedback_delay_ms=0.0))
        return PluginController(load_plugin(config.master.plugin)(undelayed),
                                config.plant.i_max_A).update
    m = config.master.pid
    pid = PID(m.kp, m.ki, m.kd, config.T, config.plant.i_max_A)
    return lambda r, theta, omega: pid.update(r - theta)
