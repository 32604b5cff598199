"""netem's config slice (the [netem] table) and its setup: everything the netem core reads."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise
from typing import Any, Literal

import numpy as np

from telemu.common.config import MAX_DURATION_S, RunConfig
from telemu.common.config_files import section
from telemu.common.directions import DIRECTIONS, MASTER_TO_SLAVE, SLAVE_TO_MASTER
from telemu.common.schema import ConfigError, build, require
from telemu.netem import tc_models  # noqa: F401  # registers the tc kinds of delay and loss
from telemu.netem.models import IN_PYTHON, MAX_DELAY_MS, BernoulliLoss, DelayModel, LossModel, UniformDelay

MAX_RATE_KBPS = 1e7
"""10 Gbit/s; the smallest rate is 1 kbit/s, at which one 1400-byte datagram takes 11 s."""
MAX_QUEUE = 100_000
MAX_OVERHEAD = 65_535
TC_FIELDS = ("semantics", "duplicate_correlation_pct", "corrupt_correlation_pct", "reorder_pct",
             "reorder_correlation_pct", "reorder_gap", "rate_overhead_bytes", "rate_cell_bytes",
             "rate_cell_overhead_bytes", "slot")
"""What the tc packet path reads besides the models and the shared keys."""
MAX_DRIFT_POINTS = 1000


@dataclass(frozen=True)
class Slot:
    """tc's `slot`: packets leave only in slots, each at most `packets` packets and `bytes` bytes
    (0: no limit), the next slot a drawn time after the last one closed (netem/tc_link.py)."""

    min_ms: float = 0.0
    max_ms: float = 0.0
    """The time to the next slot, uniform in [min_ms, max_ms]; or, with `distribution`:"""
    distribution: str = ""
    """A table name (as the delay's), drawing delay_ms + jitter_ms * t / 8192."""
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    packets: int = 0
    bytes: int = 0

    def check(self) -> None:
        from telemu.netem.models import MAX_DELAY_MS

        for name in ("min_ms", "max_ms", "delay_ms", "jitter_ms"):
            require(0 <= getattr(self, name) <= MAX_DELAY_MS, name, f"must be in [0, {MAX_DELAY_MS:g}] ms")
        require(self.min_ms <= self.max_ms, "max_ms", "must be at least min_ms")
        require(0 <= self.packets <= 2**31 - 1 and 0 <= self.bytes <= 2**31 - 1, "packets",
                "packets and bytes must be in [0, 2^31)")
        if self.distribution:
            from telemu.netem.tc_models import TcDelay

            TcDelay(delay_ms=self.delay_ms, jitter_ms=self.jitter_ms, distribution=self.distribution).check()
            require(self.delay_ms > 0 or self.jitter_ms > 0, "delay_ms", "a slot distribution needs a delay")
        else:
            require(self.max_ms > 0, "max_ms", "slots need a time between them")


@dataclass(frozen=True)
class LinkConfig:
    """One direction's impairments, applied to each packet in this order: loss, duplication,
    corruption, the rate-limited bottleneck, delay."""

    delay: DelayModel = UniformDelay()
    loss: LossModel = BernoulliLoss()
    reorder: Literal["allow", "fifo"] = "allow"
    delay_correlation: float = 0.0
    """rho in [0, 1): each delay is rho * previous + (1 - rho) * a fresh draw, as netem's
    correlation does (it narrows the spread of the model's distribution)."""
    duplicate: float = 0.0
    """Probability that a packet is sent twice; the copy draws its own delay."""
    corrupt: float = 0.0
    """Probability that one random bit of a packet is flipped."""
    rate_kbps: float = 0.0
    """Bottleneck rate, kbit/s, before the delay; 0 for none."""
    queue_limit: int = 1000
    """Packets waiting at the bottleneck beyond this are dropped (tail drop)."""
    seed: int | None = None
    """Generator seed; derived from the run seed when not given."""
    delay_drift: tuple[tuple[float, ...], ...] | None = None
    """[[t_s, offset_ms], ...] or [[t_s, offset_ms, spread], ...]: every drawn delay d becomes
    floor + (d - floor) * spread + offset (floor, the model's least delay; spread 1 when not
    given), linear between the points and held before the first and after the last: a delay
    that drifts over the run."""
    semantics: Literal["telemu", "tc"] = "telemu"
    """"tc": each packet takes Linux netem's path and draws (netem/tc_link.py), as a `tc` line
    asks; queue_limit is then tc's `limit` (all packets held), and the keys below apply."""
    duplicate_correlation_pct: float = 0.0
    corrupt_correlation_pct: float = 0.0
    reorder_pct: float = 0.0
    """tc's `reorder`: this share of packets (outside the gap) is sent at once."""
    reorder_correlation_pct: float = 0.0
    reorder_gap: int = 0
    """tc's `gap`: packets 1 .. gap-1 after a reordered one are always delayed."""
    rate_overhead_bytes: int = 0
    """tc's `rate` packet overhead (may be negative), cell size and cell overhead."""
    rate_cell_bytes: int = 0
    rate_cell_overhead_bytes: int = 0
    slot: Slot | None = None
    """tc's `slot` (semantics "tc" only): packets leave in bursts."""

    @classmethod
    def expand_table(cls, table: dict[str, Any], key: str) -> dict[str, Any]:
        """A `tc` line in place of the keys it stands for (netem/tc.py), read by the rules of iproute2
        `tc_version` (default the current one's); only `seed` may go with them."""
        if "tc" not in table:
            return table
        from telemu.netem.tc import DEFAULT_TC_VERSION, parse_line, tc_rule

        line = table["tc"]
        if not isinstance(line, str):
            raise ConfigError(f"{key}.tc", "must be a tc netem line (a string)")
        version = table.get("tc_version", DEFAULT_TC_VERSION)
        if not isinstance(version, str):
            raise ConfigError(f"{key}.tc_version", "must be an iproute2 version as a string (e.g. \"6.8\")")
        others = sorted(set(table) - {"tc", "seed", "tc_version"})
        if others:
            raise ConfigError(f"{key}.tc", f"stands for the whole direction; it cannot go with {', '.join(others)}")
        try:
            tc_rule(version)
        except ValueError as e:
            raise ConfigError(f"{key}.tc_version", str(e)) from None
        parsed = parse_line(line, f"{key}.tc", version)
        if "seed" in table:
            if "seed" in parsed:
                raise ConfigError(f"{key}.seed", "the tc line already sets its seed")
            parsed["seed"] = table["seed"]
        return parsed

    def check(self) -> None:
        require(0.0 <= self.delay_correlation < 1.0, "delay_correlation", "must be in [0, 1)")
        for name in ("duplicate", "corrupt"):
            require(0.0 <= getattr(self, name) <= 1.0, name, "must be in [0, 1]")
        require(self.rate_kbps == 0 or 1 <= self.rate_kbps <= MAX_RATE_KBPS, "rate_kbps",
                f"must be 0 (no limit) or in [1, {MAX_RATE_KBPS:g}] kbit/s")
        require(1 <= self.queue_limit <= MAX_QUEUE, "queue_limit", f"must be in [1, {MAX_QUEUE}]")
        require(self.seed is None or 0 <= self.seed < 2**64, "seed", "must be in [0, 2^64)")
        for name in ("duplicate_correlation_pct", "corrupt_correlation_pct", "reorder_pct",
                     "reorder_correlation_pct"):
            require(0.0 <= getattr(self, name) <= 100.0, name, "must be in [0, 100] %")
        require(0 <= self.reorder_gap <= 2**32 - 1, "reorder_gap", "must be in [0, 2^32)")
        require(-MAX_OVERHEAD <= self.rate_overhead_bytes <= MAX_OVERHEAD, "rate_overhead_bytes",
                f"must be in [-{MAX_OVERHEAD}, {MAX_OVERHEAD}] bytes")
        require(0 <= self.rate_cell_bytes <= MAX_OVERHEAD, "rate_cell_bytes", f"must be in [0, {MAX_OVERHEAD}] bytes")
        require(-MAX_OVERHEAD <= self.rate_cell_overhead_bytes <= MAX_OVERHEAD, "rate_cell_overhead_bytes",
                f"must be in [-{MAX_OVERHEAD}, {MAX_OVERHEAD}] bytes (tc reads it signed)")
        if self.delay_drift is not None:
            points = self.delay_drift
            require(1 <= len(points) <= MAX_DRIFT_POINTS, "delay_drift", f"must have 1 to {MAX_DRIFT_POINTS} points")
            require(all(len(p) in (2, 3) for p in points), "delay_drift",
                    "each point is [t_s, offset_ms] or [t_s, offset_ms, spread]")
            times = [p[0] for p in points]
            require(all(0 <= t <= MAX_DURATION_S for t in times), "delay_drift",
                    f"times must be in [0, {MAX_DURATION_S:g}] s")
            require(all(a < b for a, b in pairwise(times)), "delay_drift", "times must increase")
            require(all(0 <= p[1] <= MAX_DELAY_MS for p in points), "delay_drift",
                    f"offsets must be in [0, {MAX_DELAY_MS:g}] ms")
            require(all(0 <= p[2] <= 100 for p in points if len(p) == 3), "delay_drift",
                    "spreads must be in [0, 100]")
        if self.semantics == "tc":
            require(self.delay_drift is None, "delay_drift", "applies only with semantics = 'telemu'")
            require(self.delay_correlation == 0, "delay_correlation",
                    "is telemu's correlated delay; with semantics = 'tc' the delay model's own "
                    "correlation_pct applies")
            require(self.reorder == "allow", "reorder", "with semantics = 'tc' packets leave in "
                    "release order ('allow'), and reorder_pct sends some at once")
        else:
            for name in TC_FIELDS[1:]:
                require(not getattr(self, name), name, "applies only with semantics = 'tc'")
            for name in ("delay", "loss"):  # tc's models draw as the kernel does, on tc's path only
                model = getattr(self, name)
                require(model.code != IN_PYTHON, f"{name}.kind",
                        f"{model.kind!r} is tc-netem's model; it needs semantics = 'tc'")


@dataclass(frozen=True)
class NetemConfig:
    master_to_slave: LinkConfig = LinkConfig()
    slave_to_master: LinkConfig = LinkConfig()


@dataclass(frozen=True)
class NetemSetup:
    """Everything the netem core reads: each direction's impairments and its generator seed."""

    links: dict[str, LinkConfig]
    seeds: dict[str, int]
    T_ns: int
    """The run's tick, ns: a release a whole tick late counts as an overrun."""


SECTIONS = ("run", "netem")
"""The tables the netem process reads from a run's config."""


def link_seed(run_seed: int, direction: str) -> int:
    """The generator seed of one direction, derived from the run seed."""
    index = DIRECTIONS.index(direction)
    return int(np.random.SeedSequence([run_seed, index]).generate_state(1)[0])


def netem_setup(run: RunConfig, netem: NetemConfig) -> NetemSetup:
    links = {MASTER_TO_SLAVE: netem.master_to_slave, SLAVE_TO_MASTER: netem.slave_to_master}
    seeds = {d: cfg.seed if cfg.seed is not None else link_seed(run.seed, d) for d, cfg in links.items()}
    return NetemSetup(links, seeds, run.T_ns)


def setup_from_table(table: dict[str, Any]) -> NetemSetup:
    """netem's setup from a run's config table (its own sections only)."""
    return netem_setup(build(RunConfig, section(table, "run"), "run"),
                       build(NetemConfig, section(table, "netem"), "netem"))
