"""Controller plugins: the user's own controller, held to the built-ins' contract."""

import math

import numpy as np
import pytest

from telemu.common.schema import ConfigError
from telemu.master.ideal import ideal_trajectory
from telemu.virtual_driver import simulate
from tests.conftest import preset

EXAMPLE = ["master.configuration='plugin'", "master.plugin='telemu.master.example_plugin:SmithPD'",
           "master.plugin_args={kp = 8.0, kd = 0.6}"]


def test_the_example_plugin_runs_and_tracks_its_own_ideal_loop_exactly():
    config = preset("paper-asp-noload", "run.duration_s=10.0", *EXAMPLE)
    result = simulate(config)
    r = np.array([row.r for row in result.master_rows])
    theta = np.array([row.theta_act for row in result.slave_rows])
    L = config.control_ticks
    ideal = ideal_trajectory(config.master_setup, r)
    assert np.ptp(ideal) > 1.0
    # A Smith predictor over the regulated delay: the delay-free loop, delayed (P1).
    assert np.max(np.abs(theta[L:] - ideal[:-L])) < 1e-6


class NaNAfterAWhile:
    def __init__(self, config):
        self.k = 0

    def update(self, r, theta_fb, omega_fb):
        self.k += 1
        return math.nan if self.k > 100 else 50.0


def test_a_plugin_cannot_put_nan_or_too_much_current_on_the_wire():
    config = preset("paper-asp-noload", "run.duration_s=1.0", "master.configuration='plugin'",
                    "master.plugin='tests.test_plugins:NaNAfterAWhile'")
    result = simulate(config)
    u = [row.u for row in result.master_rows]
    assert u[:100] == [7.5] * 100 and set(u[100:]) == {0.0}
    assert result.master.stats()["nonfinite_u"] == len(u) - 100
    assert result.slave.inbox.rejected() == {}  # every datagram was valid


@pytest.mark.parametrize("spec", ["nope:X", "telemu.master.example_plugin:Nope", "no-colon", ":X"])
def test_a_bad_plugin_name_is_a_config_error_naming_the_key(spec):
    with pytest.raises(ConfigError) as info:
        preset("paper-asp-noload", "master.configuration='plugin'", f"master.plugin='{spec}'")
    assert info.value.key == "master.plugin"


def test_the_old_spelling_of_a_plugin_says_the_new_one():
    with pytest.raises(ConfigError) as info:
        preset("paper-asp-noload", "master.configuration='plugin'", "master.plugin='master.example_plugin:SmithPD'")
    assert info.value.key == "master.plugin"
    assert "write telemu.master.example_plugin:SmithPD" in info.value.message


class NoUpdate:
    def __init__(self, config):
        pass


def test_a_plugin_without_update_is_refused_before_anything_runs():
    with pytest.raises(ConfigError, match="update") as info:
        preset("paper-asp-noload", "master.configuration='plugin'",
               "master.plugin='tests.test_plugins:NoUpdate'")
    assert info.value.key == "master.plugin"


class FailsToBuild:
    def __init__(self, setup):
        raise RuntimeError("the plugin's own bug")


def test_a_plugin_that_fails_to_build_is_a_config_error_naming_the_key():
    with pytest.raises(ConfigError, match="the plugin's own bug") as info:
        preset("paper-asp-noload", "master.configuration='plugin'",
               "master.plugin='tests.test_plugins:FailsToBuild'")
    assert info.value.key == "master.plugin"
