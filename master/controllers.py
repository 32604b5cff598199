"""Master configurations (paper §4): what turns r and the regulated feedback into u.

Each takes the reference r(k) and the feedback played at master tick k,
which is the slave-model state of L_rt ticks earlier in master time
(L_rt = L_c + L_f), and returns u(k) in A. `theta_hat` is the master's
estimate of the slave model's angle now.

Every built-in scheme is written once, in `control`, compiled (common/jit.py),
on the `ControlGains` of a setup and a `CONTROL` record with the delay
`Rings`: the master core's `Controller` calls it tick by tick and the compiled
engines call it from their loops. master/schemes.py says what each scheme
is; a user's own controller is a plugin (`PluginController`,
docs/controllers.md).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from telemu.common.jit import RecordView, jit
from telemu.common.plant import MODEL, StateView, Zoh, model_propagate, model_step, model_zoh, saturate
from telemu.common.wave import clamp, wave_bound
from telemu.master.config import MasterSetup
from telemu.master.pid import PID_STATE, pid_record, pid_update
from telemu.master.plugins import build_plugin
from telemu.master.schemes import ASP, CDOB, PID_ON_FEEDBACK, SCHEMES, SMO, SP


class ControlGains(NamedTuple):
    """What `control` takes of a setup, for every scheme (each reads its own)."""

    kind: int
    T: float
    limit: float
    """i_max, A."""
    round_trip: int
    """L_rt, ticks."""
    zoh: Zoh
    """The nominal model (common/plant.py)."""
    kpm: float
    """asp: M's gains (eq. 11-13)."""
    kdm: float
    c: float
    """smo: the sliding manifold's c and the reaching law's d (eq. 18-30)."""
    d: float
    accel_per_amp: float
    """smo: K_t / J of the nominal arm: u_o, an acceleration, divided out."""
    cdob_a: float
    """cdob: e^{-g T}, the low-pass filter's pole."""
    wave_b: float
    """wave: the impedance, its sqrt(2b), the master's speed limit and the largest wave."""
    wave_root: float
    max_speed: float
    wave_bound: float


CONTROL = np.dtype([
    ("pid", PID_STATE), ("model", MODEL), ("observer", MODEL),
    ("theta_hat", np.float64), ("epsilon", np.float64), ("u_r", np.float64),
    ("last_eps", np.float64), ("has_last_eps", np.bool_),
    ("u_o", np.float64), ("sigma", np.float64), ("sigma_prev", np.float64),
    ("d_hat", np.float64), ("r_last", np.float64), ("has_r_last", np.bool_), ("force", np.float64),
])
"""A scheme's state: C, the delay-free nominal model, the SMO's observer, and each scheme's own."""


class Rings(NamedTuple):
    """The last L_rt + 1 ticks of what a predictor delays, by k % (L_rt + 1)."""

    y: np.ndarray
    """y_m, the model's angle (sp, asp)."""
    x: np.ndarray
    """(theta, omega) of the model (smo)."""
    u: np.ndarray
    """u (smo's observer input)."""


def control_gains(setup: MasterSetup) -> ControlGains:
    m, plant, T = setup.master, setup.plant, setup.T
    nominal = plant.params
    b = m.wave_gains.b if m.configuration == "wave" else 1.0
    return ControlGains(SCHEMES[m.configuration].code, T, plant.i_max_A, setup.model_delay_ticks,
                        model_zoh(nominal, T), m.asp.kpm, m.asp.kdm, m.smo.c, m.smo.d, nominal.Kt / nominal.J,
                        math.exp(-m.cdob.g * T), b, math.sqrt(2.0 * b), plant.max_speed_rad_s,
                        wave_bound(b, plant))


def control_record(setup: MasterSetup) -> np.ndarray:
    """A one-element CONTROL array at tick 0: C from the setup's gains, the SMO observer at its offset."""
    g = setup.master.pid
    out = np.zeros(1, CONTROL)
    out[0]["pid"] = pid_record(g.kp, g.ki, g.kd, setup.T, setup.plant.i_max_A)[0]
    out[0]["observer"]["theta"] = setup.master.smo.initial_offset_rad
    return out


