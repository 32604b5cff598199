"""The communication disturbance observer (`cdob`, master/controllers.py): its filter's closed
form, its two limits, the design's stability boundary against virtual time, and its place in
`telemu compare` beside the paper's schemes."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from telemu import batch, design
from telemu.master.controllers import Controller
from telemu.virtual_driver import simulate
from tests.conftest import preset
from tests.harness import telemu_here

T = 0.001
PAPER_PID = ("master.pid.kp=0.92", "master.pid.ki=0.1", "master.pid.kd=2.0", "plant.i_max_A=7.5")


def observer(g: float) -> Controller:
    return Controller(preset("baseline-cdob", *PAPER_PID, f"master.cdob.g={g}").master_setup)


def test_the_estimate_follows_the_filters_exact_step_response():
    cdob = observer(50.0)
    cdob.model.theta = 1.0  # the model one radian ahead of the feedback, held: y - theta_fb = 1
    a = math.exp(-50.0 * T)
    for k in range(200):
        cdob.model.theta, cdob.model.omega = 1.0, 0.0
        cdob.update(0.0, 0.0, 0.0)
        assert cdob.d_hat == pytest.approx(1 - a ** (k + 1), abs=1e-15)


def test_a_slow_filter_is_a_pid_on_the_feedback_and_a_fast_one_is_the_model():
    rng = np.random.default_rng(3)
    slow, pid = observer(1e-9), Controller(preset("baseline-pid", *PAPER_PID).master_setup)
    for r, fb in rng.uniform(-1, 1, (500, 2)):
        assert slow.update(r, fb, 0.0) == pytest.approx(pid.update(r, fb, 0.0), abs=1e-6)  # kD/T amplifies
    fast = observer(1e9)
    for r, fb in rng.uniform(-1, 1, (50, 2)):
        y = fast.model.theta
        fast.update(r, fb, 0.0)
        assert fast.theta_hat == pytest.approx(y, abs=1e-15)  # theta_fb never reaches the PID


@pytest.mark.slow
def test_with_a_fast_filter_the_loop_is_the_delayed_ideal_under_p1():
    summary = simulate(preset("baseline-cdob", "run.duration_s=6", "master.cdob.g=1e9")).summary()
    assert summary["transparency_max_rad"] < 1e-12
    lagging = simulate(preset("baseline-cdob", "run.duration_s=6")).summary()
    assert 1e-5 < lagging["transparency_max_rad"] < 1e-2  # g = 1000: close, not exact


@pytest.mark.slow
def test_the_designs_boundary_for_g_agrees_with_virtual_time():
    gs = (1e9, 1000.0, 100.0, 20.0)
    # 10 s is long enough: the unstable ones are held at the current limit within a few seconds.
    configs = [preset("baseline-cdob", f"master.cdob.g={g}", "run.duration_s=10") for g in gs]
    predicted = [next(m for m in design.loops(c) if m.name == "cdob").stable for c in configs]
    assert predicted == [True, True, False, False]
    ran = batch.run_batch(configs, workers=2)
    assert [r.unstable == "" for r in ran.results] == predicted
    assert all("current limit" in r.unstable for r in ran.results[2:])


@pytest.mark.slow
def test_cdob_stands_in_compare_beside_the_papers_schemes(tmp_path):
    out = tmp_path / "cmp"
    names = ["paper-asp-noload", "paper-smo-noload", "baseline-sp", "baseline-pid", "baseline-cdob"]
    done = telemu_here("compare", *names, "--duration", "3", "--vary", "netem.master_to_slave.loss.p=0,0.5",
                       "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "| netem.master_to_slave.loss.p | " + " | ".join(names) + " |" in (out / "results.md").read_text()
    with open(out / "results.csv", newline="") as f:
        engines = {r["config"]: r["engine"] for r in csv.DictReader(f)}
    assert set(engines.values()) == {"compiled"}  # every built-in scheme runs on the compiled kernel
