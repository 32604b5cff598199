"""The whole-run config: every room's slice, assembled and validated together.

It sits above the cores: `master`, `slave` and `netem` each define their own
slice and setup, and take nothing else. A run's config is checked as a
whole before anything starts, so a bad value in any room stops `telemu run`
or `telemu sim` with one line naming its key. The processes then read the
same file, each building only its own setup.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

from telemu.common.config import LoopTiming, PlantConfig, RegulatorConfig, RunConfig, loop_timing
from telemu.common.config_files import load_table
from telemu.common.schema import build, require, to_table
from telemu.master.config import MasterConfig, MasterSetup, master_setup
from telemu.netem.config import NetemConfig, NetemSetup, netem_setup
from telemu.operator_device import OperatorDevice
from telemu.slave.config import SlaveConfig, SlaveSetup, slave_setup


@dataclass(frozen=True)
class Config:
    description: str = ""
    run: RunConfig = RunConfig()
    plant: PlantConfig = PlantConfig()
    master: MasterConfig = MasterConfig()
    slave: SlaveConfig = SlaveConfig()
    regulator: RegulatorConfig = RegulatorConfig()
    netem: NetemConfig = NetemConfig()
    operator: OperatorDevice | None = None
    """The operator's input device for `telemu run` (telemu/operator_device.py); none: the keyboard only."""

    def check(self) -> None:
        require(len(self.description) <= 1000, "description", "at most 1000 characters")
        # Each process's setup is built once here, so whatever would stop one of them stops
        # the run before it starts.
        self.master_setup, self.slave_setup, self.netem_setup  # noqa: B018
        waves = self.master.configuration == "wave"
        require(waves == (self.slave.wave is not None), "slave.wave",
                "must be set exactly when master.configuration = 'wave' (the slave must be a wave port)")
        require(self.slave.wave is None or self.slave.wave.b == self.master.wave_gains.b, "slave.wave.b",
                "must equal master.wave.b: both ends of the channel use one wave impedance")
        require(self.master.model_delay_ms is None or self.regulator.mode != "adaptive", "master.model_delay_ms",
                "cannot go with regulator.mode = 'adaptive', whose switches set the model's delay")

    @cached_property
    def timing(self) -> LoopTiming:
        return loop_timing(self.run, self.regulator)

    @cached_property
    def master_setup(self) -> MasterSetup:
        return master_setup(self.run, self.plant, self.regulator, self.master)

    @cached_property
    def slave_setup(self) -> SlaveSetup:
        return slave_setup(self.run, self.plant, self.regulator, self.slave)

    @cached_property
    def netem_setup(self) -> NetemSetup:
        return netem_setup(self.run, self.netem)

    @property
    def T(self) -> float:
        """The tick, s."""
        return self.run.T

    @property
    def T_ns(self) -> int:
        return self.run.T_ns

    @property
    def ticks(self) -> int:
        return self.run.ticks

    @property
    def control_ticks(self) -> int:
        """L_c."""
        return self.timing.control_ticks

    @property
    def feedback_ticks(self) -> int:
        """L_f."""
        return self.timing.feedback_ticks

    @property
    def round_trip_ticks(self) -> int:
        """L_rt = L_c + L_f."""
        return self.timing.round_trip_ticks

    def table(self) -> dict[str, Any]:
        """Every value, defaults included: what config.toml holds."""
        return to_table(self)


def load_config(name_or_path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """A config file or preset, with `key=value` overrides, validated as a whole."""
    return build(Config, load_table(name_or_path, overrides), "")
