"""Impairment models (docs/netem.md): small classes, registered by `kind`, one job each.

A delay model draws one packet's delay in seconds; a loss model says whether
one packet is lost. Each is a frozen config dataclass whose `start()` gives
the per-direction process that draws: stateless models are their own
process, stateful ones (a trace's position, Gilbert-Elliott's state) return
a fresh object. Every draw takes the direction's seeded numpy Generator, so
the same seed gives the same fates. Adding a model is adding a class here.

Every accepted value is one netem can run: delays are bounded by
MAX_DELAY_MS, and a heavy-tailed draw beyond it is clamped to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar

import numpy as np

from telemu.common.schema import Tagged, require, require_in
from telemu.common.tables import read_numbers_for

MAX_DELAY_MS = 600_000.0
"""Ten minutes: no delay, drawn or configured, is longer."""
MAX_DELAY_S = MAX_DELAY_MS / 1000.0
MAX_DELAY_NS = round(MAX_DELAY_MS * 1e6)


class Memory:
    """What a model's process remembers between packets (none, by default)."""

    def remembered(self) -> int:
        """What the process remembers between packets, as one int, as the compiled path keeps
        it (netem/compiled.py); 0 for a model that remembers nothing."""
        return 0

    def restore(self, remembered: int) -> None:
        """Carry on from `remembered` (netem's compiled loop handing a link over, netem/link.py)."""
        if remembered != 0:
            raise ValueError(f"{type(self).__name__} remembers nothing, not {remembered}")


class DelayProcess(Memory):
    def sample(self, rng: np.random.Generator) -> float:
        """One packet's delay, s."""
        raise NotImplementedError


class DelayModel(Tagged):
    registry: ClassVar[dict[str, type]] = {}

    def start(self) -> DelayProcess:
        """A fresh process drawing this model's delays, for one direction."""
        return self  # type: ignore[return-value]  # stateless models draw themselves

    def floor_ms(self) -> float:
        """No delay this model draws is shorter (the real-time shell reads arrivals this late)."""
        return 0.0


@dataclass(frozen=True)
class ConstantDelay(DelayModel, DelayProcess):
    kind: ClassVar[str] = "constant"
    delay_ms: float = 100.0

    def check(self) -> None:
        require_in(self, "delay_ms", 0, MAX_DELAY_MS, "ms")

    def sample(self, rng: np.random.Generator) -> float:
        return self.delay_ms / 1000.0

    def floor_ms(self) -> float:
        return self.delay_ms


@dataclass(frozen=True)
class UniformDelay(DelayModel, DelayProcess):
    """U[min_ms, max_ms]: the paper's 100-400 ms by default."""

    kind: ClassVar[str] = "uniform"
    min_ms: float = 100.0
    max_ms: float = 400.0

    def check(self) -> None:
        require_in(self, "min_ms", 0, MAX_DELAY_MS, "ms")
        require_in(self, "max_ms", self.min_ms, MAX_DELAY_MS, "ms (from min_ms)")

    def sample(self, rng: np.random.Generator) -> float:
        return (self.min_ms + (self.max_ms - self.min_ms) * rng.random()) / 1000.0

    def floor_ms(self) -> float:
        return self.min_ms


@dataclass(frozen=True)
class NormalDelay(DelayModel, DelayProcess):
    """N(mean_ms, std_ms) truncated at 0: negative draws are drawn again."""

    kind: ClassVar[str] = "normal"
    mean_ms: float = 250.0
    std_ms: float = 50.0

    def check(self) -> None:
        require_in(self, "std_ms", 0, MAX_DELAY_MS, "ms")
        require(self.mean_ms <= MAX_DELAY_MS, "mean_ms", f"must be <= {MAX_DELAY_MS:g} ms")
        # Truncation by redrawing needs a fair chance of a positive draw.
        require(self.mean_ms > -2 * self.std_ms, "mean_ms", "must be > -2 std_ms")

    def sample(self, rng: np.random.Generator) -> float:
        while True:
            d = rng.normal(self.mean_ms, self.std_ms)
            if d >= 0:
                return min(d, MAX_DELAY_MS) / 1000.0


