"""The arm in MuJoCo (slave/mujoco_arm.py): the same link and wall as telemu's RK4 arm, its
contact matching the spring-damper's, repeatable runs that replay, and bad models refused."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mujoco")

from telemu import cli  # after the skip: these tests need the contact extra
from telemu.common.contact import Wall, wall_numbers
from telemu.common.loads import NoLoad, SineLoad
from telemu.common.plant import Arm, ArmParams
from telemu.common.schema import ConfigError
from telemu.config import load_config
from telemu.slave.core import SlaveCore
from telemu.slave.mujoco_arm import IMPEDANCE, MujocoArm

TABLE1 = ArmParams(Kt=2.0, J=0.012, B=0.207)
T = 1e-3
WALL = wall_numbers(Wall(position_rad=0.8, stiffness_Nm_per_rad=500.0, damping_Nms_per_rad=1.0))
MUJOCO = ["--set", "slave.plant.kind='mujoco'"]


def both(theta0, load=None, wall=WALL):
    load = load or NoLoad()
    return (Arm(TABLE1, load, T, 4, theta=theta0, wall=wall),
            MujocoArm(TABLE1, load, T, 4, theta=theta0, wall=wall))


def test_at_rest_on_the_wall_mujocos_penetration_is_the_spring_dampers_but_for_its_impedance():
    _, arm = both(0.8)
    u = 3.0
    for k in range(4000):
        arm.step(u, k * T)
    torque, depth = arm.contact()
    tau = TABLE1.Kt * u
    assert depth == pytest.approx((1 - IMPEDANCE) * tau / 500.0, rel=1e-9)  # docs/contact.md's mapping
    assert torque == pytest.approx(tau, rel=1e-9)


def test_a_slow_approach_and_press_agrees_with_the_spring_damper_wall():
    """Creep into the wall at 0.1 A, then press up to 3.1 A over a second: force and penetration of
    the two arms within what MuJoCo's impedance (1e-4) explains."""
    rk4, mj = both(0.7)
    worst_force = worst_depth = peak = 0.0
    for k in range(3000):
        t = k * T
        (f_a, p_a), (f_m, p_m) = rk4.contact(), mj.contact()
        worst_force, worst_depth = max(worst_force, abs(f_a - f_m)), max(worst_depth, abs(p_a - p_m))
        peak = max(peak, f_a)
        u = 0.1 + (0.0 if t < 1.0 else min(3.0, 3.0 * (t - 1.0)))
        rk4.step(u, t)
        mj.step(u, t)
    assert peak == pytest.approx(6.2, rel=1e-2)  # 3.1 A held, and a little overshoot
    assert worst_force < 1e-3  # N m, of 6.2 (measured 1.0e-4)
    assert worst_depth < 2 * IMPEDANCE * 0.0124  # rad (measured 1.2e-6)


def test_free_motion_with_a_load_agrees_to_the_integrators_error():
    rk4, mj = both(0.0, SineLoad(amplitude_Nm=2.0, frequency_hz=3.0), wall_numbers(None))
    worst = 0.0
    for k in range(2000):
        u = 2.0 * math.sin(5.0 * k * T)
        rk4.step(u, k * T)
        mj.step(u, k * T)
        worst = max(worst, abs(rk4.theta - mj.theta))
    assert 0 < worst < 1e-5  # the load held over MuJoCo's sub-steps, evaluated at RK4's stages in telemu's


def sim(tmp_path, name, *extra):
    out = tmp_path / name
    assert cli.main(["sim", "contact-asp-wall", "--duration", "3", "--out", str(out), *MUJOCO, *extra]) == 0
    return out


