"""Impairment models with tc-netem's semantics (docs/netem.md): what a `tc` line becomes.

Each draws as Linux's sch_netem.c does, from uniform u32s
(netem/tc_random.py): the delay by `tabledist` with its rounding, the loss
by `loss random` with tc's correlation, or by its 4-state and
Gilbert-Elliott chains. Values are in tc's own units (ms and percent), so
the TOML a line becomes reads like the line.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np

from telemu.common.schema import FieldError, require, require_in
from telemu.netem import dist_tables
from telemu.netem.models import MAX_DELAY_MS, MAX_DELAY_NS, DelayModel, DelayProcess, LossModel, LossProcess
from telemu.netem.tc_random import INT32_MAX, CRandom, draw_u32, happens, percent_u32, tabledist


def _check_pct(model, *names: str) -> None:
    for name in names:
        require(0.0 <= getattr(model, name) <= 100.0, name, "must be in [0, 100] %")


@dataclass(frozen=True)
class TcDelay(DelayModel):
    """`delay TIME [JITTER [CORRELATION]] [distribution NAME]`: mu = delay_ms, sigma = jitter_ms.

    Without a table (distribution "uniform") a delay is uniform in [mu - sigma, mu + sigma);
    with one it is mu + sigma * t / 8192 for the table entry t the draw picks. A delay below 0
    is 0 (the kernel sends such a packet at once)."""

    kind: ClassVar[str] = "tc"
    delay_ms: float = 100.0
    jitter_ms: float = 0.0
    correlation_pct: float = 0.0
    """tc's correlation of the uniform draws (see netem/tc_random.py), not of the delays."""
    distribution: str = "uniform"
    """uniform, normal, pareto, paretonormal, or a table's name or path (read once at start-up)."""
    table_dir: str = ""
    """Where to look for a named table first, before iproute2's directories."""

    def check(self) -> None:
        require_in(self, "delay_ms", 0, MAX_DELAY_MS, "ms")
        require(0 <= self.jitter_ms <= INT32_MAX / 1e6, "jitter_ms",
                f"must be in [0, {INT32_MAX / 1e6:g}] ms (the kernel's s32 ns)")
        _check_pct(self, "correlation_pct")
        require(0 < len(self.distribution) <= 4096, "distribution", "must name a table")
        if self.distribution != "uniform":
            try:
                self.table  # noqa: B018  # read (or generated) once, here, so errors name the key
            except ValueError as e:
                raise FieldError("distribution", str(e)) from None

    @cached_property
    def table(self) -> np.ndarray | None:
        if self.distribution == "uniform":
            return None
        return dist_tables.load(self.distribution, self.table_dir)

    def start(self) -> DelayProcess:
        return _TcDelayProcess(self)

    def floor_ms(self) -> float:
        mu, sigma = round(self.delay_ms * 1e6), round(self.jitter_ms * 1e6)
        if sigma == 0:
            low = mu
        elif self.table is None:
            low = mu - sigma
        else:  # tabledist grows with the entry, so the smallest entry gives the shortest delay
            low = tabledist(mu, sigma, int(np.argmin(self.table)), self.table)
        return min(max(0, low), MAX_DELAY_NS) / 1e6


class _TcDelayProcess(DelayProcess):
    def __init__(self, model: TcDelay):
        self.mu = round(model.delay_ms * 1e6)
        self.sigma = round(model.jitter_ms * 1e6)
        self.table = model.table
        self.correlation_pct = model.correlation_pct
        self.source: CRandom | None = None  # made at the first draw, from the link's generator

    def sample_ns(self, rng: np.random.Generator) -> int:
        if self.sigma == 0:
            return min(self.mu, MAX_DELAY_NS)
        if self.source is None:
            self.source = CRandom(self.correlation_pct, rng)
        return min(max(0, tabledist(self.mu, self.sigma, self.source.next(rng), self.table)), MAX_DELAY_NS)

    def sample(self, rng: np.random.Generator) -> float:
        return self.sample_ns(rng) / 1e9


@dataclass(frozen=True)
class TcRandomLoss(LossModel):
    """`loss random P [CORRELATION]`: each packet lost when P >= the next correlated draw."""

    kind: ClassVar[str] = "tc_random"
    p_pct: float = 0.0
    correlation_pct: float = 0.0

    def check(self) -> None:
        _check_pct(self, "p_pct", "correlation_pct")

    def start(self) -> LossProcess:
        return _TcRandomLossProcess(self)


class _TcRandomLossProcess(LossProcess):
    def __init__(self, model: TcRandomLoss):
        self.p = percent_u32(model.p_pct)
        self.correlation_pct = model.correlation_pct
        self.source: CRandom | None = None

    def lost(self, rng: np.random.Generator) -> bool:
        if self.source is None:
            self.source = CRandom(self.correlation_pct, rng)
        return happens(self.p, self.source, rng)


