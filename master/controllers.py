"""Master configurations (paper §4): what turns r and the regulated feedback into u.

Each takes the reference r(k) and the feedback played at master tick k,
which is the slave-model state of L_rt ticks earlier in master time
(L_rt = L_c + L_f), and returns u(k) in A. `theta_hat` is the master's
estimate of the slave model's angle now.
"""

from __future__ import annotations

import math
from collections import deque

from telemu.common.plant import ArmParams, LinearModel, saturate
from telemu.common.wave import clamp, wave_bound
from telemu.master.config import MasterSetup
from telemu.master.pid import PID
from telemu.master.plugins import build_plugin


class _Delayed:
    """x(k - n) from a stream of x(k), with x(j < 0) = initial."""

    __slots__ = ("_buf",)

    def __init__(self, n: int, initial):
        self._buf = deque([initial] * (n + 1), maxlen=n + 1)

    def push(self, x):
        """Append x(k); returns x(k - n)."""
        self._buf.append(x)
        return self._buf[0]


class PidOnFeedback:
    """`pid`: C on the raw delayed feedback; a baseline, unstable at the paper's delays."""

    def __init__(self, pid: PID):
        self.pid = pid
        self.theta_hat = 0.0

    def update(self, r: float, theta_fb: float, omega_fb: float) -> float:
        self.theta_hat = theta_fb
        return self.pid.update(r - theta_fb)


class SmithPredictor:
    """`sp`: the classic Smith predictor (Smith 1959, the paper's [19]; its §4.1).

    C acts on y_m(k) + theta_fb - y_m(k - L_rt): the delay-free model's output,
    corrected by how far the delayed feedback is from the model delayed alike.
    With the adaptive regulator, `delayed` follows the switches (master/adaptive.py).
    """

    def __init__(self, pid: PID, nominal: ArmParams, T: float, round_trip_ticks: int, delayed=None):
        self.pid = pid
        self.model = LinearModel(nominal, T)
        self._delayed = delayed or _Delayed(round_trip_ticks, 0.0)
        self.theta_hat = 0.0
        self.epsilon = 0.0

    def update(self, r: float, theta_fb: float, omega_fb: float) -> float:
        y = self.model.theta
        self.epsilon = theta_fb - self._delayed.push(y)
        self.theta_hat = y + self.epsilon
        u = self.pid.update(r - self.theta_hat)
        self.model.step(u)
        return u


class AstromSmithPredictor:
    """`asp`: Astrom, Hang and Lim (1994), the paper's [20], §4.1 and Fig. 3.

    The set-point loop runs on the delay-free model only: u_r = C(r - y_m),
    with y_m driven by u_r. The disturbance loop is M_asp, a PD (its gains by
    eq. 11-13), on eps = theta_fb - y_m(k - L_rt): u = sat(u_r - M(eps)).
    Eqs. 3-10 are missing from the paper's text; docs/paper-notes.md has this reading.
    With the model exact, eps is zero and the two responses are decoupled.
    """

    def __init__(self, pid: PID, nominal: ArmParams, T: float, round_trip_ticks: int,
                 kpm: float, kdm: float, limit: float, delayed=None):
        self.pid = pid
        self.model = LinearModel(nominal, T)
        self._delayed = delayed or _Delayed(round_trip_ticks, 0.0)
        self.kpm, self.kdm, self.T, self.limit = kpm, kdm, T, limit
        self._last_eps: float | None = None
        self.theta_hat = 0.0
        self.epsilon = 0.0
        self.u_r = 0.0

    def update(self, r: float, theta_fb: float, omega_fb: float) -> float:
        y = self.model.theta
        eps = self.epsilon = theta_fb - self._delayed.push(y)
        self.theta_hat = y + eps
        u_r = self.u_r = self.pid.update(r - y)
        last = self._last_eps
        # M_asp(s) = kPM + kDM s, its derivative a backward difference.
        m = self.kpm * eps + (0.0 if last is None else self.kdm * (eps - last) / self.T)
        self._last_eps = eps
        self.model.step(u_r)
        return saturate(u_r - m, self.limit)


class CommunicationDisturbanceObserver:
    """`cdob`: the communication disturbance observer of Natori and Ohnishi (the paper's [21, 22]).

    The delayed feedback is read as the true angle less a "communication
    disturbance", d = theta - theta_fb. The observer estimates it from the
    delay-free nominal model y_m, driven by the current input, through a
    first-order low-pass filter of bandwidth g:

        d_hat = g / (s + g) (y_m - theta_fb),   theta_hat = theta_fb + d_hat,   u = C(r - theta_hat)

    The filter is stepped exactly (ZOH): d_hat(k) = a d_hat(k-1) + (1 - a)(y_m(k) - theta_fb(k)),
    a = e^{-g T}. With g large (a = 0), theta_hat is y_m: the delay-free loop on the model, exact under P1;
    with g -> 0, theta_hat is theta_fb: a PID on raw delayed feedback. Unlike a Smith predictor,
    it never subtracts a delayed model, so in between it lags (docs/controllers.md).
    """

    def __init__(self, pid: PID, nominal: ArmParams, T: float, g: float):
        self.pid = pid
        self.model = LinearModel(nominal, T)
        self.a = math.exp(-g * T)
        self.d_hat = 0.0
        self.theta_hat = 0.0
        self.epsilon = 0.0

    def update(self, r: float, theta_fb: float, omega_fb: float) -> float:
        y = self.model.theta
        self.d_hat = self.a * self.d_hat + (1.0 - self.a) * (y - theta_fb)
        self.theta_hat = theta_fb + self.d_hat
        self.epsilon = self.theta_hat - y
        u = self.pid.update(r - self.theta_hat)
        self.model.step(u)
        return u


