"""netem's config slice (the [netem] table) and its setup: everything the netem core reads."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from common.config import RunConfig
from common.config_files import section
from common.directions import DIRECTIONS, MASTER_TO_SLAVE, SLAVE_TO_MASTER
from common.schema import build, require
from netem.models import BernoulliLoss, DelayModel, LossModel, UniformDelay

MAX_RATE_KBPS = 1e7
"""10 Gbit/s; the smallest rate is 1 kbit/s, at which one 1400-byte datagram takes 11 s."""
MAX_QUEUE = 100_000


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

    def check(self) -> None:
        require(0.0 <= self.delay_correlation < 1.0, "delay_correlation", "must be in [0, 1)")
        for name in ("duplicate", "corrupt"):
            require(0.0 <= getattr(self, name) <= 1.0, name, "must be in [0, 1]")
        require(self.rate_kbps == 0 or 1 <= self.rate_kbps <= MAX_RATE_KBPS, "rate_kbps",
                f"must be 0 (no limit) or in [1, {MAX_RATE_KBPS:g}] kbit/s")
        require(1 <= self.queue_limit <= MAX_QUEUE, "queue_limit", f"must be in [1, {MAX_QUEUE}]")
        require(self.seed is None or 0 <= self.seed < 2**63, "seed", "must be in [0, 2^63)")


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
