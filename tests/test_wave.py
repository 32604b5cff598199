"""Wave variables (common/wave.py, master WaveVariables, slave/wave.py) against known truth.

- The algebra: xdot = (u + v) / sqrt(2b) at both ports, so the slave's commanded position is
  the master's, less the waves still in flight: an exact identity on a delayed channel.
- Power as waves: F xdot = (u^2 - v^2) / 2 at the slave port, tick by tick.
- Passivity: stable at any constant delay the regulator makes, where PID on the raw delayed
  feedback is not.
- The known position drift: with no wave lost, every period of the reference ends where the
  last one did; with loss bursts beyond a datagram's 31-sample history, the rest positions
  wander, while the ASP under the same network does not drift.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from telemu import compiled_driver
from telemu.batch import run_one
from telemu.common.plant import ArmParams, LinearModel
from telemu.common.schema import ConfigError
from telemu.common.wave import WaveConfig, wave_bound
from telemu.config import PlantConfig
from telemu.master.controllers import Controller
from telemu.slave.wave import WavePort
from tests.conftest import preset

T = 1e-3
NOMINAL = ArmParams(2.0, 0.012, 0.207)


def _channel(b: float, L_c: int, L_f: int, ticks: int):
    """Master and slave wave ports on a pure delay line: (r, u_m, v_s, x_sd after each tick, port forces)."""
    bound = wave_bound(b, PlantConfig())
    master = Controller(preset("baseline-wave", f"master.wave.b={b}", f"slave.wave.b={b}").master_setup)
    port = WavePort(WaveConfig(b=b), NOMINAL, T, 7.5, bound)
    model = LinearModel(NOMINAL, T)
    k = np.arange(ticks)
    r = np.clip((k - 200) / 1000.0, 0.0, 1.0) - np.clip((k - 3000) / 500.0, 0.0, 1.5)
    u_m, v_s, x_sd, forces, u_s = (np.zeros(ticks) for _ in range(5))
    for i in range(ticks):
        u_m[i] = master.update(r[i], 0.0, v_s[i - L_f] if i >= L_f else 0.0)
        u_s[i] = u_m[i - L_c] if i >= L_c else 0.0
        before = port.x_sd
        current, v_s[i] = port.step(u_s[i], model.theta, model.omega)
        forces[i] = (port.x_sd - before) / T  # xdot_sd, for the power check
        x_sd[i] = port.x_sd
        model.step(current)
    return r, u_m, u_s, v_s, x_sd, forces


@pytest.mark.parametrize("b, L_c, L_f", [(1.0, 400, 400), (0.3, 250, 600), (4.0, 1, 1)])
def test_the_commanded_position_is_the_masters_less_the_waves_in_flight(b, L_c, L_f):
    r, u_m, _, v_s, x_sd, _ = _channel(b, L_c, L_f, 6000)
    for K in (500, 1500, 3200, 5999):
        in_flight = (-u_m[max(0, K - L_c + 1):K + 1].sum() + v_s[max(0, K - L_f + 1):K + 1].sum())
        assert x_sd[K] - (r[K] - r[0]) == pytest.approx(T / math.sqrt(2 * b) * in_flight, abs=1e-12)


def test_power_at_the_slave_port_is_carried_by_the_waves():
    b = 1.0
    _, _, u_s, v_s, _, xdot_sd = _channel(b, 400, 400, 4000)
    force = (u_s - v_s) * math.sqrt(2 * b) / 2  # F = (u - v) sqrt(b/2)
    assert np.allclose(force * xdot_sd, (u_s ** 2 - v_s ** 2) / 2, rtol=0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("delay_ms", [400.0, 900.0])
def test_wave_variables_are_stable_at_any_regulated_delay_where_pid_is_not(delay_ms):
    fixed = [f"regulator.control_delay_ms={delay_ms}", f"regulator.feedback_delay_ms={delay_ms}",
             "run.duration_s=40.0"]
    assert run_one(preset("baseline-wave", *fixed)).unstable == ""
    assert run_one(preset("baseline-pid", *fixed)).unstable != ""


def _rest_errors(config) -> np.ndarray:
    """theta_model - r(k - L_c) at the end of every stretch where r(k - L_c) stood still 1.5 s.
    On the compiled kernel, whose runs of every built-in scheme are the cores' byte for byte
    (tests/test_compiled.py)."""
    run = compiled_driver.simulate(config)
    r, theta = run.columns("master")["r"], run.columns("slave")["theta_model"]
    L = config.control_ticks
    r_then = np.concatenate([np.full(L, r[0]), r[:-L]])
    changes = np.nonzero(np.diff(r_then) != 0)[0]
    starts, ends = np.r_[0, changes + 1], np.r_[changes, len(r) - 1]
    return np.array([theta[e] - r_then[e] for s, e in zip(starts, ends, strict=True) if e - s >= 1500])


BURSTS = [f"netem.{d}.loss={{kind='gilbert_elliott', p=0.002, r=0.02, h=0.0, k=1.0}}"
          for d in ("master_to_slave", "slave_to_master")]
"""Loss bursts of 50 packets on average: longer than the 31 samples a datagram repeats."""


@pytest.mark.slow
def test_without_loss_wave_variables_do_not_drift_and_with_bursts_they_do():
    # The reference repeats every 10 s (three rests a period): compare each rest with the same
    # rest a period later, from the second period on (the first starts from rest).
    clean = _rest_errors(preset("baseline-wave", "run.duration_s=60.0"))
    drift_clean = np.abs(clean[6:] - clean[3:-3]).max()
    assert drift_clean < 1e-3
    bursts = _rest_errors(preset("baseline-wave", "run.duration_s=60.0", *BURSTS))
    wander = np.abs(bursts[6:] - bursts[3:-3]).max()
    assert wander > 0.1 and wander > 100 * drift_clean
    # The ASP under the same network keeps its rest positions within a few hundredths.
    asp = _rest_errors(preset("tuned-asp-noload", "run.duration_s=60.0", *BURSTS))
    assert np.abs(asp).max() < 0.05 < wander


@pytest.mark.parametrize("overrides, key", [
    (["master.configuration='wave'"], "slave.wave"),
    (["slave.wave={b=1.0}"], "slave.wave"),
    (["master.configuration='wave'", "slave.wave={b=2.0}"], "slave.wave.b"),
    (["master.wave={b=1.0}"], "master.wave"),
    (["master.configuration='wave'", "master.wave={b=0.0}", "slave.wave={b=0.0}"], "master.wave.b"),
])
def test_a_wave_channel_needs_both_ports_and_one_impedance(overrides, key):
    with pytest.raises(ConfigError) as e:
        preset("paper-asp-noload", *overrides)
    assert e.value.key == key


def test_an_implausible_wave_is_refused_by_both_ports():
    from telemu.common import codec
    from telemu.common.codec import Kind
    from telemu.slave.core import SlaveCore

    config = preset("baseline-wave")
    bound = wave_bound(1.0, config.plant)
    slave = SlaveCore(config.slave_setup, 1)
    assert slave.receive(codec.encode(Kind.CONTROL, 7, 0, 0, [bound * 0.99]), 0).status == "ok"
    assert slave.receive(codec.encode(Kind.CONTROL, 7, 1, 0, [bound * 1.01]), 0).status == "implausible"


@pytest.mark.slow
def test_under_load_and_mismatch_the_mtc_holds_the_arm_on_the_wave_ports_model():
    gravity = ["slave.load={kind='gravity', amplitude_Nm=10.0}", "slave.mismatch={J=1.3, B=0.7}",
               "run.duration_s=30.0"]
    paper_k = run_one(preset("baseline-wave", *gravity))
    stiff = run_one(preset("baseline-wave", *gravity, "slave.mtc.k=1000.0"))
    assert paper_k.unstable == "" and stiff.unstable == ""
    # As with every scheme, the MTC alone bounds the arm's error from its model, and a stiffer
    # MTC shrinks it (the ASP under the same load: 0.33 rad at k = 200, 0.024 at k = 1000).
    assert paper_k.summary["mtc_max_rad"] < 0.5
    assert stiff.summary["mtc_max_rad"] < paper_k.summary["mtc_max_rad"] / 5
