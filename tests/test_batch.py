"""The batch engine for sweeps (telemu/batch.py): every scenario exactly as a single run."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from telemu import batch, compiled_driver, virtual_driver
from tests.conftest import preset
from tests.test_compiled import CASES, links


def single(config):
    """The single run's answer, as `telemu sim` gives it: the compiled engine where it runs the
    config, else the cores (that the two agree to the byte is tests/test_compiled.py's)."""
    if compiled_driver.supports(config) is None:
        run = compiled_driver.simulate(config)
        return run.summary(), run.columns("slave")["theta_act"]
    run = virtual_driver.simulate(config)
    return run.summary(), np.array([row.theta_act for row in run.slave_rows])


def same(result, config):
    summary, theta = single(config)
    assert json.dumps(result.summary, sort_keys=True) == json.dumps(summary, sort_keys=True)
    assert np.max(np.abs(result.theta_act - theta)) <= 1e-12
    assert np.array_equal(result.theta_act, theta)  # in fact to the bit


@pytest.mark.slow
def test_every_configuration_the_kernel_runs_comes_out_as_its_single_run():
    configs = [preset(name, "run.duration_s=3.0", *overrides) for name, overrides in CASES]
    done = batch.run_batch(configs, workers=2, trajectories=True)
    assert [r.index for r in done.results] == list(range(len(configs)))
    assert {r.engine for r in done.results} == {"compiled"} and done.note() == ""
    for result, config in zip(done.results, configs, strict=True):
        same(result, config)


def test_what_cannot_be_batched_falls_back_and_is_said():
    plugin = preset("paper-asp-noload", "run.duration_s=2.0", "master.configuration='plugin'",
                    "master.plugin='telemu.master.example_plugin:SmithPD'")
    configs = [plugin, preset("paper-asp-noload", "run.duration_s=2.0")]
    done = batch.run_batch(configs, workers=1, trajectories=True)
    assert done.results[0].engine == "cores" and "runs only on the cores" in done.results[0].why_cores
    assert "1 scenario(s) ran on the cores engine" in done.note()
    for result, config in zip(done.results, configs, strict=True):
        same(result, config)
    forced = batch.run_batch(configs[1:], workers=1, engine="cores")
    assert forced.results[0].engine == "cores" and forced.note() == ""  # asked for: nothing to say


@pytest.mark.slow
@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(["paper-asp-gravity", "paper-smo-noload", "baseline-sp", "tuned-asp-noload"]),
       m2s=links, s2m=links, seeds=st.lists(st.integers(0, 2**31), min_size=2, max_size=4, unique=True),
       k=st.sampled_from([200.0, 1000.0]), mode=st.sampled_from(["fixed", "threshold"]))
def test_a_random_sweep_is_its_single_runs(name, m2s, s2m, seeds, k, mode):
    base = ["run.duration_s=1.5", f"slave.mtc.k={k}", f"regulator.mode='{mode}'"]
    for direction, link in (("master_to_slave", m2s), ("slave_to_master", s2m)):
        base += [f"netem.{direction}.{key}={value}" for key, value in link.items()]
    configs = [preset(name, *base, f"run.seed={seed}") for seed in seeds]
    done = batch.run_batch(configs, workers=2, trajectories=True)
    for result, config in zip(done.results, configs, strict=True):
        same(result, config)