@dataclass(frozen=True)
class TcStateLoss(LossModel):
    """`loss state P13 [P31 [P32 [P23 [P14]]]]`: the 4-state Markov chain of NetemCLG.

    States: 1 good (gap), 2 good within a burst, 3 lost in a burst, 4 lost alone. From 1 to 3
    with p13 and to 4 with p14; from 2 to 3 with p23; from 3 to 2 with p32 and to 1 with p31;
    from 4 always back to 1. A packet is lost when the chain moves into (or stays in) 3 or 4.
    tc's defaults: p31 = 100 - p13, p32 = 0, p23 = 100, p14 = 0."""

    kind: ClassVar[str] = "tc_state"
    p13_pct: float = 0.0
    p31_pct: float = 100.0
    p32_pct: float = 0.0
    p23_pct: float = 100.0
    p14_pct: float = 0.0

    def check(self) -> None:
        _check_pct(self, "p13_pct", "p31_pct", "p32_pct", "p23_pct", "p14_pct")
        require(self.p13_pct + self.p14_pct <= 100.0, "p14_pct", "p13 + p14 must be at most 100 %")
        require(self.p31_pct + self.p32_pct <= 100.0, "p32_pct", "p31 + p32 must be at most 100 %")

    def transitions(self) -> np.ndarray:
        """The chain's transition matrix over states 1-4 (for the closed forms in tests)."""
        p13, p31, p32, p23, p14 = (x / 100 for x in (self.p13_pct, self.p31_pct, self.p32_pct,
                                                     self.p23_pct, self.p14_pct))
        return np.array([[1 - p13 - p14, 0, p13, p14], [0, 1 - p23, p23, 0],
                         [p31, p32, 1 - p31 - p32, 0], [1, 0, 0, 0]])

    def start(self) -> LossProcess:
        return _TcStateProcess(self)


class _TcStateProcess(LossProcess):
    def __init__(self, m: TcStateLoss):
        self.a1, self.a2, self.a3, self.a4, self.a5 = (
            percent_u32(x) for x in (m.p13_pct, m.p31_pct, m.p32_pct, m.p14_pct, m.p23_pct))
        self.state = 1

    def lost(self, rng: np.random.Generator) -> bool:
        # sch_netem.c's loss_4state: one draw, compared with the cumulative probabilities.
        rnd = draw_u32(rng)
        s = self.state
        if s == 1:
            if rnd < self.a4:
                self.state = 4
                return True
            if self.a4 < rnd < self.a1 + self.a4:
                self.state = 3
                return True
        elif s == 2:
            if rnd < self.a5:
                self.state = 3
                return True
        elif s == 3:
            if rnd < self.a3:
                self.state = 2
            elif self.a3 < rnd < self.a2 + self.a3:
                self.state = 1
            elif self.a2 + self.a3 < rnd:
                return True
        else:
            self.state = 1
        return False


@dataclass(frozen=True)
class TcGemodelLoss(LossModel):
    """`loss gemodel P [R [1-H [1-K]]]`: Gilbert-Elliott as tc-netem runs it.

    p: good -> bad; r: bad -> good; one_minus_h: loss in the bad state; one_minus_k: loss in
    the good state. tc's defaults: r = 100 - p, 1-h = 100 (every packet in the bad state is
    lost: Gilbert's model), 1-k = 0. As in the kernel, the chain moves first, and then the
    packet is lost with the loss probability of the state the chain was in *before* the move
    (docs/netem.md); telemu's own `gilbert_elliott` decides in the new state."""

    kind: ClassVar[str] = "tc_gemodel"
    p_pct: float = 1.0
    r_pct: float = 99.0
    one_minus_h_pct: float = 100.0
    one_minus_k_pct: float = 0.0

    def check(self) -> None:
        _check_pct(self, "p_pct", "r_pct", "one_minus_h_pct", "one_minus_k_pct")

    def start(self) -> LossProcess:
        return _TcGemodelProcess(self)


class _TcGemodelProcess(LossProcess):
    def __init__(self, m: TcGemodelLoss):
        self.a1, self.a2 = percent_u32(m.p_pct), percent_u32(m.r_pct)
        # tc sends h = UINT32_MAX - (1-h); the kernel loses in the bad state when draw > h.
        self.a3 = (1 << 32) - 1 - percent_u32(m.one_minus_h_pct)
        self.a4 = percent_u32(m.one_minus_k_pct)
        self.bad = False

    def lost(self, rng: np.random.Generator) -> bool:
        if not self.bad:
            if draw_u32(rng) < self.a1:
                self.bad = True
            return draw_u32(rng) < self.a4
        if draw_u32(rng) < self.a2:
            self.bad = False
        return draw_u32(rng) > self.a3

