"""The run configuration: TOML in, one frozen, validated `Config` out.

Every value is checked on load; an unknown key or a bad value raises one
`ConfigError` naming the dotted key, before anything runs. A file may name
a `base` file (relative to itself) whose values it overrides, and the CLI's
`--set key=value` overrides both.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from common.loads import Load, NoLoad
from common.plant import ArmParams
from common.schema import ConfigError, build, require, to_table
from master.operator import Reference, Trapezoid
from netem.core import LinkConfig

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
DEFAULT_PRESET = "paper-asp-noload"


@dataclass(frozen=True)
class RunConfig:
    duration_s: float = 20.0
    tick_ms: float = 1.0
    """T: the tick of master and slave, ms."""
    seed: int = 1
    """Run seed; netem's per-direction seeds derive from it unless set."""
    settle_s: float = 1.0
    """Metrics ignore the first settle_s after the regulated delay."""

    def check(self) -> None:
        require(self.duration_s > 0, "duration_s", "must be > 0")
        require(0.05 <= self.tick_ms <= 100, "tick_ms", "must be in [0.05, 100]")
        require(self.seed >= 0, "seed", "must be >= 0")
        require(self.settle_s >= 0, "settle_s", "must be >= 0")


@dataclass(frozen=True)
class PlantConfig:
    """The nominal arm, paper Table 1; master and slave models use these."""

    Kt: float = 2.0
    """Torque constant, N m/A."""
    J: float = 0.012
    """Inertia, kg m^2."""
    B: float = 0.207
    """Viscous friction, N m s/rad."""
    i_max_A: float = 7.5
    """Current limit, A: T_em,max / K_t = 15 / 2."""

    def check(self) -> None:
        for name in ("Kt", "J", "i_max_A"):
            require(getattr(self, name) > 0, name, "must be > 0")
        require(self.B >= 0, "B", "must be >= 0")

    @property
    def params(self) -> ArmParams:
        return ArmParams(self.Kt, self.J, self.B)


@dataclass(frozen=True)
class Mismatch:
    """Actual arm parameter = nominal * factor."""

    Kt: float = 1.0
    J: float = 1.0
    B: float = 1.0

    def check(self) -> None:
        for name in ("Kt", "J"):
            require(getattr(self, name) > 0, name, "must be > 0")
        require(self.B >= 0, "B", "must be >= 0")


@dataclass(frozen=True)
class PidGains:
    """Main controller C; the paper's gains (§6)."""

    kp: float = 0.92
    """A/rad."""
    ki: float = 0.1
    """A/(rad s)."""
    kd: float = 2.0
    """A s/rad."""


@dataclass(frozen=True)
class AspGains:
    """ASP disturbance controller M, a PD; the paper's gains."""

    kpm: float = 0.03
    kdm: float = 0.12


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
        require(self.c >= 0, "c", "must be >= 0")
        require(self.d >= 0, "d", "must be >= 0")


@dataclass(frozen=True)
class MasterConfig:
    configuration: Literal["asp", "smo", "sp", "pid", "plugin"] = "asp"
    """The paper's configurations and baselines, or "plugin": your own (docs/controllers.md)."""
    pid: PidGains = PidGains()
    asp: AspGains = AspGains()
    smo: SmoGains = SmoGains()
    reference: Reference = Trapezoid()
    degraded_ms: float = 50.0
    """Missing feedback for this long makes the master DEGRADED."""
    plugin: str = ""
    """For configuration "plugin": "module.path:factory", called with the Config."""
    plugin_args: dict[str, float] = field(default_factory=dict)
    """Free numeric parameters handed to the plugin, as master.plugin_args."""

    def check(self) -> None:
        require(self.degraded_ms > 0, "degraded_ms", "must be > 0")
        if self.configuration == "plugin":
            try:
                load_plugin(self.plugin)
            except (ImportError, AttributeError, ValueError) as e:
                require(False, "plugin", f"cannot load {self.plugin!r}: {e}")


@dataclass(frozen=True)
class MtcConfig:
    law: Literal["corrected", "paper-eq57", "off"] = "corrected"
    k: float = 200.0
    """k_mtc, 1/s^2; the paper's 200."""

    def check(self) -> None:
        require(self.k > 0, "k", "must be > 0")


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

    def check(self) -> None:
        require(self.watchdog_ms > 0, "watchdog_ms", "must be > 0")
        require(1 <= self.rk4_substeps <= 100, "rk4_substeps", "must be in [1, 100]")


@dataclass(frozen=True)
class RegulatorConfig:
    control_delay_ms: float = 400.0
    """L_c: the regulated delay of u, master to slave, ms."""
    feedback_delay_ms: float = 400.0
    """L_f: the regulated delay of the feedback, slave to master, ms."""
    cells: int = 1024
    mode: Literal["fixed", "threshold"] = "fixed"

    def check(self) -> None:
        require(self.cells >= 2, "cells", "must be >= 2")
        for name in ("control_delay_ms", "feedback_delay_ms"):
            require(getattr(self, name) >= 0, name, "must be >= 0")


@dataclass(frozen=True)
class NetemConfig:
    master_to_slave: LinkConfig = LinkConfig()
    slave_to_master: LinkConfig = LinkConfig()


