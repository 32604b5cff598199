"""The master's config slice (the [master] table) and its setup: everything its core reads."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from telemu.common.config import LoopTiming, PlantConfig, RegulatorConfig, RunConfig, loop_timing
from telemu.common.config_files import section
from telemu.common.schema import ConfigError, build, require
from telemu.common.wave import WaveConfig, wave_bound
from telemu.master.references import Reference, Trapezoid
from telemu.master.schemes import CONFIGURATIONS, SCHEMES

MAX_GAIN = 1e6


def _check_gains(obj: Any, names: tuple[str, ...]) -> None:
    for name in names:
        require(0 <= getattr(obj, name) <= MAX_GAIN, name, f"must be in [0, {MAX_GAIN:g}]")


@dataclass(frozen=True)
class PidGains:
    """Main controller C; the paper's gains (§6)."""

    kp: float = 0.92
    """A/rad."""
    ki: float = 0.1
    """A/(rad s)."""
    kd: float = 2.0
    """A s/rad."""

    def check(self) -> None:
        _check_gains(self, ("kp", "ki", "kd"))


@dataclass(frozen=True)
class AspGains:
    """ASP disturbance controller M, a PD; the paper's gains."""

    kpm: float = 0.03
    """A/rad."""
    kdm: float = 0.12
    """A s/rad."""

    def check(self) -> None:
        _check_gains(self, ("kpm", "kdm"))


@dataclass(frozen=True)
class SmoGains:
    """Sliding-mode observer, eq. 18 and 30; the paper's c and d."""

    c: float = 1e-4
    """Sliding manifold slope, 1/s."""
    d: float = 1e-3
    """Reaching rate, 1/s."""
    initial_offset_rad: float = 0.0
    """The observer's initial angle error, for P3."""

    def check(self) -> None:
        _check_gains(self, ("c", "d"))
        require(abs(self.initial_offset_rad) <= 1e3, "initial_offset_rad", "must be in [-1000, 1000]")


MAX_CDOB_G = 1e12


@dataclass(frozen=True)
class CdobGains:
    """The communication disturbance observer's low-pass filter (Natori and Ohnishi)."""

    g: float = 20.0
    """Its bandwidth, rad/s. At 1e6 and above e^{-gT} is 0 in double precision, and the observer
    reads the delay-free model alone (docs/controllers.md)."""

    def check(self) -> None:
        require(0 < self.g <= MAX_CDOB_G, "g", f"must be in (0, {MAX_CDOB_G:g}] rad/s")


MAX_MODEL_DELAY_MS = 10_000.0


@dataclass(frozen=True)
class MasterConfig:
    configuration: str = "asp"
    """A built-in scheme (master/schemes.py: the paper's configurations and the baselines), or
    "plugin": your own (docs/controllers.md)."""
    pid: PidGains = PidGains()
    asp: AspGains = AspGains()
    smo: SmoGains = SmoGains()
    cdob: CdobGains = CdobGains()
    wave: WaveConfig | None = None
    """For configuration "wave": the wave impedance b (common/wave.py); its defaults when not given."""
    reference: Reference = Trapezoid()
    degraded_ms: float = 50.0
    """Missing feedback for this long makes the master DEGRADED."""
    plugin: str = ""
    """For configuration "plugin": "module.path:factory", called with the master's setup."""
    plugin_args: dict[str, float] = field(default_factory=dict)
    """Free numeric parameters handed to the plugin, as setup.master.plugin_args."""
    model_delay_ms: float | None = None
    """A predictor's model of the round trip (sp, asp, smo), ms; by default the regulated one,
    L_c + L_f. Set otherwise, the model is wrong by the difference: a delay mismatch, as when the
    network drifts past what the regulator was set for (`telemu design` gives the range the loop
    survives; docs/design-analysis.md)."""

    def __post_init__(self) -> None:
        if self.configuration == "wave" and self.wave is None:  # written out with the run
            object.__setattr__(self, "wave", WaveConfig())

    @property
    def wave_gains(self) -> WaveConfig:
        return self.wave or WaveConfig()

    def check(self) -> None:
        require(self.configuration in CONFIGURATIONS, "configuration",
                f"must be one of {list(CONFIGURATIONS)}, got {self.configuration!r}")
        require(self.wave is None or self.configuration == "wave", "wave", "applies only with configuration = 'wave'")
        require(0 < self.degraded_ms <= 60_000, "degraded_ms", "must be in (0, 60000] ms")
        require(len(self.plugin_args) <= 64, "plugin_args", "at most 64 values")
        require(self.model_delay_ms is None or 0 <= self.model_delay_ms <= MAX_MODEL_DELAY_MS, "model_delay_ms",
                f"must be in [0, {MAX_MODEL_DELAY_MS:g}] ms")


@dataclass(frozen=True)
class MasterSetup:
    """Everything the master core reads: its own table, the nominal arm, the loop's timing."""

    master: MasterConfig
    plant: PlantConfig
    timing: LoopTiming

    @property
    def T(self) -> float:
        """The tick, s."""
        return self.timing.T

    @property
    def round_trip_ticks(self) -> int:
        """L_rt = L_c + L_f: how old the feedback is when the master plays it, plus L_c."""
        return self.timing.round_trip_ticks

    @property
    def model_delay_ticks(self) -> int:
        """The round trip a predictor's model assumes: L_rt, unless master.model_delay_ms says otherwise."""
        if self.master.model_delay_ms is None:
            return self.round_trip_ticks
        return round(self.master.model_delay_ms / self.timing.tick_ms)

    def undelayed(self) -> MasterSetup:
        """The same master with no regulated delay: the ideal loop's controller."""
        return replace(self, timing=replace(self.timing, control_ticks=0, feedback_ticks=0))


ADAPTIVE_CONFIGURATIONS = tuple(name for name, s in SCHEMES.items() if s.adaptive)
"""The configurations whose delayed model can follow a changing L (master/adaptive.py)."""
SECTIONS = ("run", "plant", "regulator", "master")
"""The tables the master process reads from a run's config."""


def feedback_limits(setup: MasterSetup) -> tuple[float, float]:
    """The largest plausible |theta| and |second component| of a feedback sample: with wave
    variables the second is the returning wave, not omega."""
    plant = setup.plant
    second = (wave_bound(setup.master.wave_gains.b, plant) if setup.master.configuration == "wave"
              else plant.max_speed_rad_s)
    return plant.max_angle_rad, second


def master_setup(run: RunConfig, plant: PlantConfig, regulator: RegulatorConfig,
                 master: MasterConfig) -> MasterSetup:
    """The setup, validated as a whole (a plugin is built once here, so a broken one is a
    config error before anything runs)."""
    setup = MasterSetup(master, plant, loop_timing(run, regulator))
    if regulator.mode == "adaptive" and master.configuration not in ADAPTIVE_CONFIGURATIONS:
        raise ConfigError("regulator.mode", f"'adaptive' runs with master.configuration "
                          f"{', '.join(ADAPTIVE_CONFIGURATIONS)}: {master.configuration!r} assumes a fixed "
                          "round trip (docs/adaptive.md)")
    if master.configuration == "plugin":
        from telemu.master.plugins import build_plugin

        build_plugin(setup)
    return setup


def setup_from_table(table: dict[str, Any]) -> MasterSetup:
    """The master's setup from a run's config table (its own sections only)."""
    return master_setup(build(RunConfig, section(table, "run"), "run"),
                        build(PlantConfig, section(table, "plant"), "plant"),
                        build(RegulatorConfig, section(table, "regulator"), "regulator"),
                        build(MasterConfig, section(table, "master"), "master"))
