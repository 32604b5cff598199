"""The wall (common/contact.py): its closed forms under RK4, its one-sidedness, its config, its
metrics, and the same run from every engine."""

import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from telemu.common.contact import Wall, contact_torque, penetration, wall_numbers
from telemu.common.loads import NoLoad
from telemu.common.plant import Arm, ArmParams
from telemu.common.schema import ConfigError
from telemu.config import load_config
from telemu.metrics import contact_metrics

TABLE1 = ArmParams(Kt=2.0, J=0.012, B=0.207)
T = 1e-3
WALL = Wall(position_rad=0.8, stiffness_Nm_per_rad=500.0, damping_Nms_per_rad=1.0)


def pressed_arm(wall: Wall, theta0: float, substeps: int = 4) -> Arm:
    return Arm(TABLE1, NoLoad(), T, substeps, theta=theta0, wall=wall_numbers(wall))


def test_at_rest_on_the_wall_the_penetration_is_the_torque_over_the_stiffness():
    u = 3.0  # A: 6 N m into the wall
    arm = pressed_arm(WALL, 0.8)
    for k in range(3000):
        arm.step(u, k * T)
    assert arm.theta - 0.8 == pytest.approx(TABLE1.Kt * u / WALL.stiffness_Nm_per_rad, rel=1e-9)
    assert abs(arm.omega) < 1e-9
    torque, depth = arm.contact()
    assert torque == pytest.approx(TABLE1.Kt * u, rel=1e-9) and depth == pytest.approx(0.012, rel=1e-9)


def test_in_contact_the_arm_rings_at_the_walls_natural_frequency_and_damping_ratio():
    """Pressed by a constant torque and nudged, the arm never leaves the wall, so it is the linear
    oscillator J p'' + (B + D) p' + K p = tau: its closed form, to RK4's error."""
    u, nudge = 3.0, 0.002
    p_rest = TABLE1.Kt * u / WALL.stiffness_Nm_per_rad
    wn, zeta = WALL.contact_mode(TABLE1.J, TABLE1.B)
    assert (wn, zeta) == (pytest.approx(204.124, rel=1e-5), pytest.approx(0.246378, rel=1e-5))
    wd = wn * math.sqrt(1 - zeta * zeta)
    arm = pressed_arm(WALL, 0.8 + p_rest + nudge)
    got, want = [], []
    for k in range(200):
        t = k * T
        got.append(arm.theta - 0.8 - p_rest)
        want.append(nudge * math.exp(-zeta * wn * t) * (math.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2)
                                                        * math.sin(wd * t)))
        assert arm.contact()[1] > 0  # never left the wall
        arm.step(u, t)
    assert np.max(np.abs(np.array(got) - np.array(want))) < 1e-6 * nudge


def test_a_fast_approach_matches_solve_ivp_through_the_touch_and_the_bounce():
    """The unilateral wall, switching on and off inside ticks, against an adaptive integrator that
    stops at each touch and release (its events)."""
    u, theta0 = 4.0, 0.5
    K, D, w = WALL.stiffness_Nm_per_rad, WALL.damping_Nms_per_rad, WALL.position_rad
    numbers = wall_numbers(WALL)

    def f(t, s):
        return [s[1], (TABLE1.Kt * u - TABLE1.B * s[1] - contact_torque(numbers, s[0], s[1])) / TABLE1.J]

    ticks = 600
    t_end = ticks * T
    pieces, x, t0 = [], np.array([theta0, 0.0]), 0.0
    touch = lambda t, s: s[0] - w  # noqa: E731 - the events solve_ivp stops at
    touch.terminal = True
    release = lambda t, s: K * (s[0] - w) + D * s[1]  # noqa: E731
    release.terminal = True
    while t0 < t_end:
        in_contact = x[0] > w or (x[0] == w and x[1] > 0)
        sol = solve_ivp(f, (t0, t_end), x, method="DOP853", rtol=1e-12, atol=1e-14, dense_output=True,
                        events=[release] if in_contact else [touch])
        pieces.append(sol)
        t0, x = sol.t[-1], sol.y[:, -1].copy()
        x[0] += 1e-15 if not in_contact else 0.0  # step past the event it stopped at

    def exact(t):
        for piece in pieces:
            if piece.t[0] <= t <= piece.t[-1]:
                return piece.sol(t)[0]
        raise AssertionError(t)

    worst = {}
    for substeps in (4, 64):
        arm = pressed_arm(WALL, theta0, substeps)
        worst[substeps], touched = 0.0, 0
        for k in range(ticks):
            arm.step(u, k * T)
            worst[substeps] = max(worst[substeps], abs(arm.theta - exact((k + 1) * T)))
            touched += arm.contact()[1] > 0
        assert touched > 100
    # A touch inside a sub-step is a jump of D omega in the torque: RK4 loses its order there
    # (docs/contact.md): 3e-4 rad at the default 4 sub-steps, 1e-5 rad at 64, of a 0.02 rad press.
    assert worst[4] < 5e-4 and worst[64] < 2e-5


