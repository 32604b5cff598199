"""The main controller C against hand-computed values (master/pid.py)."""

import pytest

from telemu.master.pid import PID


def test_first_update_has_no_derivative_kick():
    pid = PID(kp=2.0, ki=0.0, kd=5.0, T=0.001, limit=100.0)
    assert pid.update(1.0) == pytest.approx(2.0)
    assert pid.components == (2.0, 0.0, 0.0)


def test_pid_sums_its_parts():
    pid = PID(kp=0.92, ki=0.1, kd=2.0, T=0.001, limit=1e9)
    pid.update(0.5)
    u = pid.update(0.7)
    p, i, d = 0.92 * 0.7, 0.1 * 0.001 * (0.5 + 0.7), 2.0 * (0.7 - 0.5) / 0.001
    assert pid.components == pytest.approx((p, i, d))
    assert u == pytest.approx(p + i + d)


def test_integral_of_a_constant_error_is_linear_in_time():
    pid = PID(kp=0.0, ki=3.0, kd=0.0, T=0.01, limit=1e9)
    for _ in range(100):
        u = pid.update(0.5)
    assert u == pytest.approx(3.0 * 0.5 * 1.0)


def test_output_is_saturated_and_the_integral_frozen_towards_the_error():
    pid = PID(kp=10.0, ki=1.0, kd=0.0, T=0.1, limit=7.5)
    for _ in range(50):
        assert pid.update(1.0) == 7.5
    assert pid.integral == 0.0  # saturated in the direction of e: never integrated
    # Error reverses: the output leaves saturation at once, with no wound-up integral.
    assert pid.update(-0.1) == pytest.approx(-1.0 - 0.01)


def test_integral_still_unwinds_while_saturated_against_the_error():
    pid = PID(kp=0.0, ki=1.0, kd=0.0, T=1.0, limit=1.0)
    pid.integral = 5.0
    pid.update(-0.5)  # u = 4.5 -> saturated high while e < 0: integrate
    assert pid.integral == 4.5


def test_reset_and_bad_arguments():
    pid = PID(1.0, 1.0, 1.0, 0.001, 7.5)
    pid.update(1.0)
    pid.reset()
    assert pid.integral == 0.0 and pid.update(0.0) == 0.0
    with pytest.raises(ValueError):
        PID(1.0, 1.0, 1.0, 0.0, 7.5)
    with pytest.raises(ValueError):
        PID(1.0, 1.0, 1.0, 0.001, 0.0)
