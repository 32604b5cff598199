"""Config loading: every preset loads, every bad value fails early with its key named."""

from pathlib import Path

import pytest

from common.config import CONFIG_DIR, Config, as_table, load_config, read_table, to_toml
from common.schema import ConfigError, build

PRESETS = sorted(p.stem for p in CONFIG_DIR.glob("*.toml") if p.stem != "paper-base")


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
])
def test_a_bad_value_names_its_key(table, key):
    error = bad(table)
    assert error.key == key
    assert str(error).startswith(f"config error: {key}: ")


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


def test_resolved_config_round_trips_through_toml(tmp_path: Path):
    original = load_config("paper-smo-gravity", ['description="say \\"hi\\"\\nθ \\\\ end"'])
    assert "\n" in original.description and '"' in original.description
    path = tmp_path / "config.toml"
    path.write_text(to_toml(as_table(original)))
    assert load_config(path) == original
    assert "base" not in read_table(path)
