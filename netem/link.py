"""One impaired direction of netem, sans-I/O (docs/netem.md).

As in Linux netem, each packet is timestamped on the way in
(release = arrival + delay) and kept in a queue ordered by release time.
`allow` lets packets overtake one another; `fifo` holds a packet until
every earlier one has been released. The caller passes the clock in and
sends whatever `release_due` returns; nothing here reads a clock. The
pair of directions and their routing is `netem.pair.NetemPair`.
"""

from __future__ import annotations

import bisect
import dataclasses
import enum
import heapq
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from telemu.common.codec import peek_seq
from telemu.netem.config import LinkConfig
from telemu.netem.models import MAX_DELAY_NS
from telemu.netem.tc_link import TcPath

MAX_IN_FLIGHT = 100_000
"""Packets held per direction at most (bottleneck and delay queue together); more are dropped."""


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


class Outcome(enum.StrEnum):
    """What became of one packet in netem (the outcome column of netem.csv)."""

    DELIVERED = "delivered"
    EXTRA_COPY = "duplicate"
    """The extra copy of a duplicated packet, delivered."""
    CORRUPTED = "corrupted"
    """Delivered with one bit flipped."""
    LOST = "lost"
    DROPPED = "dropped"
    """Dropped at the full bottleneck queue, or beyond MAX_IN_FLIGHT."""
    UNDELIVERED = "undelivered"
    """Still queued when netem stopped."""


RELEASED = (Outcome.DELIVERED.value, Outcome.EXTRA_COPY.value, Outcome.CORRUPTED.value)
"""The outcomes of packets that netem sent on."""
OUTCOMES = (*RELEASED, Outcome.LOST.value, Outcome.DROPPED.value)
"""The outcomes a packet's path decides, as the compiled engines number them (netem/compiled.py)."""


class Fate(NamedTuple):
    """One packet's fate; the columns of netem.csv (docs/recording.md)."""

    direction: str
    index: int  # type: ignore[assignment]  # netem.csv's column is "index"; tuple.index goes unused
    """netem's own count of packets in this direction, from 0."""
    seq: int
    """The packet's sequence id, read from its header (-1 if too short)."""
    arrival_ns: int
    scheduled_ns: int
    """arrival + drawn delay; -1 if it was not scheduled."""
    released_ns: int
    """When it was sent on; -1 if it was not released."""
    outcome: str


class LinkState(NamedTuple):
    """Everything a link of telemu semantics remembers (`Link.state`, `Link.resume`): what netem's
    compiled loop hands over (netem/compiled_loop.py), field for field what the link would hold."""

    config: LinkConfig
    """The config this state was reached under."""
    rng: Mapping[str, Any]
    """The generator's state (`bit_generator.state`)."""
    packets: int
    order: int
    last_scheduled: int
    newest_released: int
    bottleneck_free_ns: int
    bottleneck: tuple[int, ...]
    queue: tuple[tuple[int, int, int, int, int, bytes, str], ...]
    """(release, order, index, seq, arrival, datagram, outcome), a heap as `heapq` keeps it."""
    last_delay_s: float | None
    loss_state: int
    delay_state: int
    """What the models remember (netem/models.py, `remembered`)."""
    stats: LinkStats
    fates: tuple[Fate, ...]
    """Fates decided and not yet taken."""


def flip_bit(data: bytes, rng: np.random.Generator) -> bytes:
    """`data` with one uniformly chosen bit flipped (an empty datagram has none, and draws nothing)."""
    if not data:
        return data
    bit = int(rng.integers(len(data) * 8))
    out = bytearray(data)
    out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


