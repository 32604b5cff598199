"""Impairment models (SPEC §8): small classes, registered by `kind`, one job each.

A delay model draws one packet's delay in seconds; a loss model says whether
one packet is lost. Both take the direction's seeded numpy Generator as an
argument, so the same seed gives the same fates. Adding a model is adding a
class here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from common.schema import Tagged, require


class DelayModel(Tagged):
    registry: ClassVar[dict[str, type]] = {}

    def sample(self, rng: np.random.Generator) -> float:
        """One packet's delay, s."""
        raise NotImplementedError

    @property
    def max_s(self) -> float:
        """An upper bound on the delay (s), or inf."""
        return float("inf")


@dataclass(frozen=True)
class ConstantDelay(DelayModel):
    kind: ClassVar[str] = "constant"
    delay_ms: float = 100.0

    def check(self) -> None:
        require(self.delay_ms >= 0, "delay_ms", "must be >= 0")

    def sample(self, rng: np.random.Generator) -> float:
        return self.delay_ms / 1000.0

    @property
    def max_s(self) -> float:
        return self.delay_ms / 1000.0


@dataclass(frozen=True)
class UniformDelay(DelayModel):
    """U[min_ms, max_ms]: the paper's 100-400 ms by default."""

    kind: ClassVar[str] = "uniform"
    min_ms: float = 100.0
    max_ms: float = 400.0

    def check(self) -> None:
        require(self.min_ms >= 0, "min_ms", "must be >= 0")
        require(self.max_ms >= self.min_ms, "max_ms", f"must be >= min_ms ({self.min_ms})")

    def sample(self, rng: np.random.Generator) -> float:
        return (self.min_ms + (self.max_ms - self.min_ms) * rng.random()) / 1000.0

    @property
    def max_s(self) -> float:
        return self.max_ms / 1000.0


class LossModel(Tagged):
    registry: ClassVar[dict[str, type]] = {}

    def start(self) -> "LossProcess":
        """A fresh process with this model's state, for one direction."""
        raise NotImplementedError


class LossProcess:
    def lost(self, rng: np.random.Generator) -> bool:
        raise NotImplementedError


@dataclass(frozen=True)
class BernoulliLoss(LossModel, LossProcess):
    """Each packet lost independently with probability p; stateless, so its own process."""

    kind: ClassVar[str] = "bernoulli"
    p: float = 0.0

    def check(self) -> None:
        require(0.0 <= self.p <= 1.0, "p", "must be in [0, 1]")

    def start(self) -> "BernoulliLoss":
        return self

    def lost(self, rng: np.random.Generator) -> bool:
        return rng.random() < self.p
