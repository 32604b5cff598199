"""The config slices that every process reads: the tick, the nominal arm and the regulators.

A run's config file has one table per room (`SECTIONS`). Each process builds
only the slices it needs, and each core takes only its own setup
(docs/design.md); the whole-run `Config` that assembles every slice lives
above the cores, in `telemu.config`.

Every number has an upper bound that this machine can honour: a value
outside it is a `ConfigError` naming the key, before anything runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from telemu.common.plant import ArmParams
from telemu.common.schema import ConfigError, require

SECTIONS = ("description", "run", "plant", "master", "slave", "regulator", "netem", "operator")
"""The top-level keys of a run's config file."""

MAX_DURATION_S = 86_400.0
"""One day: longer runs are several runs."""
MIN_TICK_MS, MAX_TICK_MS = 0.25, 100.0
"""A tick shorter than 0.25 ms is more than a Python process can hold (docs/performance-log.md)."""
MAX_CELLS = 65_536
MAX_WINDOW_MS = 60_000.0


@dataclass(frozen=True)
class RunConfig:
    duration_s: float = 20.0
    tick_ms: float = 1.0
    """T: the tick of master and slave, ms."""
    seed: int = 1
    """Run seed; netem's per-direction seeds derive from it unless set."""
    settle_s: float = 1.0
    """Metrics ignore the first settle_s after the regulated delay."""
    late_tick_limit: float = 0.05
    """Real time: a run whose master or slave starts more than this fraction of its ticks a whole
    tick late did not run in real time, and `telemu run` says so and exits 1 (docs/realtime.md);
    1 never judges it."""
    file_format: Literal["csv", "parquet"] = "csv"
    """The per-tick and per-packet run files: "csv", or "parquet" (compressed and typed; needs the
    parquet extra; docs/recording.md)."""
    loop: Literal["auto", "python"] = "auto"
    """Real time: "auto" runs each process on its compiled loop where it can (numba, no key, a
    built-in controller; docs/realtime.md), writing its own records; "python" always runs the
    cores' Python loop. Either way `telemu replay` reruns the cores on what arrived and must
    rewrite the rows byte for byte."""

    ready_timeout_s: float = 120.0
    """Real time: how long `telemu run` waits for its processes to be ready (imports, sockets,
    files, compiled loops loaded from numba's cache or, the first time, compiled) before it stops
    the run, and how long a ready process waits for the go (docs/realtime.md)."""

    realtime_priority: int = 10
    """Real time: run master, slave and netem under SCHED_FIFO at this priority (1-99) where the
    system permits it (as root, or with CAP_SYS_NICE), else say so and run at normal priority;
    0: never ask. Beside a busy process it cuts tick lateness p99 about tenfold
    (common/realtime_os.py, docs/realtime.md)."""

    def check(self) -> None:
        require(0 < self.duration_s <= MAX_DURATION_S, "duration_s",
                f"must be in (0, {MAX_DURATION_S:g}] s")
        require(MIN_TICK_MS <= self.tick_ms <= MAX_TICK_MS, "tick_ms",
                f"must be in [{MIN_TICK_MS:g}, {MAX_TICK_MS:g}] ms")
        require(0 <= self.seed < 2**63, "seed", "must be in [0, 2^63)")
        require(0 <= self.settle_s <= MAX_DURATION_S, "settle_s", f"must be in [0, {MAX_DURATION_S:g}] s")
        require(0 <= self.late_tick_limit <= 1, "late_tick_limit", "must be in [0, 1]")
        require(1 <= self.ready_timeout_s <= 3600, "ready_timeout_s", "must be in [1, 3600] s")
        require(0 <= self.realtime_priority <= 99, "realtime_priority", "must be in [0, 99] (0: off)")
        if self.file_format == "parquet":
            from telemu.common.parquet_log import available

            why = available()
            require(why is None, "file_format", f'"parquet" {why}')

    @property
    def T(self) -> float:
        """The tick, s."""
        return self.tick_ms / 1000.0

    @property
    def T_ns(self) -> int:
        return round(self.tick_ms * 1e6)

    @property
    def ticks(self) -> int:
        """Ticks in the run's duration."""
        return math.ceil(round(self.duration_s / self.T, 9))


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
    max_angle_rad: float = 1000.0
    """An angle beyond this, from the network or in a state, is implausible (docs/security.md)."""
    max_speed_rad_s: float = 1000.0
    """A speed beyond this is implausible; the arm's own top speed is K_t i_max / B (72 rad/s)."""

    def check(self) -> None:
        for name, lo, hi in (("Kt", 1e-6, 1e3), ("J", 1e-6, 1e3), ("i_max_A", 1e-6, 1e3),
                             ("max_angle_rad", 1e-3, 1e6), ("max_speed_rad_s", 1e-3, 1e6)):
            require(lo <= getattr(self, name) <= hi, name, f"must be in [{lo:g}, {hi:g}]")
        require(0 <= self.B <= 1e3, "B", "must be in [0, 1000]")

    @property
    def params(self) -> ArmParams:
        return ArmParams(self.Kt, self.J, self.B)


