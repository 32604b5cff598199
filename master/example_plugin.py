"""An example controller plugin (docs/controllers.md): a Smith predictor around a PD.

    [master]
    configuration = "plugin"
    plugin = "telemu.master.example_plugin:SmithPD"
    plugin_args = { kp = 8.0, kd = 0.6 }

A plugin is any callable that takes the master's `MasterSetup` and returns an object
with `update(r, theta_fb, omega_fb) -> u` (rad, rad, rad/s -> A) called once
per master tick, and optionally a `theta_hat` attribute for the records.
theta_fb and omega_fb are the slave model's state L_rt ticks ago.
"""

from __future__ import annotations

from telemu.common.plant import LinearModel
from telemu.master.config import MasterSetup


class SmithPD:
    def __init__(self, setup: MasterSetup):
        args = setup.master.plugin_args
        self.kp = args.get("kp", 8.0)
        """A/rad."""
        self.kd = args.get("kd", 0.6)
        """A s/rad."""
        self.model = LinearModel(setup.plant.params, setup.T)
        self.history = [0.0] * setup.round_trip_ticks
        """y_m of the last L_rt ticks, oldest first: y_m(k - L_rt) .. y_m(k - 1)."""
        self.theta_hat = 0.0

    def update(self, r: float, theta_fb: float, omega_fb: float) -> float:
        y, w = self.model.theta, self.model.omega
        self.history.append(y)
        delayed = self.history.pop(0)
        # The predicted angle now: the model, corrected by what the delayed feedback says.
        self.theta_hat = y + (theta_fb - delayed)
        u = self.kp * (r - self.theta_hat) - self.kd * w
        self.model.step(u)
        return u
