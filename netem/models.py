"""Impairment models (docs/netem.md): small classes, registered by `kind`, one job each.

A delay model draws one packet's delay in seconds; a loss model says whether
one packet is lost. Each is a frozen config dataclass; its draw is written
once, compiled (common/jit.py), as its branch of `draw_delay_s` or
`draw_lost`, from the numbers the class gives (`numbers()`), with what it
remembers between packets (a trace's position, Gilbert-Elliott's state) in
the link's record (netem/link.py). Every draw takes the direction's seeded
numpy Generator, so the same seed gives the same fates. Adding a model is
adding a class and its branch here. tc-netem's own models
(netem/tc_models.py) draw in Python, with tc's semantics only.

Every accepted value is one netem can run: delays are bounded by
MAX_DELAY_MS, and a heavy-tailed draw beyond it is clamped to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import ClassVar, NamedTuple

import numpy as np

from telemu.common.jit import inline
from telemu.common.schema import Tagged, require, require_in
from telemu.common.tables import read_numbers_for

MAX_DELAY_MS = 600_000.0
"""Ten minutes: no delay, drawn or configured, is longer."""
MAX_DELAY_S = MAX_DELAY_MS / 1000.0
MAX_DELAY_NS = round(MAX_DELAY_MS * 1e6)

IN_PYTHON = -1
"""The code of a model that draws in Python (tc-netem's, netem/tc_models.py): `start()` gives its process."""
CONSTANT, UNIFORM, NORMAL, PARETO, TRACE = range(5)
"""The delay models' codes, as `draw_delay_s` tells them apart."""
BERNOULLI, GILBERT_ELLIOTT = range(2)
"""The loss models' codes, as `draw_lost` tells them apart."""
NO_TRACE = np.zeros(1)


class DelayNumbers(NamedTuple):
    """A delay model as `draw_delay_s` takes it: its code, up to three numbers, and a trace."""

    code: int
    a: float
    b: float
    c: float
    trace_ms: np.ndarray


class LossNumbers(NamedTuple):
    """A loss model as `draw_lost` takes it: its code and up to four probabilities."""

    code: int
    p: float
    r: float
    h: float
    k: float


class DelayProcess:
    """A delay model that draws in Python (tc-netem's): one per direction, from `start()`."""

    def sample(self, rng: np.random.Generator) -> float:
        """One packet's delay, s."""
        raise NotImplementedError


class DelayModel(Tagged):
    registry: ClassVar[dict[str, type]] = {}
    code: ClassVar[int] = IN_PYTHON

    def numbers(self) -> DelayNumbers:
        """The model as `draw_delay_s` takes it."""
        return DelayNumbers(self.code, 0.0, 0.0, 0.0, NO_TRACE)

    def start(self) -> DelayProcess:
        """A model of code IN_PYTHON: a fresh process drawing its delays, for one direction."""
        raise NotImplementedError(f"the {self.kind!r} delay is drawn by draw_delay_s")

    def floor_ms(self) -> float:
        """No delay this model draws is shorter (the real-time shell reads arrivals this late)."""
        return 0.0


@dataclass(frozen=True)
class ConstantDelay(DelayModel):
    kind: ClassVar[str] = "constant"
    code: ClassVar[int] = CONSTANT
    delay_ms: float = 100.0

    def check(self) -> None:
        require_in(self, "delay_ms", 0, MAX_DELAY_MS, "ms")

    def numbers(self) -> DelayNumbers:
        return DelayNumbers(CONSTANT, self.delay_ms, 0.0, 0.0, NO_TRACE)

    def floor_ms(self) -> float:
        return self.delay_ms


@dataclass(frozen=True)
class UniformDelay(DelayModel):
    """U[min_ms, max_ms]: the paper's 100-400 ms by default."""

    kind: ClassVar[str] = "uniform"
    code: ClassVar[int] = UNIFORM
    min_ms: float = 100.0
    max_ms: float = 400.0

    def check(self) -> None:
        require_in(self, "min_ms", 0, MAX_DELAY_MS, "ms")
        require_in(self, "max_ms", self.min_ms, MAX_DELAY_MS, "ms (from min_ms)")

    def numbers(self) -> DelayNumbers:
        return DelayNumbers(UNIFORM, self.min_ms, self.max_ms, 0.0, NO_TRACE)

    def floor_ms(self) -> float:
        return self.min_ms


@dataclass(frozen=True)
class NormalDelay(DelayModel):
    """N(mean_ms, std_ms) truncated at 0: negative draws are drawn again."""

    kind: ClassVar[str] = "normal"
    code: ClassVar[int] = NORMAL
    mean_ms: float = 250.0
    std_ms: float = 50.0

    def check(self) -> None:
        require_in(self, "std_ms", 0, MAX_DELAY_MS, "ms")
        require(self.mean_ms <= MAX_DELAY_MS, "mean_ms", f"must be <= {MAX_DELAY_MS:g} ms")
        # Truncation by redrawing needs a fair chance of a positive draw.
        require(self.mean_ms > -2 * self.std_ms, "mean_ms", "must be > -2 std_ms")

    def numbers(self) -> DelayNumbers:
        return DelayNumbers(NORMAL, self.mean_ms, self.std_ms, 0.0, NO_TRACE)


@dataclass(frozen=True)
class ParetoDelay(DelayModel):
    """Pareto with minimum `scale_ms` and tail index `shape`: heavy-tailed spikes.
    P(d > x) = (scale_ms / x)^shape for x >= scale_ms; capped at `max_ms` when set, and always
    at MAX_DELAY_MS."""

    kind: ClassVar[str] = "pareto"
    code: ClassVar[int] = PARETO
    scale_ms: float = 100.0
    shape: float = 2.0
    max_ms: float = 0.0
    """0: no cap."""

    def check(self) -> None:
        require(0 < self.scale_ms <= MAX_DELAY_MS, "scale_ms", f"must be in (0, {MAX_DELAY_MS:g}] ms")
        require_in(self, "shape", 0.1, 100)
        require(self.max_ms == 0 or self.scale_ms <= self.max_ms <= MAX_DELAY_MS, "max_ms",
                f"must be 0 (no cap) or in [scale_ms, {MAX_DELAY_MS:g}] ms")

    def numbers(self) -> DelayNumbers:
        return DelayNumbers(PARETO, self.scale_ms, self.shape, self.max_ms or MAX_DELAY_MS, NO_TRACE)

    def floor_ms(self) -> float:
        return self.scale_ms


@dataclass(frozen=True)
class TraceDelay(DelayModel):
    """Delays replayed from a file, one per packet in order, cycling: one value in ms per
    line (or the first column of a CSV; lines starting with # and a header are skipped)."""

    kind: ClassVar[str] = "trace"
    code: ClassVar[int] = TRACE
    path: str = ""

    def check(self) -> None:
        require(len(self.values_ms) > 0, "path", "holds no delays")
        require(min(self.values_ms) >= 0 and max(self.values_ms) <= MAX_DELAY_MS, "path",
                f"holds a delay outside [0, {MAX_DELAY_MS:g}] ms")

    @cached_property
    def values_ms(self) -> tuple[float, ...]:
        return tuple(row[0] for row in read_numbers_for("path", self.path, 1))

    def numbers(self) -> DelayNumbers:
        return DelayNumbers(TRACE, 0.0, 0.0, 0.0, np.array(self.values_ms, dtype=float))

    def floor_ms(self) -> float:
        return min(self.values_ms)


class LossProcess:
    """A loss model that decides in Python (tc-netem's): one per direction, from `start()`."""

    def lost(self, rng: np.random.Generator) -> bool:
        raise NotImplementedError


class LossModel(Tagged):
    registry: ClassVar[dict[str, type]] = {}
    code: ClassVar[int] = IN_PYTHON

    def numbers(self) -> LossNumbers:
        """The model as `draw_lost` takes it."""
        return LossNumbers(self.code, 0.0, 0.0, 0.0, 1.0)

    def start(self) -> LossProcess:
        """A model of code IN_PYTHON: a fresh process with its state, for one direction."""
        raise NotImplementedError(f"the {self.kind!r} loss is decided by draw_lost")


@dataclass(frozen=True)
class BernoulliLoss(LossModel):
    """Each packet lost independently with probability p."""

    kind: ClassVar[str] = "bernoulli"
    code: ClassVar[int] = BERNOULLI
    p: float = 0.0

    def check(self) -> None:
        require(0.0 <= self.p <= 1.0, "p", "must be in [0, 1]")

    def numbers(self) -> LossNumbers:
        return LossNumbers(BERNOULLI, self.p, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class GilbertElliottLoss(LossModel):
    """Bursty loss from a two-state chain, with netem's `gemodel` parameters.

    p = P(good -> bad) and r = P(bad -> good) per packet; a packet gets through
    with probability h in the bad state and k in the good one. The defaults
    (h = 0, k = 1) are Gilbert's model: every packet in the bad state is lost,
    in bursts of mean length 1/r. Mean loss = (p (1 - h) + r (1 - k)) / (p + r).
    """

    kind: ClassVar[str] = "gilbert_elliott"
    code: ClassVar[int] = GILBERT_ELLIOTT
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

    def numbers(self) -> LossNumbers:
        return LossNumbers(GILBERT_ELLIOTT, self.p, self.r, self.h, self.k)


@inline
def draw_delay_s(rng, delay, state):
    """One packet's delay, s, from the model `delay` (DelayNumbers); a trace's position is
    state.trace_at (the link's record, netem/link.py)."""
    code = delay.code
    if code == CONSTANT:
        return delay.a / 1000.0
    if code == UNIFORM:
        return (delay.a + (delay.b - delay.a) * rng.random()) / 1000.0
    if code == NORMAL:  # truncated at 0: negative draws are drawn again
        while True:
            x = rng.normal(delay.a, delay.b)
            if x >= 0:
                return min(x, MAX_DELAY_MS) / 1000.0
    if code == PARETO:
        # (1 - U)^(-1/shape) can overflow for a small shape: cap it before it can.
        x = delay.a * min((1.0 - rng.random()) ** (-1.0 / delay.b), MAX_DELAY_MS / delay.a)
        return min(x, delay.c) / 1000.0
    d = delay.trace_ms[state.trace_at] / 1000.0  # TRACE: in order, cycling
    state.trace_at = (state.trace_at + 1) % len(delay.trace_ms)
    return d


@inline
def draw_lost(rng, loss, state):
    """Whether one packet is lost, by the model `loss` (LossNumbers); Gilbert-Elliott's state is
    state.bad (the link's record)."""
    if loss.code == BERNOULLI:
        return rng.random() < loss.p
    # Gilbert-Elliott: move first, then let the new state decide this packet.
    if state.bad:
        state.bad = rng.random() >= loss.r
    else:
        state.bad = rng.random() < loss.p
    return rng.random() >= (loss.h if state.bad else loss.k)