@dataclass(frozen=True)
class AdaptiveConfig:
    """regulator.mode = "adaptive" (docs/adaptive.md): how L follows the measured delays."""

    quantile: float = 0.995
    """The share of samples that must be available in time."""
    margin_ms: float = 100.0
    """Added to the measured quantile before rounding up to a step. On the drifting delay of
    configs/drift-adaptive.toml, 50 ms leaves 3900 underruns and 100 ms 20 (docs/adaptive.md)."""
    step_ms: float = 50.0
    """L moves in whole steps of this."""
    max_ms: float = 1000.0
    """L never exceeds this (it never goes below the configured control/feedback delay)."""
    window_ms: float = 5000.0
    """The availability delays of this many ticks' samples are measured."""
    lower_after_ms: float = 10_000.0
    """L is lowered only after its need has stayed below it this long."""
    lead_ms: float = 100.0
    """A switch takes effect this long after the larger L_c could deliver its announcement."""
    decide_every_ms: float = 100.0

    def check(self) -> None:
        require(0.5 <= self.quantile <= 1.0, "quantile", "must be in [0.5, 1]")
        for name in ("margin_ms", "lead_ms"):
            require(0 <= getattr(self, name) <= MAX_WINDOW_MS, name, f"must be in [0, {MAX_WINDOW_MS:g}] ms")
        for name in ("step_ms", "max_ms", "window_ms", "lower_after_ms", "decide_every_ms"):
            require(0 < getattr(self, name) <= MAX_WINDOW_MS, name, f"must be in (0, {MAX_WINDOW_MS:g}] ms")


@dataclass(frozen=True)
class RegulatorConfig:
    control_delay_ms: float = 400.0
    """L_c: the regulated delay of u, master to slave, ms."""
    feedback_delay_ms: float = 400.0
    """L_f: the regulated delay of the feedback, slave to master, ms."""
    cells: int = 1024
    mode: Literal["fixed", "threshold", "latest", "adaptive"] = "fixed"
    adaptive: AdaptiveConfig | None = None
    """mode = "adaptive": its tuning (AdaptiveConfig's defaults when not given)."""
    fresh_ms: float = 2000.0
    """A datagram may start a new sender session only if it was sent at most this long
    before it arrived, on the shared epoch (docs/security.md)."""
    takeover_ms: float = 500.0
    """Without a key, a new session may replace the current one only after the current one
    has been silent this long."""

    def __post_init__(self) -> None:
        # The tuning an adaptive run used is written out with it (config.toml, config show).
        if self.mode == "adaptive" and self.adaptive is None:
            object.__setattr__(self, "adaptive", AdaptiveConfig())

    @property
    def tuning(self) -> AdaptiveConfig:
        """The adaptive mode's tuning, defaults filled in."""
        return self.adaptive or AdaptiveConfig()

    def check(self) -> None:
        require(self.adaptive is None or self.mode == "adaptive", "adaptive", "applies only with mode = 'adaptive'")
        require(2 <= self.cells <= MAX_CELLS, "cells", f"must be in [2, {MAX_CELLS}]")
        for name in ("control_delay_ms", "feedback_delay_ms"):
            require(0 <= getattr(self, name) <= MAX_WINDOW_MS, name, f"must be in [0, {MAX_WINDOW_MS:g}] ms")
        for name in ("fresh_ms", "takeover_ms"):
            require(1 <= getattr(self, name) <= MAX_WINDOW_MS, name, f"must be in [1, {MAX_WINDOW_MS:g}] ms")


@dataclass(frozen=True)
class Inbound:
    """What one receiver's regulator and session checks need (master: feedback; slave: control)."""

    delay_ticks: int
    """L: the regulated delay, ticks."""
    cells: int
    mode: str
    fresh_ns: int
    takeover_ns: int
    window_ticks: int = 0
    """Adaptive mode: the ticks of samples whose availability is measured; 0 otherwise."""


@dataclass(frozen=True)
class LoopTiming:
    """The tick and the regulated delays in ticks, as master and slave both need them."""

    tick_ms: float
    T: float
    """The tick, s."""
    T_ns: int
    ticks: int
    """Ticks in the run."""
    control_ticks: int
    """L_c."""
    feedback_ticks: int
    """L_f."""
    regulator: RegulatorConfig

    @property
    def round_trip_ticks(self) -> int:
        """L_rt = L_c + L_f."""
        return self.control_ticks + self.feedback_ticks

    def inbound(self, delay_ticks: int) -> Inbound:
        reg = self.regulator
        window = max(1, round(reg.tuning.window_ms / self.tick_ms)) if reg.mode == "adaptive" else 0
        return Inbound(delay_ticks, reg.cells, reg.mode, round(reg.fresh_ms * 1e6),
                       round(reg.takeover_ms * 1e6), window)


def loop_timing(run: RunConfig, regulator: RegulatorConfig) -> LoopTiming:
    """The regulated delays in ticks; each must be a whole number of ticks, fewer than `cells`."""
    ticks = {}
    for name in ("control_delay_ms", "feedback_delay_ms"):
        exact = getattr(regulator, name) / run.tick_ms
        if abs(exact - round(exact)) >= 1e-9:
            raise ConfigError(f"regulator.{name}", f"must be a whole number of ticks of {run.tick_ms} ms")
        if round(exact) >= regulator.cells:
            raise ConfigError(f"regulator.{name}",
                              f"must be fewer than regulator.cells={regulator.cells} ticks")
        ticks[name] = round(exact)
    if regulator.mode == "adaptive":
        most = regulator.tuning.max_ms / run.tick_ms
        if most >= regulator.cells:
            raise ConfigError("regulator.adaptive.max_ms",
                              f"must be fewer than regulator.cells={regulator.cells} ticks")
        if most < max(ticks.values()):
            raise ConfigError("regulator.adaptive.max_ms", "must be at least the control and feedback delays")
        if min(ticks.values()) < 1:
            raise ConfigError("regulator.control_delay_ms", "adaptive mode needs both delays of at least one tick")
    return LoopTiming(run.tick_ms, run.T, run.T_ns, run.ticks, ticks["control_delay_ms"],
                      ticks["feedback_delay_ms"], regulator)
