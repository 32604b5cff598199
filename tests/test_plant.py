"""The arm and loads against scipy's solve_ivp at tight tolerance (common/plant.py)."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from telemu.common.loads import GravityLoad, NoLoad, SineLoad, StepLoad, TableLoad
from telemu.common.plant import Arm, ArmParams, LinearModel, saturate

TABLE1 = ArmParams(Kt=2.0, J=0.012, B=0.207)
T = 1e-3


def current(k):
    """A rich, piecewise-constant current profile (A): steps, a ramp and a sine."""
    t = k * T
    return 3.0 * math.sin(2.1 * t) + (2.0 if 2.0 < t < 4.0 else 0.0) - 0.3 * (t % 1.5)


def reference_solution(params, load, ticks, theta0=0.0):
    """solve_ivp over each tick with the current held (ZOH), rtol 1e-12."""
    x = np.array([theta0, 0.0])
    out = [x[0]]
    for k in range(ticks):
        u = current(k)

        def f(t, s, u=u):
            return [s[1], (params.Kt * u - params.B * s[1] - load.torque(t, s[0])) / params.J]

        sol = solve_ivp(f, (k * T, (k + 1) * T), x, method="DOP853", rtol=1e-12, atol=1e-13)
        x = sol.y[:, -1]
        out.append(x[0])
    return np.array(out)


def simulate_arm(params, load, ticks, theta0=0.0, substeps=4):
    arm = Arm(params, load, T, substeps, theta=theta0)
    out = [arm.theta]
    for k in range(ticks):
        arm.step(current(k), k * T)
        out.append(arm.theta)
    return np.array(out)


@pytest.mark.slow
@pytest.mark.parametrize("load, mismatch", [
    (NoLoad(), (1.0, 1.0, 1.0)),
    (GravityLoad(10.0), (1.0, 1.3, 0.7)),
    (SineLoad(2.0, 0.7, 0.3, 0.5), (0.9, 1.0, 1.2)),
    (StepLoad(3.0005, -4.0), (1.0, 1.0, 1.0)),
    (TableLoad(((0.0, 0.0), (2.0, 3.0), (6.0, -2.0))), (1.0, 1.0, 1.0)),
])
def test_rk4_matches_solve_ivp_within_1e_6_rad_over_10_s(load, mismatch):
    kt, j, b = mismatch
    params = ArmParams(TABLE1.Kt * kt, TABLE1.J * j, TABLE1.B * b)
    ticks = 10_000
    ours = simulate_arm(params, load, ticks, theta0=0.3)
    truth = reference_solution(params, load, ticks, theta0=0.3)
    assert np.max(np.abs(ours - truth)) < 1e-6


def test_exact_zoh_model_matches_the_closed_form():
    """theta' = omega, omega' = -a omega + b u from rest under constant u: closed form."""
    model = LinearModel(TABLE1, T)
    a, b, u = TABLE1.B / TABLE1.J, TABLE1.Kt / TABLE1.J, 1.5
    for _ in range(5000):
        model.step(u)
    t = 5.0
    omega = b * u / a * (1 - math.exp(-a * t))
    theta = b * u / a * (t - (1 - math.exp(-a * t)) / a)
    assert model.omega == pytest.approx(omega, rel=1e-10)
    assert model.theta == pytest.approx(theta, rel=1e-10)


def test_propagate_is_the_free_response():
    model = LinearModel(TABLE1, T)
    free = LinearModel(TABLE1, T, theta=0.2, omega=-1.5)
    for _ in range(800):
        free.step(0.0)
    assert model.propagate(0.2, -1.5, 800) == pytest.approx((free.theta, free.omega), rel=1e-12)


def test_zero_friction_model_is_a_double_integrator():
    model = LinearModel(ArmParams(2.0, 0.5, 0.0), T)
    for _ in range(1000):
        model.step(1.0)
    assert model.omega == pytest.approx(4.0, rel=1e-12)
    assert model.theta == pytest.approx(2.0, rel=1e-12)


def test_saturate():
    assert saturate(9.0, 7.5) == 7.5 and saturate(-9.0, 7.5) == -7.5 and saturate(1.0, 7.5) == 1.0


def test_loads():
    assert GravityLoad(10.0).torque(0.0, math.pi / 2) == pytest.approx(10.0)
    assert StepLoad(1.0, 2.0).torque(0.99, 0.0) == 0.0 and StepLoad(1.0, 2.0).torque(1.0, 0.0) == 2.0
    table = TableLoad(((1.0, 0.0), (3.0, 4.0)))
    assert [table.torque(t, 0.0) for t in (0.0, 2.0, 5.0)] == [0.0, 2.0, 4.0]
    assert SineLoad(2.0, 0.25, 0.0, 1.0).torque(1.0, 0.0) == pytest.approx(3.0)
