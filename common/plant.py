"""The single-link arm (paper eq. 1-2, Table 1) and its nominal linear model.

    theta' = omega
    omega' = (Kt u - B omega - T_L(t, theta)) / J

The actual arm is integrated by RK4 with the current held over the tick
(zero-order hold). The nominal models (slave model, master predictors,
observer) are linear, so they use the exact ZOH discretisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from telemu.common.loads import Load


@dataclass(frozen=True)
class ArmParams:
    Kt: float
    """Torque constant, N m/A."""
    J: float
    """Inertia, kg m^2."""
    B: float
    """Viscous friction, N m s/rad."""


def zoh(a: float, b: float, T: float) -> tuple[float, float, float, float]:
    """Exact ZOH discretisation of theta' = omega, omega' = -a omega + b u.

    Returns (phi12, phi22, g1, g2) with
    x(k+1) = [[1, phi12], [0, phi22]] x(k) + [g1, g2] u(k).
    """
    if a == 0.0:
        return T, 1.0, b * T * T / 2.0, b * T
    decay = math.exp(-a * T)
    phi12 = (1.0 - decay) / a
    return phi12, decay, b * (T - phi12) / a, b * phi12


class LinearModel:
    """A nominal arm model, theta' = omega, omega' = (Kt u - B omega)/J, stepped exactly."""

    __slots__ = ("T", "_g1", "_g2", "_p12", "_p22", "a", "omega", "theta")

    def __init__(self, params: ArmParams, T: float, theta: float = 0.0, omega: float = 0.0):
        self.a = params.B / params.J
        self._p12, self._p22, self._g1, self._g2 = zoh(self.a, params.Kt / params.J, T)
        self.T = T
        self.theta = theta
        self.omega = omega

    def step(self, u: float) -> None:
        """Advance one tick with u (A) held."""
        theta, omega = self.theta, self.omega
        self.theta = theta + self._p12 * omega + self._g1 * u
        self.omega = self._p22 * omega + self._g2 * u

    def propagate(self, d_theta: float, d_omega: float, ticks: int) -> tuple[float, float]:
        """Phi^ticks applied to a state difference (the free response over `ticks`)."""
        decay = self._p22**ticks
        if self.a == 0.0:
            return d_theta + ticks * self.T * d_omega, d_omega
        return d_theta + (1.0 - decay) / self.a * d_omega, decay * d_omega


class Arm:
    """The actual arm: RK4 with `substeps` per tick, current held over the tick."""

    __slots__ = ("T", "_h", "load", "omega", "params", "substeps", "theta")

    def __init__(self, params: ArmParams, load: Load, T: float, substeps: int = 4,
                 theta: float = 0.0, omega: float = 0.0):
        self.params = params
        self.load = load
        self.T = T
        self.substeps = substeps
        self._h = T / substeps
        self.theta = theta
        self.omega = omega

    def step(self, u: float, t: float) -> None:
        """Advance from time t (s) to t + T with u (A) held."""
        p = self.params
        torque = p.Kt * u
        inv_j = 1.0 / p.J
        B = p.B
        h = self._h
        half = 0.5 * h
        th, om = self.theta, self.omega
        if self.load.kind == "none":
            # The same RK4 with T_L = 0, without 4 calls per substep.
            for _ in range(self.substeps):
                k1w = (torque - B * om) * inv_j
                k2t = om + half * k1w
                k2w = (torque - B * k2t) * inv_j
                k3t = om + half * k2w
                k3w = (torque - B * k3t) * inv_j
                k4t = om + h * k3w
                k4w = (torque - B * k4t) * inv_j
                th += h / 6.0 * (om + 2.0 * k2t + 2.0 * k3t + k4t)
                om += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
            self.theta, self.omega = th, om
            return
        load = self.load.torque
        for i in range(self.substeps):
            t0 = t + i * h
            k1t = om
            k1w = (torque - B * om - load(t0, th)) * inv_j
            k2t = om + half * k1w
            k2w = (torque - B * k2t - load(t0 + half, th + half * k1t)) * inv_j
            k3t = om + half * k2w
            k3w = (torque - B * k3t - load(t0 + half, th + half * k2t)) * inv_j
            k4t = om + h * k3w
            k4w = (torque - B * k4t - load(t0 + h, th + h * k3t)) * inv_j
            th += h / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
            om += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
        self.theta, self.omega = th, om


def saturate(u: float, limit: float) -> float:
    return limit if u > limit else -limit if u < -limit else u
