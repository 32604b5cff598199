"""The paper's properties P1-P4 in virtual time, and determinism and replay."""

import filecmp

import numpy as np
import pytest

from telemu import compiled_driver, virtual_driver
from telemu.master.ideal import ideal_trajectory
from telemu.replay import replay_run
from telemu.rundir import simulate_into
from tests.conftest import preset


def simulate(config):
    """As `telemu sim` runs it: on the compiled kernel where it can, whose runs are the cores' byte
    for byte (tests/test_compiled.py), else on the cores. A test that looks inside the cores'
    objects calls `virtual_driver.simulate`."""
    if compiled_driver.supports(config) is None:
        return compiled_driver.simulate(config)
    return virtual_driver.simulate(config)


def trajectories(result):
    return result.columns("master"), result.columns("slave")


def summarize(result):
    return result.summary()


@pytest.mark.slow
@pytest.mark.parametrize("configuration", ["asp", "smo", "sp"])
def test_p1_perfect_tracking_of_the_delayed_ideal_loop(configuration):
    config = preset("paper-asp-noload", "run.duration_s=20.0",
                    f"master.configuration='{configuration}'")
    result = simulate(config)
    m, s = trajectories(result)
    L = config.control_ticks
    ideal = ideal_trajectory(config.master_setup, m["r"])
    assert np.ptp(ideal) > 1.5  # the reference really moves the arm both ways
    error = s["theta_act"][L:] - ideal[:-L]
    assert np.max(np.abs(error)) < 1e-6
    # The slave model is the ideal loop delayed, to rounding; the arm only adds RK4 error.
    assert np.max(np.abs(s["theta_model"][L:] - ideal[:-L])) < 1e-12
    assert np.all(s["theta_act"][:L] == 0.0)
    directions = summarize(result)["directions"]
    assert all(d["underruns"] == 0 and d["lost"] == 0 for d in directions.values())
    assert directions["master_to_slave"]["reordered"] > 1000  # the network did scramble them


@pytest.mark.slow
def test_p2_mtc_keeps_the_mismatched_arm_on_its_model_under_gravity():
    for name in ("paper-asp-gravity", "paper-smo-gravity"):
        config = preset(name, "run.duration_s=20.0")
        assert (config.slave.mismatch.J, config.slave.mismatch.B) == (1.3, 0.7)
        summary = summarize(simulate(config))
        # Bounded, and reported: the paper's k_mtc = 200 leaves a few tenths of a rad
        # while gravity changes fast (docs/results.md).
        assert 1e-3 < summary["mtc_max_rad"] < 0.5
        assert summary["mtc_rms_rad"] < 0.25


@pytest.mark.slow
def test_p2_mtc_error_shrinks_with_a_stiffer_k_and_stays_bounded():
    base = preset("paper-asp-gravity", "run.duration_s=20.0")
    stiff = preset("paper-asp-gravity", "run.duration_s=20.0", "slave.mtc.k=1000.0")
    e_base = summarize(simulate(base))["mtc_max_rad"]
    e_stiff = summarize(simulate(stiff))["mtc_max_rad"]
    assert e_stiff < e_base / 5


def test_p2_the_literal_eq57_is_unstable_in_the_loop():
    config = preset("paper-asp-gravity", "run.duration_s=5.0", "slave.mtc.law='paper-eq57'")
    _m, s = trajectories(simulate(config))
    e = np.abs(s["theta_act"] - s["theta_model"])
    assert e[-1] > 10.0 and e[-1] > 100 * e[1000]


def _smo_offset(c):
    """Transparency error of an SMO run whose observer starts 0.5 rad off, and the
    observer's own final error against the feedback it observes."""
    config = preset("paper-smo-noload", "run.duration_s=20.0", "master.smo.initial_offset_rad=0.5",
                    f"master.smo.c={c}")
    result = virtual_driver.simulate(config)
    m, s = trajectories(result)
    L = config.control_ticks
    ideal = ideal_trajectory(config.master_setup, m["r"])
    observer = result.master.controller.observer
    observer_error = abs(m["y_fb"][-1] - observer.theta)
    return s["theta_act"][L:] - ideal[:-L], observer_error


@pytest.mark.slow
def test_p3_smo_with_the_paper_c_does_not_correct_a_half_radian_offset():
    error, observer_error = _smo_offset(1e-4)
    # c = 1e-4 1/s is a time constant of 10^4 s: the offset is still there at 20 s.
    assert observer_error > 0.49
    assert abs(error[-1]) > 0.45


@pytest.mark.slow
def test_p3_smo_with_a_tuned_c_converges():
    error, observer_error = _smo_offset(5.0)
    assert observer_error < 1e-4 * 0.5
    assert np.max(np.abs(error[:1000])) > 0.2  # it did start off
    # The loop then recovers at the pace of the paper's PID (slow poles near -0.2 1/s).
    assert abs(error[-1]) < 0.05 * 0.5


