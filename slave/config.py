"""The slave's config slice (the [slave] table) and its setup: everything its core reads."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from telemu.common.config import LoopTiming, PlantConfig, RegulatorConfig, RunConfig, loop_timing
from telemu.common.config_files import section
from telemu.common.contact import Wall
from telemu.common.loads import Load, NoLoad
from telemu.common.plant import ArmParams
from telemu.common.schema import ConfigError, build, require, require_in
from telemu.common.wave import WaveConfig

RK4_STABLE_HA = 2.5
"""RK4's stability interval on the real axis ends at h a = 2.785; stay inside it."""


@dataclass(frozen=True)
class Mismatch:
    """Actual arm parameter = nominal * factor."""

    Kt: float = 1.0
    J: float = 1.0
    B: float = 1.0

    def check(self) -> None:
        for name in ("Kt", "J"):
            require_in(self, name, 1e-3, 1e3)
        require_in(self, "B", 0, 1e3)


@dataclass(frozen=True)
class MtcConfig:
    law: Literal["corrected", "paper-eq57", "off"] = "corrected"
    k: float = 200.0
    """k_mtc, 1/s^2; the paper's 200."""

    def check(self) -> None:
        require(0 < self.k <= 1e7, "k", "must be in (0, 1e7] 1/s^2")


@dataclass(frozen=True)
class ArmModel:
    """The [slave.plant] table: what integrates the actual arm (docs/contact.md). Absent, or kind
    "link": telemu's own RK4 (common/plant.py); "mujoco": MuJoCo (slave/mujoco_arm.py, the
    `contact` extra), on the Python paths."""

    kind: Literal["link", "mujoco"] = "link"
    model: str = ""
    """mujoco: an MJCF file with a hinge "hinge" and a motor "motor" on it; empty: telemu's own.
    telemu writes the config's J, B, K_t and wall into it."""
    integrator: Literal["RK4", "Euler", "implicit", "implicitfast"] = "RK4"
    """mujoco: MuJoCo's integrator, at slave.rk4_substeps steps a tick."""

    def check(self) -> None:
        require(self.kind == "mujoco" or (not self.model and self.integrator == "RK4"), "model",
                "is for kind = 'mujoco' only")
        require(len(self.model) <= 4096 and "\0" not in self.model, "model", "must be a file's path")


@dataclass(frozen=True)
class SlaveConfig:
    feedback: Literal["model", "actual"] = "model"
    """Which state the slave sends back: its model's (the paper) or the arm's (ablation)."""
    watchdog_ms: float = 50.0
    """Missing control samples for this long puts the slave in SAFE_HOLD."""
    mismatch: Mismatch = Mismatch()
    load: Load = NoLoad()
    mtc: MtcConfig = MtcConfig()
    rk4_substeps: int = 4
    theta0_rad: float = 0.0
    """The actual arm's initial angle; the models start at 0."""
    wave: WaveConfig | None = None
    """Set with master.configuration = "wave": the slave is a wave port (slave/wave.py) whose
    control samples are waves, and its feedback carries (theta, v)."""
    wall: Wall | None = None
    """A wall the arm presses on (common/contact.py, docs/contact.md); none by default."""
    plant: ArmModel | None = None
    """What integrates the actual arm; none: telemu's own RK4."""

    @property
    def mujoco(self) -> bool:
        return self.plant is not None and self.plant.kind == "mujoco"

    def check(self) -> None:
        require(0 < self.watchdog_ms <= 60_000, "watchdog_ms", "must be in (0, 60000] ms")
        require(1 <= self.rk4_substeps <= 100, "rk4_substeps", "must be in [1, 100]")
        require_in(self, "theta0_rad", -1e3, 1e3, "rad")


@dataclass(frozen=True)
class SlaveSetup:
    """Everything the slave core reads: its own table, the nominal arm, the loop's timing."""

    slave: SlaveConfig
    plant: PlantConfig
    timing: LoopTiming

    @property
    def T(self) -> float:
        return self.timing.T

    @property
    def actual_params(self) -> ArmParams:
        """The actual arm: nominal times the mismatch."""
        p, m = self.plant, self.slave.mismatch
        return ArmParams(p.Kt * m.Kt, p.J * m.J, p.B * m.B)


SECTIONS = ("run", "plant", "regulator", "slave")
"""The tables the slave process reads from a run's config."""


def slave_setup(run: RunConfig, plant: PlantConfig, regulator: RegulatorConfig,
                slave: SlaveConfig) -> SlaveSetup:
    """The setup, validated as a whole: RK4 must be stable for the actual arm's friction pole."""
    setup = SlaveSetup(slave, plant, loop_timing(run, regulator))
    actual = setup.actual_params
    a = actual.B / actual.J
    needed = int(a * setup.T / RK4_STABLE_HA) + 1
    if slave.rk4_substeps < needed:
        raise ConfigError("slave.rk4_substeps", f"the arm's friction pole B/J = {a:.4g} 1/s needs at "
                                                f"least {needed} sub-steps per {run.tick_ms:g} ms tick")
    if slave.wall is not None:
        slave.wall.check_step(actual.J, actual.B, setup.T, slave.rk4_substeps)
    if slave.plant is not None and slave.plant.kind == "mujoco":
        from telemu.slave.mujoco_arm import load_model

        load_model(slave.plant.model)  # a bad file is refused now, naming slave.plant.model
    return setup


def setup_from_table(table: dict[str, Any]) -> SlaveSetup:
    """The slave's setup from a run's config table (its own sections only)."""
    return slave_setup(build(RunConfig, section(table, "run"), "run"),
                       build(PlantConfig, section(table, "plant"), "plant"),
                       build(RegulatorConfig, section(table, "regulator"), "regulator"),
                       build(SlaveConfig, section(table, "slave"), "slave"))
