"""The compiled engine (telemu/compiled_kernel.py) against the cores it mirrors, bit for bit.

Every record, stat and file of a run directory must be identical whichever
engine made it: the kernel is an accelerator, and the cores are the truth.
"""

from __future__ import annotations

import filecmp
import json

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from telemu import compiled_driver, virtual_driver
from telemu.config import load_config
from telemu.master.schemes import SCHEMES
from telemu.rundir import simulate_into
from tests.conftest import preset

FILES = ("master.csv", "slave.csv", "netem.csv", "master_arrivals.csv", "slave_arrivals.csv",
         "summary.json", "config.toml")
CASES = [
    ("paper-asp-noload", ()), ("paper-smo-noload", ()), ("paper-asp-gravity", ()), ("paper-smo-gravity", ()),
    ("tuned-asp-gravity", ()), ("tuned-smo-noload", ()), ("baseline-sp", ()), ("baseline-pid", ()),
    ("example-harsh-network", ()),
    ("paper-asp-gravity", ("slave.feedback='actual'",)),
    ("paper-asp-noload", ("regulator.mode='threshold'",)),
    ("paper-smo-gravity", ("netem.master_to_slave.loss.p=0.9", "netem.slave_to_master.loss.p=0.5")),
    ("tuned-smo-noload", ("master.smo.initial_offset_rad=0.5", "slave.load={kind='sine', amplitude_Nm=2.0}")),
    ("paper-asp-gravity", ("slave.mtc.law='paper-eq57'",)),
    ("paper-asp-gravity", ("slave.mtc.law='off'", "slave.rk4_substeps=1")),
    ("paper-asp-noload", ("slave.load={kind='table', points=[[0, 0], [1, 2], [3, -1]]}",)),
    ("paper-asp-noload", ("slave.load={kind='step', time_s=1.5, torque_Nm=3.0}",)),
    ("paper-asp-noload", ("netem.master_to_slave.delay={kind='normal', mean_ms=250.0, std_ms=60.0}",
                          "netem.slave_to_master.delay={kind='pareto', scale_ms=50.0, shape=1.5}")),
    ("paper-asp-noload", ("master.reference={kind='chirp'}", "netem.master_to_slave.delay_correlation=0.7")),
    ("paper-smo-noload", ("netem.slave_to_master.duplicate=0.3", "netem.slave_to_master.corrupt=0.2",
                          "netem.slave_to_master.rate_kbps=4600.0", "netem.slave_to_master.queue_limit=20")),
    ("baseline-pid", ("plant.max_angle_rad=5.0",)),  # invalid states, the model put back
    ("baseline-pid", ("plant.max_angle_rad=5.0", "slave.feedback='actual'")),  # implausible feedback
]


@pytest.mark.slow
@pytest.mark.parametrize("name, overrides", CASES)
def test_the_compiled_run_directory_is_the_cores_byte_for_byte(tmp_path, name, overrides):
    config = preset(name, "run.duration_s=6.0", *overrides)
    assert compiled_driver.supports(config) is None
    for engine in ("cores", "compiled"):
        (tmp_path / engine).mkdir()
        simulate_into(tmp_path / engine, config, engine=engine)
    for f in FILES:
        assert filecmp.cmp(tmp_path / "cores" / f, tmp_path / "compiled" / f, shallow=False), f


DRIFTING = ("regulator.mode='adaptive'", "regulator.control_delay_ms=200.0", "regulator.feedback_delay_ms=200.0",
            "regulator.adaptive={margin_ms=100.0, lower_after_ms=1500.0, window_ms=1500.0}",
            *(f"netem.{d}.{key}" for d in ("master_to_slave", "slave_to_master")
              for key in ("delay={kind='uniform', min_ms=80.0, max_ms=140.0}",
                          "delay_drift=[[1.5, 0.0], [3.0, 250.0], [5.0, 250.0], [6.0, 0.0]]")),
            "netem.master_to_slave.corrupt=0.05", "netem.slave_to_master.corrupt=0.05",
            "netem.slave_to_master.duplicate=0.1")
"""The adaptive regulator raising L as the delay drifts up by 250 ms and lowering it once it is
back, with corrupted and duplicated datagrams carrying schedule blocks."""