@dataclass(frozen=True)
class Config:
    description: str = ""
    run: RunConfig = RunConfig()
    plant: PlantConfig = PlantConfig()
    master: MasterConfig = MasterConfig()
    slave: SlaveConfig = SlaveConfig()
    regulator: RegulatorConfig = RegulatorConfig()
    netem: NetemConfig = NetemConfig()

    def check(self) -> None:
        reg = self.regulator
        for name in ("control_delay_ms", "feedback_delay_ms"):
            ticks = getattr(reg, name) / self.run.tick_ms
            require(abs(ticks - round(ticks)) < 1e-9, f"regulator.{name}",
                    f"must be a whole number of ticks of {self.run.tick_ms} ms")
            require(round(ticks) < reg.cells, f"regulator.{name}",
                    f"must be fewer than regulator.cells={reg.cells} ticks")

    @property
    def T(self) -> float:
        """The tick, s."""
        return self.run.tick_ms / 1000.0

    @property
    def T_ns(self) -> int:
        return round(self.run.tick_ms * 1e6)

    @property
    def control_ticks(self) -> int:
        """L_c."""
        return round(self.regulator.control_delay_ms / self.run.tick_ms)

    @property
    def feedback_ticks(self) -> int:
        """L_f."""
        return round(self.regulator.feedback_delay_ms / self.run.tick_ms)

    @property
    def round_trip_ticks(self) -> int:
        """L_rt = L_c + L_f."""
        return self.control_ticks + self.feedback_ticks

    @property
    def ticks(self) -> int:
        return math.ceil(round(self.run.duration_s / self.T, 9))

    @property
    def actual_params(self) -> ArmParams:
        p, m = self.plant, self.slave.mismatch
        return ArmParams(p.Kt * m.Kt, p.J * m.J, p.B * m.B)

    def link_seed(self, direction: str) -> int:
        """The generator seed of one netem direction: given, or derived from the run seed."""
        link = getattr(self.netem, direction)
        if link.seed is not None:
            return link.seed
        index = ("master_to_slave", "slave_to_master").index(direction)
        return int(np.random.SeedSequence([self.run.seed, index]).generate_state(1)[0])


def load_plugin(spec: str):
    """The factory named by "module.path:name"."""
    import importlib

    module, sep, name = spec.partition(":")
    if not sep or not module or not name:
        raise ValueError('expected "module.path:factory"')
    factory = getattr(importlib.import_module(module), name)
    if not callable(factory):
        raise ValueError(f"{name} is not callable")
    return factory


def resolve_path(name_or_path: str | Path | None) -> Path:
    """A config file path, or a preset name from configs/ (with or without .toml)."""
    if name_or_path is None:
        name_or_path = DEFAULT_PRESET
    path = Path(name_or_path)
    if path.is_file():
        return path
    for candidate in (CONFIG_DIR / path.name, CONFIG_DIR / f"{path.name}.toml"):
        if candidate.is_file():
            return candidate
    presets = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.toml")))
    raise ConfigError("config", f"no file or preset named {str(name_or_path)!r}; presets: {presets}")


def read_table(path: Path, _seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The TOML table of `path`, merged over its `base` chain."""
    path = path.resolve()
    if path in _seen:
        raise ConfigError("base", f"{path} includes itself")
    try:
        table = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("config", f"{path} is not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError("config", f"cannot read {path}: {e}") from None
    base = table.pop("base", None)
    if base is None:
        return table
    if not isinstance(base, str):
        raise ConfigError("base", f"expected a file name, got {base!r}")
    beside = path.parent / base
    base_path = beside if beside.is_file() else resolve_path(base)
    return merge(read_table(base_path, _seen + (path,)), table)


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep merge: tables merge key by key, except tagged tables whose `kind` changes."""
    out = dict(base)
    for key, value in over.items():
        old = out.get(key)
        if isinstance(old, dict) and isinstance(value, dict) and old.get("kind") == value.get("kind", old.get("kind")):
            out[key] = merge(old, value)
        else:
            out[key] = value
    return out


def apply_overrides(table: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply `dotted.key=value` overrides; the value is parsed as TOML, else taken as a string."""
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(item, "an override must look like key=value")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text.strip()
        *parents, leaf = key.split(".")
        node: dict[str, Any] = {}
        cursor = node
        for p in parents:
            cursor = cursor.setdefault(p, {})
        cursor[leaf] = value
        table = merge(table, node)
    return table


def load_config(name_or_path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    path = resolve_path(name_or_path)
    table = apply_overrides(read_table(path), overrides or [])
    return build(Config, table, "")


def as_table(config: Config) -> dict[str, Any]:
    return to_table(config)


def to_toml(table: dict[str, Any]) -> str:
    """A minimal TOML writer for config tables: scalars, lists, nested tables."""
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v, ensure_ascii=False)  # such a JSON string is a TOML basic string
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        raise TypeError(f"cannot write {v!r} as TOML")

    def emit(prefix: str, t: dict[str, Any]) -> None:
        plain = {k: v for k, v in t.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in t.items() if isinstance(v, dict)}
        if prefix and plain:
            lines.append(f"\n[{prefix}]")
        for k, v in plain.items():
            lines.append(f"{k} = {scalar(v)}")
        for k, v in tables.items():
            emit(f"{prefix}.{k}" if prefix else k, v)

    emit("", table)
    return "\n".join(lines).lstrip("\n") + "\n"