def test_mujoco_runs_are_bit_for_bit_repeatable_and_replay_exactly(tmp_path, capsys):
    first, second = sim(tmp_path, "first"), sim(tmp_path, "second")
    for name in ("slave.csv", "master.csv", "netem.csv", "summary.json"):
        assert (first / name).read_bytes() == (second / name).read_bytes(), name
    assert "the cores engine ran this (slave.plant.kind = 'mujoco'" in capsys.readouterr().out
    replayed = tmp_path / "replayed"
    assert cli.main(["sim", "--replay", str(first), "--out", str(replayed)]) == 0
    assert (replayed / "slave.csv").read_bytes() == (first / "slave.csv").read_bytes()
    link = tmp_path / "link"
    assert cli.main(["sim", "contact-asp-wall", "--duration", "3", "--out", str(link)]) == 0
    a = json.loads((first / "summary.json").read_text())["contact"]
    b = json.loads((link / "summary.json").read_text())["contact"]
    assert a["contacts"] == b["contacts"] and a["peak_Nm"] == pytest.approx(b["peak_Nm"], rel=1e-3)
    assert a["max_penetration_rad"] == pytest.approx(b["max_penetration_rad"], rel=1e-3)


def test_a_non_finite_mujoco_state_puts_the_slave_in_safe_hold():
    config = load_config("contact-asp-wall", ["slave.plant.kind='mujoco'"])
    core = SlaveCore(config.slave_setup, session=1)
    core.tick(0, 0)
    core.arm.data.qvel[0] = math.nan
    _, row = core.tick(1, 1_000_000)
    assert row.state == "SAFE_HOLD" and core.invalid_ticks == 1
    assert np.isfinite(row.u_arm) and np.isfinite(row.theta_model)


@pytest.mark.parametrize("content, says", [
    (None, "cannot read"),
    ("<mujoco><worldbody><body", "is not a model MuJoCo loads"),
    ("not xml at all", "is not a model MuJoCo loads"),
    ("<mujoco><worldbody><body><joint type='slide'/><geom size='1'/></body></worldbody></mujoco>",
     "a hinge named 'hinge'"),
    ("<mujoco><worldbody><body><joint name='hinge'/><geom size='1'/></body></worldbody></mujoco>",
     "an actuator 'motor'"),
    ("x" * (1 << 21), "bytes; an arm's MJCF"),
])
def test_a_bad_mjcf_file_is_one_line_naming_the_key(tmp_path, content, says):
    path = tmp_path / "arm.xml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ConfigError, match=says) as info:
        load_config("contact-asp-wall", ["slave.plant.kind='mujoco'", f"slave.plant.model='{path}'"]).slave_setup  # noqa: B018
    assert info.value.key == "slave.plant.model"


def test_a_model_for_telemus_own_arm_is_refused():
    with pytest.raises(ConfigError) as info:
        load_config("contact-asp-wall", ["slave.plant.model='arm.xml'"]).slave_setup  # noqa: B018
    assert info.value.key == "slave.plant.model"


def test_the_command_says_so_in_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "telemu", "sim", "contact-asp-wall", *MUJOCO,
                           "--set", f"slave.plant.model='{tmp_path / 'none.xml'}'", "--out", str(tmp_path / "r")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip().count("\n") == 0 and "slave.plant.model" in done.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.realtime
def test_a_real_time_run_with_the_mujoco_arm_says_python_before_the_epoch_and_holds(tmp_path):
    from tests.test_realtime import launch

    run = tmp_path / "run"
    proc = launch(run, "contact-asp-wall", "--duration", "5", *MUJOCO)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr + stdout
    summary = json.loads((run / "summary.json").read_text())
    assert summary["slave_safe_hold_ticks"] == 0 and summary["master_degraded_ticks"] == 0
    assert summary["start"]["loops"]["slave"] == "Python: slave.plant.kind = 'mujoco' steps MuJoCo from Python"
    assert "slave ready after" in stdout and "(Python: slave.plant.kind = 'mujoco'" in stdout  # before the go
    assert summary["contact"]["contacts"] >= 1 and summary["contact"]["max_penetration_rad"] < 0.05