@pytest.mark.slow
def test_p4_pid_on_delayed_feedback_is_clearly_worse():
    asp = summarize(simulate(preset("paper-asp-noload", "run.duration_s=20.0")))
    pid = summarize(simulate(preset("baseline-pid", "run.duration_s=20.0")))
    assert pid["transparency_rms_rad"] > 1.0
    assert pid["transparency_rms_rad"] > 1e6 * asp["transparency_rms_rad"]
    assert pid["tracking_rms_rad"] > 10 * asp["tracking_rms_rad"]


def test_actual_state_feedback_is_available_to_every_configuration():
    for configuration in ("asp", "smo", "sp", "pid"):
        config = preset("paper-asp-gravity", "run.duration_s=3.0", "slave.feedback='actual'",
                        f"master.configuration='{configuration}'")
        result = simulate(config)
        m, s = trajectories(result)
        L = config.feedback_ticks
        # The master played the arm's own angle, L_f ticks old.
        assert np.array_equal(m["y_fb"][L:], s["theta_act"][:-L])


def test_same_seed_same_run_to_the_last_bit(tmp_path):
    config = preset("paper-smo-gravity", "run.duration_s=5.0", "netem.master_to_slave.loss.p=0.2")
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
        simulate_into(tmp_path / name, config)
    for name in ("master.csv", "slave.csv", "netem.csv", "master_arrivals.csv",
                 "slave_arrivals.csv", "summary.json",
                 "config.toml"):
        assert filecmp.cmp(tmp_path / "a" / name, tmp_path / "b" / name, shallow=False), name


def test_other_seeds_other_fates_same_trajectory_under_p1():
    runs = [virtual_driver.simulate(preset("paper-asp-noload", "run.duration_s=5.0", f"run.seed={seed}"))
            for seed in (1, 2)]
    assert runs[0].fates != runs[1].fates
    theta = [np.array([r.theta_act for r in run.slave_rows]) for run in runs]
    assert np.array_equal(theta[0], theta[1])


@pytest.mark.realtime
def test_replaying_a_recorded_run_reproduces_it(tmp_path):
    from telemu.config import load_config

    config = preset("paper-asp-gravity", "run.duration_s=5.0", "netem.master_to_slave.loss.p=0.3",
                    "netem.slave_to_master.loss.p=0.85")
    (tmp_path / "run").mkdir()
    simulate_into(tmp_path / "run", config)
    replayed = replay_run(tmp_path / "run", load_config(tmp_path / "run" / "config.toml"))
    assert replayed.gap_rad == 0.0 and replayed.mismatch_count == 0
    # Heavy loss did cause underruns, and the replay saw the same ones.
    assert replayed.run.master.regulator.stats.underruns > 0


def _window_rms(config):
    result = simulate(config)  # the cores' run byte for byte (tests/test_compiled.py), faster
    m, s = trajectories(result)
    L = config.control_ticks
    e = s["theta_act"][L:] - ideal_trajectory(config.master_setup, m["r"])[:-L]
    windows = [e[i:i + 10_000] for i in range(0, len(e) - 9_999, 10_000)]
    return [float(np.sqrt(np.mean(w * w))) for w in windows], summarize(result)


@pytest.mark.slow
def test_paper_asp_m_gains_grow_once_underruns_excite_the_disturbance_loop():
    lossy = ["run.duration_s=60.0", "netem.master_to_slave.loss.p=0.9"]
    paper, summary = _window_rms(preset("paper-asp-noload", *lossy))
    assert summary["directions"]["master_to_slave"]["underruns"] > 1000
    tuned, _ = _window_rms(preset("tuned-asp-noload", *lossy))
    # |M P e^{-s L_rt}| = 1.14 at -180 degrees: the error grows window after window.
    assert paper[-1] > 3 * paper[0]
    assert max(tuned) < 0.05 and max(tuned) < paper[-1] / 20


@pytest.mark.slow
def test_p1_survives_duplication_corruption_and_bursty_loss():
    impair = [f"netem.{d}.{k}" for d in ("master_to_slave", "slave_to_master")
              for k in ("duplicate=0.2", "corrupt=0.1",
                        "loss={kind='gilbert_elliott', p=0.02, r=0.25}")]
    config = preset("paper-asp-noload", "run.duration_s=10.0", *impair)
    result = simulate(config)
    m, s = trajectories(result)
    L = config.control_ticks
    ideal = ideal_trajectory(config.master_setup, m["r"])
    assert np.max(np.abs(s["theta_act"][L:] - ideal[:-L])) < 1e-6
    d = summarize(result)["directions"]["master_to_slave"]
    assert d["underruns"] == 0 and d["lost"] > 500 and d["rescued"] > 500
    # Every flipped bit is caught (by the CRC, or as a bad header field); the few corrupted
    # packets still in flight at the end were never decoded.
    assert d["corrupted"] > 500 and 0.9 * d["corrupted"] < sum(d["rejected"].values()) <= d["corrupted"]
    assert d["duplicates"] > 1000
