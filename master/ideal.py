"""The delay-free nominal closed loop: the yardstick of transparency (SPEC §9).

theta_ideal is what the nominal arm would do under the same reference with
the same controller C and no network at all. Every metric's "ideal" is
this, driven by the r that the master actually used (so keyboard runs
have one too).
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from common.config import Config
from common.plant import LinearModel
from master.pid import PID


def ideal_trajectory(config: Config, reference: Iterable[float]) -> np.ndarray:
    """theta_ideal(k) for each r(k), rad."""
    m = config.master.pid
    pid = PID(m.kp, m.ki, m.kd, config.T, config.plant.i_max_A)
    model = LinearModel(config.plant.params, config.T)
    out = []
    for r in reference:
        theta = model.theta
        out.append(theta)
        model.step(pid.update(r - theta))
    return np.array(out)