def test_the_wall_pushes_and_never_pulls_and_is_nothing_without_contact():
    w = wall_numbers(WALL)
    assert contact_torque(w, 0.79, -5.0) == 0.0 and penetration(w, 0.79) == 0.0
    assert contact_torque(w, 0.81, 1.0) == pytest.approx(500 * 0.01 + 1.0)
    assert contact_torque(w, 0.81, -50.0) == 0.0  # leaving fast: unloaded, not pulled back
    assert contact_torque(wall_numbers(None), 5.0, 5.0) == 0.0


def test_a_wall_below_is_the_mirror_of_a_wall_above():
    above = pressed_arm(WALL, 0.0)
    below = pressed_arm(Wall(position_rad=-0.8, side="below"), 0.0)
    for k in range(1500):
        u = 5.0 * math.sin(3.0 * k * T)
        above.step(u, k * T)
        below.step(-u, k * T)
        assert below.theta == -above.theta and below.contact()[0] == -above.contact()[0]


@pytest.mark.parametrize("override, key", [
    ("slave.wall.stiffness_Nm_per_rad=-1", "slave.wall.stiffness_Nm_per_rad"),
    ("slave.wall.stiffness_Nm_per_rad=nan", "slave.wall.stiffness_Nm_per_rad"),
    ("slave.wall.damping_Nms_per_rad=inf", "slave.wall.damping_Nms_per_rad"),
    ("slave.wall.position_rad=1e9", "slave.wall.position_rad"),
    ("slave.wall.side='left'", "slave.wall.side"),
    ("slave.wall.stiffness_Nm_per_rad=5e6", "slave.wall"),
])
def test_a_bad_wall_is_one_error_naming_its_key(override, key):
    with pytest.raises(ConfigError) as info:
        load_config("contact-asp-wall", [override]).slave_setup  # noqa: B018 - validated as a whole there
    assert info.value.key == key


def test_a_stiff_wall_says_how_many_substeps_rk4_needs():
    with pytest.raises(ConfigError, match=r"rk4_substeps >= \d+"):
        load_config("contact-asp-wall", ["slave.wall.stiffness_Nm_per_rad=5e6"]).slave_setup  # noqa: B018
    setup = load_config("contact-asp-wall", ["slave.wall.stiffness_Nm_per_rad=5e6",
                                             "slave.rk4_substeps=60"]).slave_setup
    assert setup.slave.wall.stiffness_Nm_per_rad == 5e6


def test_the_contact_metrics_of_hand_made_columns():
    config = load_config("contact-asp-wall")
    depth = np.array([0, 0, 0.01, 0.02, 0, 0, 0.01, 0.01, 0, 0.005, 0.004])
    torque = 500 * depth
    omega = np.array([1, 1, 1, -1, -1, 1, 0, -1, -1, 1, 0.0])
    slave = {"t": np.arange(len(depth)) * T, "contact_Nm": torque, "penetration_rad": depth,
             "in_contact": (depth > 0).astype(float), "omega_act": omega}
    m = contact_metrics(config, slave, len(depth))
    assert m["contacts"] == 3 and m["bounces"] == 2 and m["ticks_in_contact"] == 6
    assert m["peak_Nm"] == 10.0 and m["max_penetration_rad"] == 0.02
    assert m["rms_in_contact_Nm"] == pytest.approx(math.sqrt(np.mean(torque[depth > 0] ** 2)))
    assert m["first_contact_s"] == pytest.approx(2 * T) and m["on_wall_from_s"] == pytest.approx(9 * T)
    assert m["energy_J"] == pytest.approx(float(np.sum(torque * omega)) * T)
    off = contact_metrics(config, {**slave, "in_contact": np.zeros(len(depth))}, len(depth))
    assert off["contacts"] == 0 and off["rms_in_contact_Nm"] is None and off["on_wall_from_s"] is None


def run_files(tmp_path, engine, extra=()):
    from telemu import cli

    out = tmp_path / engine
    assert cli.main(["sim", "contact-asp-wall", "--engine", engine, "--duration", "4", "--out", str(out),
                     *extra]) == 0
    return out


def test_every_engine_writes_the_same_contact_run(tmp_path):
    """The wall is one function the arm calls (common/plant.py): the cores and the compiled
    kernel write the same bytes, and the arm presses on the wall and stays out of it."""
    cores, compiled = run_files(tmp_path, "cores"), run_files(tmp_path, "compiled")
    for name in ("slave.csv", "master.csv", "netem.csv", "summary.json"):
        assert (cores / name).read_bytes() == (compiled / name).read_bytes(), name
    summary = json.loads((cores / "summary.json").read_text())
    contact = summary["contact"]
    assert contact["contacts"] >= 1 and 0.005 < contact["max_penetration_rad"] < 0.05
    assert contact["peak_Nm"] <= 500 * contact["max_penetration_rad"] + 1.0 * 72  # K p + D * top speed
    header = (cores / "slave.csv").read_text().splitlines()[0].split(",")
    assert header[-3:] == ["contact_Nm", "penetration_rad", "in_contact"]
    free = json.loads((run_files(tmp_path / "free", "compiled", ["--set", "slave.wall.position_rad=5"])
                       / "summary.json").read_text())
    assert free["contact"]["contacts"] == 0 and free["contact"]["peak_Nm"] == 0.0
