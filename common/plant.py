"""The single-link arm (paper eq. 1-2, Table 1) and its nominal linear model.

    theta' = omega
    omega' = (Kt u - B omega - T_L(t, theta) - T_w(theta, omega)) / J

with T_w the wall's torque when the slave has one (common/contact.py).
The actual arm is integrated by RK4 with the current held over the tick
(zero-order hold). The nominal models (slave model, master predictors,
observer) are linear, so they use the exact ZOH discretisation.

Each is written once, compiled (common/jit.py): `model_step` and
`model_propagate` on a `MODEL` record and its `Zoh`, `arm_step` on the arm's
record. `LinearModel` and `Arm` are the cores' objects over the same
functions; the compiled engines call them directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from telemu.common.contact import NO_WALL, WallNumbers, contact_torque, penetration
from telemu.common.jit import FastCall, jit
from telemu.common.loads import Load, LoadNumbers, load_torque

MODEL = np.dtype([("theta", np.float64), ("omega", np.float64)])
"""A state of the arm or of a model of it: angle, rad; speed, rad/s."""


@dataclass(frozen=True)
class ArmParams:
    Kt: float
    """Torque constant, N m/A."""
    J: float
    """Inertia, kg m^2."""
    B: float
    """Viscous friction, N m s/rad."""


class ArmNumbers(NamedTuple):
    """ArmParams as the compiled arm takes them."""

    Kt: float
    J: float
    B: float


class Zoh(NamedTuple):
    """theta' = omega, omega' = -a omega + b u, stepped exactly over T:
    x(k+1) = [[1, p12], [0, p22]] x(k) + [g1, g2] u(k)."""

    p12: float
    p22: float
    g1: float
    g2: float
    a: float
    T: float


def zoh(a: float, b: float, T: float) -> tuple[float, float, float, float]:
    """Exact ZOH discretisation of theta' = omega, omega' = -a omega + b u: (phi12, phi22, g1, g2)."""
    if a == 0.0:
        return T, 1.0, b * T * T / 2.0, b * T
    decay = math.exp(-a * T)
    phi12 = (1.0 - decay) / a
    return phi12, decay, b * (T - phi12) / a, b * phi12


def model_zoh(params: ArmParams, T: float) -> Zoh:
    """The nominal model's Zoh: a = B/J, b = Kt/J."""
    a = params.B / params.J
    return Zoh(*zoh(a, params.Kt / params.J, T), a, T)


def model_record(theta: float = 0.0, omega: float = 0.0) -> np.ndarray:
    """A one-element MODEL array at (theta, omega)."""
    out = np.zeros(1, MODEL)
    out[0]["theta"], out[0]["omega"] = theta, omega
    return out


@jit
def saturate(u, limit):
    return limit if u > limit else -limit if u < -limit else u


@jit
def model_step(z, m, u):
    """Advance model state `m` one tick with u (A) held."""
    theta, omega = m.theta, m.omega
    m.theta = theta + z.p12 * omega + z.g1 * u
    m.omega = z.p22 * omega + z.g2 * u


@jit
def model_propagate(z, d_theta, d_omega, ticks):
    """Phi^ticks applied to a state difference (the free response over `ticks`)."""
    decay = z.p22 ** float(ticks)
    if z.a == 0.0:
        return d_theta + ticks * z.T * d_omega, d_omega
    return d_theta + (1.0 - decay) / z.a * d_omega, decay * d_omega


