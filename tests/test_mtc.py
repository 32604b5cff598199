"""Model tracking control (slave/mtc.py): the corrected law against its continuous closed loop,
and the paper's literal eq. 57 shown unstable."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from telemu.common.loads import StepLoad
from telemu.common.plant import Arm, ArmParams
from telemu.slave.mtc import ModelTrackingControl

NOMINAL = ArmParams(2.0, 0.012, 0.207)
T = 1e-3
K = 200.0


def discrete_error(law, load, ticks, theta0=0.0, actual=NOMINAL):
    """The arm under MTC alone, tracking a model at rest at 0: e = theta_act."""
    arm = Arm(actual, load, T, theta=theta0)
    mtc = ModelTrackingControl(NOMINAL, K, T, law)
    out = []
    for k in range(ticks):
        e = arm.theta
        out.append(e)
        u = mtc.output(e)
        mtc.advance(e, saturated=False)
        arm.step(u, k * T)
    return np.array(out)


def continuous_error(load, t_end, theta0=0.0):
    """The same loop in continuous time: states theta, omega, z, z' with z'' = -a z' + e."""
    a, gain = NOMINAL.B / NOMINAL.J, NOMINAL.J * K / NOMINAL.Kt

    def f(t, x):
        theta, omega, z, zd = x
        u = -gain * (2 * theta + K * z)
        return [omega, (NOMINAL.Kt * u - NOMINAL.B * omega - load.torque(t, theta)) / NOMINAL.J,
                zd, -a * zd + theta]

    t = np.arange(0, t_end, T)
    sol = solve_ivp(f, (0, t_end), [theta0, 0, 0, 0], t_eval=t, rtol=1e-10, atol=1e-12,
                    method="DOP853", max_step=T)
    return sol.y[0]


def test_corrected_law_matches_its_continuous_closed_loop_and_rejects_a_constant_load():
    load = StepLoad(0.1, 3.0)  # 3 N m from t = 0.1 s
    ticks = 3000
    ours = discrete_error("corrected", load, ticks)
    truth = continuous_error(load, ticks * T)
    peak = np.max(np.abs(truth))
    assert peak > 1e-3  # the load does push the arm off the model
    # ZOH at 1 kHz against a loop of ~14 rad/s: a few percent of the peak at most.
    assert np.max(np.abs(ours - truth)) < 0.05 * peak
    assert abs(ours[-1]) < 1e-3 * peak  # (s(s+a)+k)^2 e = -s(s+a) d / J_n: no steady error


def test_corrected_law_recovers_from_an_initial_offset_with_mismatch():
    actual = ArmParams(2.0, 0.012 * 1.3, 0.207 * 0.7)
    e = discrete_error("corrected", StepLoad(0.0, 0.0), 3000, theta0=0.2, actual=actual)
    assert abs(e[-1]) < 1e-4 and np.all(np.isfinite(e))


def test_literal_eq57_is_unstable_at_the_predicted_rate():
    e = discrete_error("paper-eq57", StepLoad(0.0, 0.0), 2000, theta0=1e-9)
    a = NOMINAL.B / NOMINAL.J
    # (s(s+a) - k)(s(s+a) + k) e = 0 has the real root s = (-a + sqrt(a^2 + 4k))/2 > 0.
    rate = (-a + math.sqrt(a * a + 4 * K)) / 2
    assert rate > 7.0
    measured = math.log(abs(e[1999]) / abs(e[1499])) / 0.5
    assert measured == pytest.approx(rate, rel=0.02)
    assert abs(e[-1]) > 1e3 * 1e-9


def test_frozen_while_saturated():
    mtc = ModelTrackingControl(NOMINAL, K, T)
    mtc.advance(0.5, saturated=True)
    assert mtc.output(0.0) == 0.0
    mtc.advance(0.5, saturated=False)
    assert mtc.output(0.0) != 0.0


def test_unknown_law_is_refused():
    with pytest.raises(ValueError):
        ModelTrackingControl(NOMINAL, K, T, "eq-58")