@dataclass(frozen=True)
class ParetoDelay(DelayModel, DelayProcess):
    """Pareto with minimum `scale_ms` and tail index `shape`: heavy-tailed spikes.
    P(d > x) = (scale_ms / x)^shape for x >= scale_ms; capped at `max_ms` when set, and always
    at MAX_DELAY_MS."""

    kind: ClassVar[str] = "pareto"
    scale_ms: float = 100.0
    shape: float = 2.0
    max_ms: float = 0.0
    """0: no cap."""

    def check(self) -> None:
        require(0 < self.scale_ms <= MAX_DELAY_MS, "scale_ms", f"must be in (0, {MAX_DELAY_MS:g}] ms")
        require_in(self, "shape", 0.1, 100)
        require(self.max_ms == 0 or self.scale_ms <= self.max_ms <= MAX_DELAY_MS, "max_ms",
                f"must be 0 (no cap) or in [scale_ms, {MAX_DELAY_MS:g}] ms")

    def sample(self, rng: np.random.Generator) -> float:
        # (1 - U)^(-1/shape) can overflow for a small shape: cap it before it can.
        d = self.scale_ms * min((1.0 - rng.random()) ** (-1.0 / self.shape), MAX_DELAY_MS / self.scale_ms)
        return min(d, self.max_ms or MAX_DELAY_MS) / 1000.0

    def floor_ms(self) -> float:
        return self.scale_ms


@dataclass(frozen=True)
class TraceDelay(DelayModel):
    """Delays replayed from a file, one per packet in order, cycling: one value in ms per
    line (or the first column of a CSV; lines starting with # and a header are skipped)."""

    kind: ClassVar[str] = "trace"
    path: str = ""

    def check(self) -> None:
        require(len(self.values_ms) > 0, "path", "holds no delays")
        require(min(self.values_ms) >= 0 and max(self.values_ms) <= MAX_DELAY_MS, "path",
                f"holds a delay outside [0, {MAX_DELAY_MS:g}] ms")

    @cached_property
    def values_ms(self) -> tuple[float, ...]:
        return tuple(row[0] for row in read_numbers_for("path", self.path, 1))

    def start(self) -> DelayProcess:
        return _TraceProcess(self.values_ms)

    def floor_ms(self) -> float:
        return min(self.values_ms)


class _TraceProcess(DelayProcess):
    def __init__(self, values_ms: tuple[float, ...]):
        self._values = values_ms
        self._next = 0

    def sample(self, rng: np.random.Generator) -> float:
        d = self._values[self._next]
        self._next = (self._next + 1) % len(self._values)
        return d / 1000.0

    def remembered(self) -> int:
        return self._next  # the next value's index

    def restore(self, remembered: int) -> None:
        self._next = remembered % len(self._values)


class LossProcess(Memory):
    def lost(self, rng: np.random.Generator) -> bool:
        raise NotImplementedError


class LossModel(Tagged):
    registry: ClassVar[dict[str, type]] = {}

    def start(self) -> LossProcess:
        """A fresh process with this model's state, for one direction."""
        return self  # type: ignore[return-value]  # stateless models decide themselves


@dataclass(frozen=True)
class BernoulliLoss(LossModel, LossProcess):
    """Each packet lost independently with probability p."""

    kind: ClassVar[str] = "bernoulli"
    p: float = 0.0

    def check(self) -> None:
        require(0.0 <= self.p <= 1.0, "p", "must be in [0, 1]")

    def lost(self, rng: np.random.Generator) -> bool:
        return rng.random() < self.p


@dataclass(frozen=True)
class GilbertElliottLoss(LossModel):
    """Bursty loss from a two-state chain, with netem's `gemodel` parameters.

    p = P(good -> bad) and r = P(bad -> good) per packet; a packet gets through
    with probability h in the bad state and k in the good one. The defaults
    (h = 0, k = 1) are Gilbert's model: every packet in the bad state is lost,
    in bursts of mean length 1/r. Mean loss = (p (1 - h) + r (1 - k)) / (p + r).
    """

    kind: ClassVar[str] = "gilbert_elliott"
    p: float = 0.01
    r: float = 0.3
    h: float = 0.0
    k: float = 1.0

    def check(self) -> None:
        for name in ("p", "r", "h", "k"):
            require(0.0 <= getattr(self, name) <= 1.0, name, "must be in [0, 1]")
        require(self.p + self.r > 0, "r", "p and r cannot both be 0")

    @property
    def mean_loss(self) -> float:
        return (self.p * (1 - self.h) + self.r * (1 - self.k)) / (self.p + self.r)

    def start(self) -> LossProcess:
        return _GilbertElliottProcess(self)


class _GilbertElliottProcess(LossProcess):
    def __init__(self, model: GilbertElliottLoss):
        self.model = model
        self.bad = False

    def lost(self, rng: np.random.Generator) -> bool:
        m = self.model
        # Move first, then let the new state decide this packet.
        self.bad = (rng.random() >= m.r) if self.bad else (rng.random() < m.p)
        return rng.random() >= (m.h if self.bad else m.k)

    def remembered(self) -> int:
        return int(self.bad)

    def restore(self, remembered: int) -> None:
        self.bad = bool(remembered)
