"""Config loading: every preset loads, every bad value fails early with its key named."""

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from telemu.common.config_files import preset_names, read_table, to_toml
from telemu.common.schema import ConfigError, build
from telemu.config import Config, load_config

PRESETS = preset_names()


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_loads(name):
    config = load_config(name)
    assert config.description


def test_paper_presets_use_table_1_and_the_paper_gains_verbatim():
    for name in ("paper-asp-noload", "paper-smo-noload", "paper-asp-gravity", "paper-smo-gravity"):
        c = load_config(name)
        assert (c.plant.Kt, c.plant.J, c.plant.B, c.plant.i_max_A) == (2.0, 0.012, 0.207, 7.5)
        assert (c.master.pid.kp, c.master.pid.ki, c.master.pid.kd) == (0.92, 0.1, 2.0)
        assert (c.master.asp.kpm, c.master.asp.kdm) == (0.03, 0.12)
        assert (c.master.smo.c, c.master.smo.d) == (1e-4, 1e-3)
        assert c.slave.mtc.k == 200.0 and c.slave.mtc.law == "corrected"
        assert c.control_ticks == c.feedback_ticks == 400
        for link in (c.netem.master_to_slave, c.netem.slave_to_master):
            assert (link.delay.kind, link.delay.min_ms, link.delay.max_ms) == ("uniform", 100.0, 400.0)
            assert link.loss.p == 0.0
        assert c.master.reference.kind == "trapezoid"


def bad(table):
    with pytest.raises(ConfigError) as info:
        build(Config, table, "")
    return info.value


@pytest.mark.parametrize("table, key", [
    ({"runn": {}}, "runn"),
    ({"run": {"duration": 3}}, "run.duration"),
    ({"run": {"duration_s": -1.0}}, "run.duration_s"),
    ({"run": {"duration_s": "long"}}, "run.duration_s"),
    ({"run": {"seed": 1.5}}, "run.seed"),
    ({"plant": {"J": 0.0}}, "plant.J"),
    ({"master": {"configuration": "lqr"}}, "master.configuration"),
    ({"master": {"reference": {"kind": "spiral"}}}, "master.reference.kind"),
    ({"master": {"reference": {"kind": "sine", "frequency_hz": -1.0}}}, "master.reference.frequency_hz"),
    ({"master": {"reference": {"kind": "waypoints", "points": [[0, 0], [0, 1]]}}},
     "master.reference.points"),
    ({"master": {"reference": {"kind": "csv", "path": "/no/such/file.csv"}}}, "master.reference.path"),
    ({"slave": {"load": {"kind": "gravity", "amplitude": 10}}}, "slave.load.amplitude"),
    ({"slave": {"mtc": {"law": "eq57"}}}, "slave.mtc.law"),
    ({"slave": {"feedback": "both"}}, "slave.feedback"),
    ({"regulator": {"control_delay_ms": 400.5}}, "regulator.control_delay_ms"),
    ({"regulator": {"feedback_delay_ms": 2000.0}}, "regulator.feedback_delay_ms"),
    ({"netem": {"master_to_slave": {"delay": {"kind": "uniform", "min_ms": 300.0, "max_ms": 100.0}}}},
     "netem.master_to_slave.delay.max_ms"),
    ({"netem": {"slave_to_master": {"loss": {"kind": "bernoulli", "p": 1.5}}}},
     "netem.slave_to_master.loss.p"),
    ({"netem": {"slave_to_master": {"reorder": "sometimes"}}}, "netem.slave_to_master.reorder"),
    ({"run": {"tick_ms": float("nan")}}, "run.tick_ms"),
    ({"netem": {"master_to_slave": {"delay_correlation": 1.0}}}, "netem.master_to_slave.delay_correlation"),
    ({"netem": {"master_to_slave": {"duplicate": -0.1}}}, "netem.master_to_slave.duplicate"),
    ({"netem": {"master_to_slave": {"rate_kbps": -1.0}}}, "netem.master_to_slave.rate_kbps"),
    ({"netem": {"master_to_slave": {"queue_limit": 0}}}, "netem.master_to_slave.queue_limit"),
    ({"netem": {"master_to_slave": {"loss": {"kind": "gilbert_elliott", "p": 2.0}}}},
     "netem.master_to_slave.loss.p"),
    ({"netem": {"master_to_slave": {"delay": {"kind": "pareto", "shape": 0.0}}}},
     "netem.master_to_slave.delay.shape"),
    ({"netem": {"master_to_slave": {"delay": {"kind": "normal", "std_ms": -1.0}}}},
     "netem.master_to_slave.delay.std_ms"),
    ({"netem": {"master_to_slave": {"delay": {"kind": "trace", "path": "/no/such"}}}},
     "netem.master_to_slave.delay.path"),
    # Upper bounds the machine can honour (docs/security.md).
    ({"regulator": {"cells": 1_000_000_000}}, "regulator.cells"),
    ({"run": {"tick_ms": 0.05}}, "run.tick_ms"),
    ({"run": {"duration_s": 1e9}}, "run.duration_s"),
    ({"netem": {"master_to_slave": {"delay": {"kind": "constant", "delay_ms": 1e308}}}},
     "netem.master_to_slave.delay.delay_ms"),
    ({"netem": {"master_to_slave": {"delay": {"kind": "pareto", "shape": 0.001}}}},
     "netem.master_to_slave.delay.shape"),
    ({"netem": {"master_to_slave": {"rate_kbps": 1e-300}}}, "netem.master_to_slave.rate_kbps"),
    ({"netem": {"master_to_slave": {"queue_limit": 10**12}}}, "netem.master_to_slave.queue_limit"),
    ({"master": {"pid": {"kp": 1e300}}}, "master.pid.kp"),
    ({"slave": {"mtc": {"k": 1e300}}}, "slave.mtc.k"),
    ({"slave": {"load": {"kind": "gravity", "amplitude_Nm": 1e300}}}, "slave.load.amplitude_Nm"),
    ({"master": {"reference": {"kind": "sine", "amplitude_rad": 1e300}}},
     "master.reference.amplitude_rad"),
    ({"plant": {"J": 1e-9}}, "plant.J"),
    ({"plant": {"J": 1e-5}, "slave": {"rk4_substeps": 1}}, "slave.rk4_substeps"),
    ({"run": {"seed": 2**64}}, "run.seed"),
])
def test_a_bad_value_names_its_key(table, key):
    error = bad(table)
    assert error.key == key
    assert str(error).startswith(f"{key}: ")


