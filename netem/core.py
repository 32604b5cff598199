"""The netem core: one impaired direction, sans-I/O (SPEC §8).

As in Linux netem, each packet is timestamped on the way in
(release = arrival + delay) and kept in a queue ordered by release time.
`allow` lets packets overtake one another; `fifo` holds a packet until
every earlier one has been released. The caller passes the clock in and
sends whatever `release_due` returns; nothing here reads a clock.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Literal

import numpy as np

from common.codec import peek_seq
from netem.models import BernoulliLoss, DelayModel, LossModel, UniformDelay


@dataclass(frozen=True)
class LinkConfig:
    """One direction's impairments."""

    delay: DelayModel = UniformDelay()
    loss: LossModel = BernoulliLoss()
    reorder: Literal["allow", "fifo"] = "allow"
    seed: int | None = None
    """Generator seed; derived from the run seed when not given."""


@dataclass
class LinkStats:
    received: int = 0
    delivered: int = 0
    lost: int = 0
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


DELIVERED = "delivered"
LOST = "lost"
UNDELIVERED = "undelivered"
"""Still queued when netem stopped."""

Fate = tuple[int, int, int, int, int, str]
"""(packet index, packet seq, arrival ns, scheduled release ns, actual release ns, outcome);
release times are -1 for a lost packet."""


class Link:
    def __init__(self, config: LinkConfig, seed: int):
        self.config = config
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._loss = config.loss.start()
        self._queue: list[tuple[int, int, int, int, bytes]] = []
        self._count = 0
        self._last_scheduled = -(1 << 62)
        self._newest_released = -1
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
        if self._loss.lost(rng):
            st.lost += 1
            self.fates.append((n, seq, now_ns, -1, -1, LOST))
            return
        release = now_ns + round(self.config.delay.sample(rng) * 1e9)
        if self.config.reorder == "fifo" and release < self._last_scheduled:
            release = self._last_scheduled
        self._last_scheduled = max(self._last_scheduled, release)
        heapq.heappush(self._queue, (release, n, seq, now_ns, datagram))
        st.queued = len(self._queue)

    def next_release_ns(self) -> int | None:
        return self._queue[0][0] if self._queue else None

    def release_due(self, now_ns: int) -> list[bytes]:
        """Every packet due by now_ns, in release order."""
        queue = self._queue
        out = []
        st = self.stats
        while queue and queue[0][0] <= now_ns:
            release, n, seq, arrival, datagram = heapq.heappop(queue)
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
            self.fates.append((n, seq, arrival, release, now_ns, DELIVERED))
        st.queued = len(queue)
        return out

    def abandon_queued(self) -> None:
        """Record every packet still queued as undelivered, and forget it (netem is stopping)."""
        for release, n, seq, arrival, _ in sorted(self._queue):
            self.fates.append((n, seq, arrival, release, -1, UNDELIVERED))
        self._queue.clear()
        self.stats.queued = 0
