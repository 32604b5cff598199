"""The slave as a wave port (common/wave.py; Niemeyer and Slotine 2004, their Fig. 3).

Each tick the received wave u_s and the port's force F_s, from a PD holding
the slave model on the commanded position x_sd, fix the commanded velocity:

    b xdot_sd = sqrt(2b) u_s - F_s,    F_s = kd (xdot_sd - omega) + kp (x_sd - theta),

solved together (the PD's damping acts on the xdot_sd it helps decide):

    F_s = (kd (sqrt(2b) u_s / b - omega) + kp (x_sd - theta)) / (1 + kd / b).

The model receives F_s / K_t (saturated at i_max), x_sd advances by T xdot_sd,
and the returning wave is v_s = u_s - sqrt(2/b) F_s. Since xdot_sd =
(u_s + v_s) / sqrt(2b), x_sd is the integral of the waves: any wave lost on
the way (a held sample) moves it for good. That is wave variables' known
position drift.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from telemu.common.jit import RecordView, jit
from telemu.common.plant import ArmParams, saturate
from telemu.common.wave import WaveConfig, clamp

WAVE_PORT = np.dtype([("x_sd", np.float64)])
"""The commanded position, rad: the integral of the waves."""


class WaveGains(NamedTuple):
    b: float
    kp: float
    kd: float
    root: float
    """sqrt(2 b)."""
    Kt: float
    T: float
    i_max: float
    bound: float
    """The largest wave sent or accepted (common/wave.py's wave_bound)."""


def wave_gains(config: WaveConfig, nominal: ArmParams, T: float, i_max: float, bound: float) -> WaveGains:
    return WaveGains(config.b, config.kp, config.kd, math.sqrt(2.0 * config.b), nominal.Kt, T, i_max, bound)


@jit
def wave_step(w, s, u_s, theta, omega):
    """One tick: (the current for the model, A; the returning wave v_s)."""
    b, root = w.b, w.root
    force = (w.kd * (root * u_s / b - omega) + w.kp * (s.x_sd - theta)) / (1.0 + w.kd / b)
    s.x_sd += w.T * (root * u_s - force) / b
    return saturate(force / w.Kt, w.i_max), clamp(u_s - 2.0 * force / root, w.bound)


@jit
def wave_hold(s, theta):
    """SAFE_HOLD: no wave in or out; the command stays where the model is. Returns v_s = 0."""
    s.x_sd = theta
    return 0.0


class WavePort:
    """The slave's wave port as the core holds it: a WAVE_PORT record, stepped by `wave_step`."""

    def __init__(self, config: WaveConfig, nominal: ArmParams, T: float, i_max: float, bound: float):
        self.gains = wave_gains(config, nominal, T, i_max, bound)
        self.record = np.zeros(1, WAVE_PORT)

    _s = RecordView("record")

    @property
    def x_sd(self) -> float:
        return float(self._s["x_sd"])

    def step(self, u_s: float, theta: float, omega: float) -> tuple[float, float]:
        """One tick: (the current for the model, A; the returning wave v_s)."""
        current, wave = wave_step(self.gains, self._s, u_s, theta, omega)
        return float(current), float(wave)

    def hold(self, theta: float) -> float:
        return float(wave_hold(self._s, theta))