class Link:
    def __init__(self, direction: str, config: LinkConfig, seed: int):
        self.direction = direction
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
        self._drift_times: tuple = (None, [])
        """delay_drift's points and their times, for the config they came from."""
        self._tc = TcPath(self) if config.semantics == "tc" else None
        """The tc-netem packet path (netem/tc_link.py), when the config asks for its semantics."""

    def submit(self, datagram: bytes, now_ns: int) -> None:
        """A packet arrives at netem at now_ns."""
        n = self._count
        self._count += 1
        st = self.stats
        st.received += 1
        seq = peek_seq(datagram)
        if self._tc is not None:
            self._tc.submit(self, datagram, now_ns, n, seq)
            st.queued = len(self._queue)
            return
        rng = self.rng
        cfg = self.config
        d = self.direction
        if self._loss.lost(rng):
            st.lost += 1
            self.fates.append(Fate(d, n, seq, now_ns, -1, -1, Outcome.LOST))
            return
        copies = ((Outcome.DELIVERED, Outcome.EXTRA_COPY) if cfg.duplicate and rng.random() < cfg.duplicate
                  else (Outcome.DELIVERED,))
        for outcome in copies:
            if outcome is Outcome.EXTRA_COPY:
                st.duplicated += 1
            data = datagram
            if cfg.corrupt and rng.random() < cfg.corrupt:
                data = flip_bit(datagram, rng)
                outcome = Outcome.CORRUPTED
                st.corrupted += 1
            if len(self._queue) >= MAX_IN_FLIGHT:
                departs = None
            else:
                departs = self._through_bottleneck(len(data), now_ns) if cfg.rate_kbps else now_ns
            if departs is None:
                st.dropped += 1
                self.fates.append(Fate(d, n, seq, now_ns, -1, -1, Outcome.DROPPED))
                continue
            delay_s = self._next_delay_s(rng)
            if cfg.delay_drift is None:
                release = departs + round(delay_s * 1e9)
            else:
                if self._drift_times[0] is not cfg.delay_drift:  # a config changed live
                    self._drift_times = (cfg.delay_drift, [p[0] for p in cfg.delay_drift])
                offset_ns, spread = drift_at(cfg.delay_drift, self._drift_times[1], now_ns)
                if spread != 1.0:
                    floor_s = cfg.delay.floor_ms() / 1000.0
                    delay_s = floor_s + (delay_s - floor_s) * spread
                # Clamped as every drawn delay is (netem/models.py): a netem can run it.
                release = departs + min(round(delay_s * 1e9) + offset_ns, MAX_DELAY_NS)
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

    def _delay_ns(self, rng: np.random.Generator) -> int:
        """One delay drawn from the model alone, ns (tc's models draw in whole ns)."""
        draw_ns = getattr(self._delay, "sample_ns", None)
        return draw_ns(rng) if draw_ns is not None else round(self._delay.sample(rng) * 1e9)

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
        if not self._queue:
            return None
        slots = self._tc.slots if self._tc is not None else None
        if slots is not None and slots.next_ns is not None:
            return max(self._queue[0][0], slots.next_ns)
        return self._queue[0][0]

    def min_delay_ns(self) -> int:
        """No packet submitted now is released sooner after its arrival than this: the delay
        model's floor (a correlated delay mixes draws, each above it; the bottleneck only adds)."""
        if self._tc is not None and self._tc.reorder:
            return 0  # tc's reordering sends a packet at once
        return int(self.config.delay.floor_ms() * 1e6)

    def release_due(self, now_ns: int) -> list[bytes]:
        """Every packet due by now_ns, in release order."""
        queue = self._queue
        out = []
        st = self.stats
        slots = self._tc.slots if self._tc is not None else None
        while queue and queue[0][0] <= now_ns:
            release = queue[0][0]
            if slots is not None:  # tc's slots: a due packet waits for an open one
                release = slots.gate(release, self.rng)
                if release > now_ns:
                    break
            _, _, n, seq, arrival, datagram, outcome = heapq.heappop(queue)
            if slots is not None:
                slots.sent(len(datagram), now_ns, self.rng)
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
            self.fates.append(Fate(self.direction, n, seq, arrival, release, now_ns, outcome))
        st.queued = len(queue)
        return out

    def abandon_queued(self) -> None:
        """Record every packet still queued as undelivered, and forget it (netem is stopping)."""
        for release, _, n, seq, arrival, _, _ in sorted(self._queue):
            self.fates.append(Fate(self.direction, n, seq, arrival, release, -1, Outcome.UNDELIVERED))
        self._queue.clear()
        self.stats.queued = 0

    def state(self) -> LinkState:
        """A copy of what this link remembers (telemu semantics: tc's path keeps more)."""
        if self._tc is not None:
            raise ValueError("a link of tc semantics keeps state LinkState does not hold")
        return LinkState(self.config, self.rng.bit_generator.state, self._count, self._order, self._last_scheduled,
                         self._newest_released, self._bottleneck_free_ns, tuple(self._bottleneck),
                         tuple(self._queue), self._last_delay_s, self._loss.remembered(), self._delay.remembered(),
                         dataclasses.replace(self.stats), tuple(self.fates))

    def resume(self, state: LinkState) -> None:
        """Carry on from `state`, reached by another engine of this link (netem's compiled loop).

        If this link's config has changed since (a live control request), the change applies
        as `reconfigure` applies it: a model whose config changed starts afresh.
        """
        if state.config.semantics == "tc":
            raise ValueError("a link of tc semantics keeps state LinkState does not hold")
        now = self.config
        self.config, self._tc = state.config, None
        self.rng.bit_generator.state = state.rng
        self._count, self._order, self._last_scheduled = state.packets, state.order, state.last_scheduled
        self._newest_released, self._bottleneck_free_ns = state.newest_released, state.bottleneck_free_ns
        self._bottleneck = deque(state.bottleneck)
        self._queue = list(state.queue)
        heapq.heapify(self._queue)  # already a heap: this only makes sure
        self._last_delay_s = state.last_delay_s
        self._loss = state.config.loss.start()
        self._loss.restore(state.loss_state)
        self._delay = state.config.delay.start()
        self._delay.restore(state.delay_state)
        self.stats = dataclasses.replace(state.stats)
        self.fates = list(state.fates)
        if now != state.config:
            self.reconfigure(now)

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
        changed = config != self.config
        self.config = config
        if config.semantics != "tc":
            self._tc = None
        elif changed or self._tc is None:  # its probabilities, sources, rate and slots, anew
            self._tc = TcPath(self)


def drift_at(points: tuple[tuple[float, ...], ...], times: list[float], now_ns: int) -> tuple[int, float]:
    """delay_drift at now_ns (ns since the epoch): (the offset, ns; the spread), each linear
    between the points (at `times`) and held outside them."""
    t = now_ns / 1e9
    i = bisect.bisect_right(times, t)
    if i == 0 or i == len(points):
        p = points[0] if i == 0 else points[-1]
        return round(p[1] * 1e6), p[2] if len(p) == 3 else 1.0
    a, b = points[i - 1], points[i]
    w = (t - a[0]) / (b[0] - a[0])
    spread_a, spread_b = (a[2] if len(a) == 3 else 1.0), (b[2] if len(b) == 3 else 1.0)
    return round((a[1] + (b[1] - a[1]) * w) * 1e6), spread_a + (spread_b - spread_a) * w