def test_overrides_and_base_files(tmp_path: Path):
    c = load_config("paper-asp-noload", ["master.configuration='smo'", "run.duration_s=5"])
    assert c.master.configuration == "smo" and c.run.duration_s == 5.0
    child = tmp_path / "child.toml"
    child.write_text('base = "paper-smo-gravity"\n[slave.mismatch]\nJ = 2.0\n')
    c = load_config(child)
    assert c.master.configuration == "smo" and c.slave.mismatch.J == 2.0 and c.slave.mismatch.B == 0.7
    with pytest.raises(ConfigError) as info:
        load_config("paper-asp-noload", ["master.pid.kq=1"])
    assert info.value.key == "master.pid.kq"


def test_unknown_preset_lists_the_presets():
    with pytest.raises(ConfigError, match="paper-asp-noload"):
        load_config("no-such-preset")


def test_the_shared_base_is_not_a_preset():
    assert "paper-base" not in PRESETS
    with pytest.raises(ConfigError, match="is a base"):
        load_config("paper-base")


@pytest.mark.parametrize("text", ["a = " + "[" * 5000 + "]" * 5000,
                                  "a = " + "[" * 40 + "]" * 40,
                                  "[" + ".".join(["t"] * 40) + "]\nx = 1"])
def test_deep_nesting_is_one_config_error_not_a_recursion_error(tmp_path, text):
    path = tmp_path / "deep.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match="deep"):
        load_config(path)


def test_only_regular_files_of_a_sane_size_are_read(tmp_path):
    import os

    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config(fifo)
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (2 << 20))
    with pytest.raises(ConfigError, match="over"):
        load_config(big)


def test_a_base_chain_is_bounded(tmp_path):
    for i in range(20):
        (tmp_path / f"c{i}.toml").write_text(f'base = "c{i + 1}.toml"\n')
    (tmp_path / "c20.toml").write_text("")
    with pytest.raises(ConfigError, match="base files"):
        load_config(tmp_path / "c0.toml")
    (tmp_path / "loop.toml").write_text('base = "loop.toml"\n')
    with pytest.raises(ConfigError, match="includes itself"):
        load_config(tmp_path / "loop.toml")


def test_a_file_that_cannot_be_parsed_is_never_echoed(tmp_path):
    secret = tmp_path / "secret.csv"
    secret.write_text("t,theta\n0,0\nhunter2:x:0:0:hunter2:/home:/bin/bash\n")
    with pytest.raises(ConfigError) as info:
        load_config("paper-asp-noload", [f'master.reference={{kind="csv", path="{secret}"}}'])
    assert info.value.key == "master.reference.path" and "hunter2" not in str(info.value)

def test_resolved_config_round_trips_through_toml(tmp_path: Path):
    original = load_config("paper-smo-gravity", ['description="say \\"hi\\"\\nθ \\\\ end"'])
    assert "\n" in original.description and '"' in original.description
    path = tmp_path / "config.toml"
    path.write_text(to_toml(original.table()))
    assert load_config(path) == original
    assert "base" not in read_table(path)


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=300) | st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers(-2**70, 2**70) | st.text(max_size=10),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(
        st.sampled_from(["run", "plant", "master", "slave", "regulator", "netem", "kind", "p",
                         "duration_s", "tick_ms", "cells", "delay", "loss", "master_to_slave",
                         "reference", "points", "base", "load", "mtc", "k", "J"]) | st.text(max_size=5),
        children, max_size=4), max_leaves=25))
def test_the_loader_fuzzed_raises_nothing_but_a_config_error(tmp_path_factory, value):
    """Random TOML text, and random tables written as TOML: a Config, or one ConfigError."""
    path = tmp_path_factory.mktemp("fuzz") / "c.toml"
    if isinstance(value, str):
        path.write_text(value)
    else:
        try:
            path.write_text(to_toml(value if isinstance(value, dict) else {"v": value}))
        except (TypeError, ValueError):  # not representable as TOML (None, a bare list, ...)
            return
    try:
        load_config(path)
    except ConfigError:
        pass