class SlidingModeObserver:
    """`smo`: paper §4.2, with the time alignment of docs/paper-notes.md.

    The observer x_d estimates the slave-model state at the measurement's
    own time, driven by u(k - L_rt) (eq. 15, 17) and by the sliding-mode
    input u_o of eq. 30 on the manifold sigma = c e + e' (eq. 18-19).
    C acts on x_hat = x_m(k) + Phi^L_rt (x_d - x_m(k - L_rt)): the estimate
    carried forward to now by the delay-free model x_m.
    """

    def __init__(self, pid: PID, nominal: ArmParams, T: float, round_trip_ticks: int,
                 c: float, d: float, initial_offset_rad: float = 0.0):
        self.pid = pid
        self.T, self.c, self.d = T, c, d
        self.model = LinearModel(nominal, T)
        self.observer = LinearModel(nominal, T, theta=initial_offset_rad)
        # u_o is an acceleration (rad/s^2): the observer's input gain divided out.
        self._accel_per_amp = nominal.Kt / nominal.J
        self._n = round_trip_ticks
        self._delayed_state = _Delayed(round_trip_ticks, (0.0, 0.0))
        self._delayed_u = _Delayed(round_trip_ticks, 0.0)
        self._sigma_prev = 0.0
        self.u_o = 0.0
        self.sigma = 0.0
        self.theta_hat = 0.0

    def update(self, r: float, theta_fb: float, omega_fb: float) -> float:
        obs, model = self.observer, self.model
        e = theta_fb - obs.theta                                 # eq. 19
        sigma = self.sigma = self.c * e + (omega_fb - obs.omega)  # eq. 18
        self.u_o += ((1.0 + self.d * self.T) * sigma - self._sigma_prev) / self.T  # eq. 30
        self._sigma_prev = sigma
        th_then, om_then = self._delayed_state.push((model.theta, model.omega))
        d_theta, _ = model.propagate(obs.theta - th_then, obs.omega - om_then, self._n)
        self.theta_hat = model.theta + d_theta
        u = self.pid.update(r - self.theta_hat)
        obs.step(self._delayed_u.push(u) + self.u_o / self._accel_per_amp)
        model.step(u)
        return u


class WaveVariables:
    """`wave`: wave variables (Niemeyer and Slotine 1991; 2004), the passivity-based baseline.

    The master is a velocity source following r: xdot_m = (r(k) - r(k-1)) / T,
    within +-plant.max_speed. With the returning wave v_m (the feedback's
    second component, common/wave.py) it sends u_m = sqrt(2b) xdot_m - v_m and
    would reflect F_m = b xdot_m - sqrt(2b) v_m to an operator's hand. No model,
    no prediction: theta_hat is the delayed feedback itself. The slave is a wave
    port (slave/wave.py); no PID is involved.
    """

    def __init__(self, b: float, T: float, max_speed: float, bound: float):
        self.root = math.sqrt(2.0 * b)
        self.b, self.T, self.max_speed, self.bound = b, T, max_speed, bound
        self._r_last: float | None = None
        self.theta_hat = 0.0
        self.force = 0.0
        """F_m, N m: what the operator would feel."""

    def update(self, r: float, theta_fb: float, v_m: float) -> float:
        last = self._r_last
        xdot = 0.0 if last is None else clamp((r - last) / self.T, self.max_speed)
        self._r_last = r
        self.theta_hat = theta_fb
        self.force = self.b * xdot - self.root * v_m
        return clamp(self.root * xdot - v_m, self.bound)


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


def make_pid(setup: MasterSetup) -> PID:
    """C, the paper's PID, with the setup's gains and the current limit."""
    g = setup.master.pid
    return PID(g.kp, g.ki, g.kd, setup.T, setup.plant.i_max_A)


def make_controller(setup: MasterSetup, delayed=None):
    """The configuration named by master.configuration, with its gains; `delayed` is the adaptive
    regulator's model delay for the predictors (master/adaptive.py)."""
    m, T, limit = setup.master, setup.T, setup.plant.i_max_A
    nominal, n = setup.plant.params, setup.round_trip_ticks
    if m.configuration == "plugin":
        return PluginController(build_plugin(setup), limit)
    pid = make_pid(setup)
    if m.configuration == "pid":
        return PidOnFeedback(pid)
    if m.configuration == "sp":
        return SmithPredictor(pid, nominal, T, n, delayed)
    if m.configuration == "asp":
        return AstromSmithPredictor(pid, nominal, T, n, m.asp.kpm, m.asp.kdm, limit, delayed)
    if m.configuration == "cdob":
        return CommunicationDisturbanceObserver(pid, nominal, T, m.cdob.g)
    if m.configuration == "wave":
        b = m.wave_gains.b
        return WaveVariables(b, T, setup.plant.max_speed_rad_s, wave_bound(b, setup.plant))
    return SlidingModeObserver(pid, nominal, T, n, m.smo.c, m.smo.d, m.smo.initial_offset_rad)
