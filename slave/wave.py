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

from telemu.common.plant import ArmParams, saturate
from telemu.common.wave import WaveConfig, clamp


class WavePort:
    def __init__(self, config: WaveConfig, nominal: ArmParams, T: float, i_max: float, bound: float):
        self.b, self.kp, self.kd = config.b, config.kp, config.kd
        self.root = math.sqrt(2.0 * config.b)
        self.Kt, self.T, self.i_max, self.bound = nominal.Kt, T, i_max, bound
        self.x_sd = 0.0
        """The commanded position, rad: the integral of the waves."""

    def step(self, u_s: float, theta: float, omega: float) -> tuple[float, float]:
        """One tick: (the current for the model, A; the returning wave v_s)."""
        b, root = self.b, self.root
        force = (self.kd * (root * u_s / b - omega) + self.kp * (self.x_sd - theta)) / (1.0 + self.kd / b)
        self.x_sd += self.T * (root * u_s - force) / b
        return saturate(force / self.Kt, self.i_max), clamp(u_s - 2.0 * force / root, self.bound)

    def hold(self, theta: float) -> float:
        """SAFE_HOLD: no wave in or out; the command stays where the model is. Returns v_s = 0."""
        self.x_sd = theta
        return 0.0
