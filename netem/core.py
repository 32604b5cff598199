"""The netem core: one impaired direction, sans-I/O (SPEC §8).

As in Linux netem, each packet is timestamped on the way in
(release = arrival + delay) and kept in a queue ordered by release time.
`allow` lets packets overtake one another; `fifo` holds a packet until
every earlier one has been released. The caller passes the clock in and
sends whatever `release_due` returns; nothing here reads a clock.
"""

from __future__ import annotations

import dataclasses
import heapq
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from common.codec import peek_seq
from common.schema import require
from netem.models import BernoulliLoss, DelayModel, LossModel, UniformDelay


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
        require(self.rate_kbps >= 0, "rate_kbps", "must be >= 0 (0: no limit)")
        require(self.queue_limit >= 1, "queue_limit", "must be >= 1")


@dataclass
class LinkStats:
    received: int = 0
    delivered: int = 0
    """Packets released, copies included."""
    lost: int = 0
    duplicated: int = 0
    corrupted: int = 0
    dropped: int = 0
    """Tail drops at the rate-limited bottleneck."""
    reordered: int = 0
    """Packets released after a packet that arrived later."""
    queued: int = 0
    last_delay_ms: float = 0.0
    min_delay_ms: float = 0.0
    """Over delivered packets; 0 until the first delivery."""
    max_delay_ms: float = 0.0
    sum_delay_ms: float = 0.0

    @property
    def mean_delay_ms(self) -> float:
        return self.sum_delay_ms / self.delivered if self.delivered else 0.0

    def as_dict(self) -> dict[str, float]:
        """Every count, and the mean delay, for JSON and telemetry."""
        return {**dataclasses.asdict(self), "mean_delay_ms": self.mean_delay_ms}


DELIVERED = "delivered"
DUPLICATE = "duplicate"
"""The extra copy of a duplicated packet, delivered."""
CORRUPTED = "corrupted"
"""Delivered with one bit flipped."""
LOST = "lost"
DROPPED = "dropped"
"""Dropped at the full bottleneck queue."""
UNDELIVERED = "undelivered"
"""Still queued when netem stopped."""
RELEASED = (DELIVERED, DUPLICATE, CORRUPTED)

Fate = tuple[int, int, int, int, int, str]
"""(packet index, packet seq, arrival ns, scheduled release ns, actual release ns, outcome);
release times are -1 for a packet that was not released."""


def flip_bit(data: bytes, rng: np.random.Generator) -> bytes:
    """`data` with one uniformly chosen bit flipped."""
    bit = int(rng.integers(len(data) * 8))
    out = bytearray(data)
    out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


class Link:
    def __init__(self, config: LinkConfig, seed: int):
        self.config = config
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._loss = config.loss.start()
        self._delay = config.delay.start()
        self._last_delay_s: float | None = None
        self._queue: list[tuple[int, int, int, int, int, bytes, str]] = []
        self._count = 0
        self._order = 0
        self._last_scheduled = -(1 << 62)
        self._newest_released = -1
        self._bottleneck_free_ns = 0
        self._bottleneck: deque[int] = deque()
        """When each packet at the bottleneck finishes transmission, ns."""
        self.stats = LinkStats()
        self.fates: list[Fate] = []
        """Every packet's fate, in decision order; the owner drains it."""

    def submit(self, datagram: bytes, now_ns: int) -> None:
        """A packet arrives at netem at now_ns."""
        n = self._count
        self._count += 1
        st = self.stats
        st.received += 1
        seq = peek_seq(datagram)
        rng = self.rng
        cfg = self.config
        if self._loss.lost(rng):
            st.lost += 1
            self.fates.append((n, seq, now_ns, -1, -1, LOST))
            return
        copies = (DELIVERED, DUPLICATE) if cfg.duplicate and rng.random() < cfg.duplicate else (DELIVERED,)
        for outcome in copies:
            if outcome is DUPLICATE:
                st.duplicated += 1
            data = datagram
            if cfg.corrupt and rng.random() < cfg.corrupt:
                data = flip_bit(datagram, rng)
                outcome = CORRUPTED
                st.corrupted += 1
            departs = self._through_bottleneck(len(data), now_ns) if cfg.rate_kbps else now_ns
            if departs is None:
                st.dropped += 1
                self.fates.append((n, seq, now_ns, -1, -1, DROPPED))
                continue
            release = departs + round(self._next_delay_s(rng) * 1e9)
            if cfg.reorder == "fifo" and release < self._last_scheduled:
                release = self._last_scheduled
            self._last_scheduled = max(self._last_scheduled, release)
            self._order += 1
            heapq.heappush(self._queue, (release, self._order, n, seq, now_ns, data, outcome))
        st.queued = len(self._queue)

    def _next_delay_s(self, rng: np.random.Generator) -> float:
        d = self._delay.sample(rng)
        rho = self.config.delay_correlation
        if rho and self._last_delay_s is not None:
            d = rho * self._last_delay_s + (1.0 - rho) * d
        self._last_delay_s = d
        return d

    def _through_bottleneck(self, size: int, now_ns: int) -> int | None:
        """When a packet of `size` bytes leaves the bottleneck, or None if its queue is full."""
        waiting = self._bottleneck
        while waiting and waiting[0] <= now_ns:
            waiting.popleft()
        if len(waiting) >= self.config.queue_limit:
            return None
        start = max(now_ns, self._bottleneck_free_ns)
        self._bottleneck_free_ns = start + round(size * 8 / (self.config.rate_kbps * 1e3) * 1e9)
        waiting.append(self._bottleneck_free_ns)
        return self._bottleneck_free_ns

    def next_release_ns(self) -> int | None:
        return self._queue[0][0] if self._queue else None

    def release_due(self, now_ns: int) -> list[bytes]:
        """Every packet due by now_ns, in release order."""
        queue = self._queue
        out = []
        st = self.stats
        while queue and queue[0][0] <= now_ns:
            release, _, n, seq, arrival, datagram, outcome = heapq.heappop(queue)
            out.append(datagram)
            if n < self._newest_released:
                st.reordered += 1
            else:
                self._newest_released = n
            delay_ms = (now_ns - arrival) / 1e6
            st.delivered += 1
            st.last_delay_ms = delay_ms
            st.sum_delay_ms += delay_ms
            if st.delivered == 1 or delay_ms < st.min_delay_ms:
                st.min_delay_ms = delay_ms
            if delay_ms > st.max_delay_ms:
                st.max_delay_ms = delay_ms
            self.fates.append((n, seq, arrival, release, now_ns, outcome))
        st.queued = len(queue)
        return out

    def abandon_queued(self) -> None:
        """Record every packet still queued as undelivered, and forget it (netem is stopping)."""
        for release, _, n, seq, arrival, _, _ in sorted(self._queue):
            self.fates.append((n, seq, arrival, release, -1, UNDELIVERED))
        self._queue.clear()
        self.stats.queued = 0

    def reconfigure(self, config: LinkConfig) -> None:
        """Apply a new, already validated config to packets arriving from now on.

        Packets already queued keep their scheduled times; the generator and
        its seed carry on. A model whose config did not change keeps its
        state (a trace's position, Gilbert-Elliott's state).
        """
        if config.loss != self.config.loss:
            self._loss = config.loss.start()
        if config.delay != self.config.delay:
            self._delay = config.delay.start()
            self._last_delay_s = None
        self.config = config