def rings(round_trip: int) -> Rings:
    n = round_trip + 1
    return Rings(np.zeros(n), np.zeros((n, 2)), np.zeros(n))


@jit
def control(g, s, rings, k, r, theta_fb, second, y_then, scheduled):
    """u(k) in A for reference r (rad) and the feedback played at tick k: theta_fb (rad) and its
    second component (omega rad/s, or with wave variables the returning wave). `y_then` is the
    predictor's delayed model output when the adaptive regulator schedules it (`scheduled`);
    otherwise the rings keep it. Sets s.theta_hat, and each scheme's own readouts."""
    kind = g.kind
    n = rings.y.shape[0]
    pid, model = s.pid, s.model
    if kind == PID_ON_FEEDBACK:  # `pid`: C on the raw delayed feedback; a baseline, unstable at these delays
        s.theta_hat = theta_fb
        return pid_update(pid, r - theta_fb)
    if kind == SP or kind == ASP:  # noqa: SIM109 (compiled: plain comparisons)
        # sp: the classic Smith predictor (Smith 1959, the paper's [19]; its §4.1): C on
        # y_m(k) + theta_fb - y_m(k - L_rt). asp: Astrom, Hang and Lim (1994), the paper's [20], §4.1
        # and Fig. 3: C on the delay-free model only, u_r = C(r - y_m), and M_asp (a PD, eq. 11-13)
        # on eps = theta_fb - y_m(k - L_rt): u = sat(u_r - M(eps)). Eqs. 3-10 are missing from the
        # paper's text; docs/paper-notes.md has this reading.
        y = model.theta
        if not scheduled:  # y_m(k - L_rt), 0 before the start
            rings.y[k % n] = y
            y_then = rings.y[(k + 1) % n]
        eps = theta_fb - y_then
        s.epsilon = eps
        s.theta_hat = y + eps
        if kind == SP:
            u = pid_update(pid, r - s.theta_hat)
            model_step(g.zoh, model, u)
            return u
        u_r = pid_update(pid, r - y)
        s.u_r = u_r
        # M_asp(s) = kPM + kDM s, its derivative a backward difference.
        m = g.kpm * eps + (0.0 if not s.has_last_eps else g.kdm * (eps - s.last_eps) / g.T)
        s.last_eps, s.has_last_eps = eps, True
        model_step(g.zoh, model, u_r)
        return saturate(u_r - m, g.limit)
    if kind == SMO:
        # smo: paper §4.2, with the time alignment of docs/paper-notes.md. The observer estimates
        # the slave model's state at the measurement's own time, driven by u(k - L_rt) (eq. 15,
        # 17) and by the sliding-mode input u_o of eq. 30 on sigma = c e + e' (eq. 18-19); C acts
        # on x_hat = x_m(k) + Phi^L_rt (x_d - x_m(k - L_rt)).
        obs = s.observer
        e = theta_fb - obs.theta  # eq. 19
        sigma = g.c * e + (second - obs.omega)  # eq. 18
        s.sigma = sigma
        s.u_o += ((1.0 + g.d * g.T) * sigma - s.sigma_prev) / g.T  # eq. 30
        s.sigma_prev = sigma
        rings.x[k % n, 0], rings.x[k % n, 1] = model.theta, model.omega
        th_then, om_then = rings.x[(k + 1) % n, 0], rings.x[(k + 1) % n, 1]
        d_theta, _ = model_propagate(g.zoh, obs.theta - th_then, obs.omega - om_then, g.round_trip)
        s.theta_hat = model.theta + d_theta
        u = pid_update(pid, r - s.theta_hat)
        rings.u[k % n] = u
        model_step(g.zoh, obs, rings.u[(k + 1) % n] + s.u_o / g.accel_per_amp)
        model_step(g.zoh, model, u)
        return u
    if kind == CDOB:
        # cdob: the communication disturbance observer of Natori and Ohnishi (the paper's [21,
        # 22]): d_hat = g/(s + g) (y_m - theta_fb), stepped exactly (ZOH), theta_hat = theta_fb +
        # d_hat, u = C(r - theta_hat) (docs/controllers.md).
        y = model.theta
        a = g.cdob_a
        s.d_hat = a * s.d_hat + (1.0 - a) * (y - theta_fb)
        s.theta_hat = theta_fb + s.d_hat
        s.epsilon = s.theta_hat - y
        u = pid_update(pid, r - s.theta_hat)
        model_step(g.zoh, model, u)
        return u
    # wave: wave variables (Niemeyer and Slotine 1991; 2004), the passivity-based baseline: a
    # velocity source following r, xdot_m = (r(k) - r(k-1)) / T within +-max_speed; with the
    # returning wave v_m it sends u_m = sqrt(2b) xdot_m - v_m and would reflect
    # F_m = b xdot_m - sqrt(2b) v_m to an operator's hand. theta_hat is the feedback itself.
    xdot = 0.0 if not s.has_r_last else clamp((r - s.r_last) / g.T, g.max_speed)
    s.r_last, s.has_r_last = r, True
    s.theta_hat = theta_fb
    s.force = g.wave_b * xdot - g.wave_root * second
    return clamp(g.wave_root * xdot - second, g.wave_bound)