@jit
def arm_step(p, load, wall, h, substeps, s, u, t):
    """Advance the actual arm `s` from time t (s) to t + T = t + substeps h with u (A) held: RK4,
    against the load and the wall (common/contact.py), both evaluated at every stage."""
    torque = p.Kt * u
    inv_j = 1.0 / p.J
    B = p.B
    half = 0.5 * h
    th, om = s.theta, s.omega
    if load.kind == 0 and not wall.on:
        # The same RK4 with T_L = T_w = 0, without 8 calls per substep.
        for _ in range(substeps):
            k1w = (torque - B * om) * inv_j
            k2t = om + half * k1w
            k2w = (torque - B * k2t) * inv_j
            k3t = om + half * k2w
            k3w = (torque - B * k3t) * inv_j
            k4t = om + h * k3w
            k4w = (torque - B * k4t) * inv_j
            th += h / 6.0 * (om + 2.0 * k2t + 2.0 * k3t + k4t)
            om += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
    else:
        for i in range(substeps):
            t0 = t + i * h
            k1t = om
            k1w = (torque - B * om - load_torque(load, t0, th) - contact_torque(wall, th, om)) * inv_j
            k2t = om + half * k1w
            th2 = th + half * k1t
            k2w = (torque - B * k2t - load_torque(load, t0 + half, th2) - contact_torque(wall, th2, k2t)) * inv_j
            k3t = om + half * k2w
            th3 = th + half * k2t
            k3w = (torque - B * k3t - load_torque(load, t0 + half, th3) - contact_torque(wall, th3, k3t)) * inv_j
            k4t = om + h * k3w
            th4 = th + h * k3t
            k4w = (torque - B * k4t - load_torque(load, t0 + h, th4) - contact_torque(wall, th4, k4t)) * inv_j
            th += h / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
            om += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
    s.theta, s.omega = th, om


@jit
def model_step_at(z, states, u):
    """`model_step` on `states[0]`: how Python steps a model it keeps as a one-element array.
    numba takes an array from Python in about 0.1 µs and a record (np.void) in about 2, since it
    formats the record's dtype on every call (docs/performance-log.md)."""
    model_step(z, states[0], u)


class StateView:
    """A MODEL record seen from Python: theta and omega read and write it. It keeps the record's
    one-element array (and the record's field there, for a model inside a larger record), not the
    record: it reads what compiled code writes into the array, also in a copy of its owner."""

    __slots__ = ("_field", "array")

    def __init__(self, array: np.ndarray, field: str = ""):
        self.array = array
        """The record's one-element array, which compiled code steps (with `field`, a larger record's)."""
        self._field = field

    def _record(self) -> np.void:
        record = self.array[0]
        return record[self._field] if self._field else record

    @property
    def theta(self) -> float:
        return float(self._record()["theta"])

    @theta.setter
    def theta(self, value: float) -> None:
        self._record()["theta"] = value

    @property
    def omega(self) -> float:
        return float(self._record()["omega"])

    @omega.setter
    def omega(self, value: float) -> None:
        self._record()["omega"] = value


class LinearModel(StateView):
    """A nominal arm model, theta' = omega, omega' = (Kt u - B omega)/J, stepped exactly."""

    __slots__ = ("T", "_step", "a", "zoh")

    def __init__(self, params: ArmParams, T: float, theta: float = 0.0, omega: float = 0.0):
        super().__init__(model_record(theta, omega))
        self.zoh = model_zoh(params, T)
        self.a, self.T = self.zoh.a, T
        self._step = FastCall(model_step_at)

    def step(self, u: float) -> None:
        """Advance one tick with u (A) held."""
        self._step(self.zoh, self.array, u)

    def propagate(self, d_theta: float, d_omega: float, ticks: int) -> tuple[float, float]:
        """Phi^ticks applied to a state difference (the free response over `ticks`)."""
        return model_propagate(self.zoh, d_theta, d_omega, ticks)


class Arm(StateView):
    """The actual arm: RK4 with `substeps` per tick, current held over the tick, against its load
    and, if it has one, its wall."""

    __slots__ = ("T", "_h", "_load", "_params", "load", "params", "substeps", "wall")

    def __init__(self, params: ArmParams, load: Load, T: float, substeps: int = 4,
                 theta: float = 0.0, omega: float = 0.0, wall: WallNumbers = NO_WALL):
        super().__init__(model_record(theta, omega))
        self.params = params
        self.load = load
        self.T = T
        self.substeps = substeps
        self._h = T / substeps
        self._params = ArmNumbers(params.Kt, params.J, params.B)
        self._load: LoadNumbers = load.numbers()
        self.wall = wall

    def step(self, u: float, t: float) -> None:
        """Advance from time t (s) to t + T with u (A) held."""
        arm_step(self._params, self._load, self.wall, self._h, self.substeps, self.array[0], u, t)

    def contact(self) -> tuple[float, float]:
        """The wall's torque on the arm now (N m) and the penetration (rad); zeros without a wall."""
        theta, omega = self.theta, self.omega
        return float(contact_torque(self.wall, theta, omega)), float(penetration(self.wall, theta))