@pytest.mark.slow
@pytest.mark.parametrize("name", ["tuned-asp-noload", "baseline-pid"])
def test_the_adaptive_regulator_runs_the_same_on_both_engines_through_its_switches(tmp_path, name):
    """Predicting schemes (their model delay on the slave's schedule) and the others: every file
    and every stat the cores'; the switches raised and lowered L on both sides."""
    config = preset(name, "run.duration_s=9.0", *DRIFTING)
    assert compiled_driver.supports(config) is None
    cores, compiled = virtual_driver.simulate(config), compiled_driver.simulate(config)
    assert compiled.endpoint_stats == {"master": cores.master.stats(), "slave": cores.slave.stats()}
    master = compiled.endpoint_stats["master"]
    delays = [s["delay"] for s in master["switches"]]
    assert max(delays) > 200 and delays[-1] < max(delays), delays  # raised, then lowered
    assert compiled.endpoint_stats["slave"]["switch_count"] > 1 and master["decided_switches"]
    assert compiled.endpoint_stats["slave"]["rejected"].get("bad_crc", 0) > 0  # corrupted blocks refused
    for engine in ("cores", "compiled"):
        (tmp_path / engine).mkdir()
        simulate_into(tmp_path / engine, config, engine=engine)
    for f in FILES:
        assert filecmp.cmp(tmp_path / "cores" / f, tmp_path / "compiled" / f, shallow=False), f


def test_the_records_and_stats_are_the_cores(tmp_path):
    config = preset("example-harsh-network", "run.duration_s=4.0")
    cores, compiled = virtual_driver.simulate(config), compiled_driver.simulate(config)
    assert compiled.master_rows == cores.master_rows and compiled.slave_rows == cores.slave_rows
    assert compiled.fates == cores.fates and compiled.arrivals == cores.arrivals
    assert compiled.endpoint_stats == {"master": cores.master.stats(), "slave": cores.slave.stats()}
    assert compiled.link_stats == cores.netem.stats()


def test_what_the_kernel_cannot_run_is_said():
    config = preset("paper-asp-noload", "master.configuration='plugin'",
                    "master.plugin='telemu.master.example_plugin:SmithPD'")
    assert "runs only on the cores" in compiled_driver.supports(config)


links = st.fixed_dictionaries({
    "delay": st.sampled_from(["{kind='uniform', min_ms=10.0, max_ms=300.0}", "{kind='constant', delay_ms=120.0}",
                              "{kind='normal', mean_ms=150.0, std_ms=80.0}",
                              "{kind='pareto', scale_ms=20.0, shape=1.2}"]),
    "loss": st.sampled_from(["{kind='bernoulli', p=0.0}", "{kind='bernoulli', p=0.4}",
                             "{kind='gilbert_elliott', p=0.05, r=0.2, h=0.1, k=0.95}"]),
    "duplicate": st.sampled_from([0.0, 0.1]), "corrupt": st.sampled_from([0.0, 0.05]),
    "reorder": st.sampled_from(["'allow'", "'fifo'"]), "rate_kbps": st.sampled_from([0.0, 3000.0]),
    "delay_correlation": st.sampled_from([0.0, 0.5]),
})


@pytest.mark.slow
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(["paper-asp-gravity", "paper-smo-noload", "baseline-sp", "tuned-asp-noload"]),
       m2s=links, s2m=links, seed=st.integers(0, 2**31), k=st.sampled_from([200.0, 1000.0]),
       mode=st.sampled_from(["fixed", "threshold", "adaptive"]), delay=st.sampled_from([200.0, 400.0]))
def test_random_configs_run_identically_on_both_engines(name, m2s, s2m, seed, k, mode, delay):
    assume(mode != "adaptive" or SCHEMES[load_config(name).master.configuration].adaptive)
    overrides = [f"run.seed={seed}", "run.duration_s=2.0", f"slave.mtc.k={k}", f"regulator.mode='{mode}'",
                 f"regulator.control_delay_ms={delay}"]
    for direction, link in (("master_to_slave", m2s), ("slave_to_master", s2m)):
        overrides += [f"netem.{direction}.{key}={value}" for key, value in link.items()]
    config = preset(name, *overrides)
    cores, compiled = virtual_driver.simulate(config), compiled_driver.simulate(config)
    assert compiled.slave_rows == cores.slave_rows and compiled.master_rows == cores.master_rows
    assert compiled.fates == cores.fates and compiled.arrivals == cores.arrivals
    assert json.dumps(compiled.summary(), sort_keys=True) == json.dumps(cores.summary(), sort_keys=True)


def test_a_compile_is_announced_once_and_a_cache_load_not_at_all():
    import numba

    heard = []

    @numba.njit
    def twice(x):
        return 2 * x

    @numba.njit
    def thrice(x):
        return 3 * x

    with compiled_driver.compile_notice(heard.append):
        assert twice(2) == 4 and thrice(2) == 6  # two compiles, one notice
        assert twice(3) == 6  # already compiled: nothing
    assert heard == [compiled_driver.COMPILING]
    config = preset("paper-asp-noload", "run.duration_s=0.5")
    compiled_driver.simulate(config)  # compiled or loaded by now
    heard.clear()
    with compiled_driver.compile_notice(heard.append):
        compiled_driver.simulate(config)
    assert heard == []