class Controller:
    """A built-in scheme as the master core runs it: its record and rings, stepped by `control`.
    With the adaptive regulator a predictor's model delay is `delayed` (master/adaptive.py)."""

    def __init__(self, setup: MasterSetup, delayed: Any = None):
        self.scheme = SCHEMES[setup.master.configuration]
        self.gains = control_gains(setup)
        self.record = control_record(setup)
        self.rings = rings(setup.model_delay_ticks)
        self._delayed = delayed if self.scheme.predicts else None
        self._k = 0

    _s = RecordView("record")

    @property
    def theta_hat(self) -> float:
        return float(self._s["theta_hat"])

    @property
    def model(self) -> StateView:
        """The delay-free nominal model (sp, asp, smo, cdob)."""
        return StateView(self.record, "model")

    @property
    def observer(self) -> StateView:
        """smo: the observer."""
        return StateView(self.record, "observer")

    @property
    def d_hat(self) -> float:
        """cdob: the estimated communication disturbance, rad."""
        return float(self._s["d_hat"])

    @property
    def force(self) -> float:
        """wave: F_m, N m, what the operator would feel."""
        return float(self._s["force"])

    def update(self, r: float, theta_fb: float, second: float) -> float:
        delayed = self._delayed
        y_then = delayed.push(float(self._s["model"]["theta"])) if delayed is not None else 0.0
        u = control(self.gains, self._s, self.rings, self._k, r, theta_fb, second, y_then, delayed is not None)
        self._k += 1
        return float(u)


class PluginController:
    """`plugin`: a user's controller (docs/controllers.md), held to the same contract.

    Its u is saturated to +-i_max like the built-ins'; the master core sends a
    non-finite u as 0 A and counts it, so a bug in a plugin cannot put NaN on
    the wire.
    """

    def __init__(self, inner, limit: float):
        self.inner = inner
        self.limit = limit
        self.theta_hat = 0.0

    def update(self, r: float, theta_fb: float, omega_fb: float) -> float:
        u = float(self.inner.update(r, theta_fb, omega_fb))
        self.theta_hat = float(getattr(self.inner, "theta_hat", theta_fb))
        return saturate(u, self.limit) if math.isfinite(u) else u


def make_pid(setup: MasterSetup):
    """C, the paper's PID, with the setup's gains and the current limit."""
    from telemu.master.pid import PID

    g = setup.master.pid
    return PID(g.kp, g.ki, g.kd, setup.T, setup.plant.i_max_A)


def make_controller(setup: MasterSetup, delayed=None):
    """The configuration named by master.configuration, with its gains; `delayed` is the adaptive
    regulator's model delay for the predictors (master/adaptive.py)."""
    if setup.master.configuration == "plugin":
        return PluginController(build_plugin(setup), setup.plant.i_max_A)
    return Controller(setup, delayed)
