"""A packet's way through one direction with tc-netem's semantics (`semantics = "tc"`), as
Linux's netem_enqueue takes it (docs/netem.md).

In order, for each packet:

1. duplicate: with its (correlated) probability, a second copy;
2. loss: one copy fewer; none left, the packet is lost;
3. the copy, if any, goes through netem again on its own (its own loss,
   corruption and delay), as the kernel re-enqueues its clone;
4. corrupt: one random bit flipped;
5. limit: a packet that finds `queue_limit` packets held is dropped;
6. reorder: unless it is inside the gap, with the reorder probability the
   packet is sent at once, ahead of the queue;
7. otherwise its delay is drawn, and with a rate the packet waits behind
   the last one queued and for its own transmission time (the datagram
   plus 42 bytes of Ethernet, IPv4 and UDP headers, plus any overhead and
   cells).

`Link.submit` hands each packet here; what this records (fates, stats, the
release queue) is the Link's own.
"""

from __future__ import annotations

import heapq
from typing import TYPE_CHECKING

from netem.tc_random import CRandom, happens, percent_u32

if TYPE_CHECKING:
    from netem.link import Link

HEADER_BYTES = 42
"""Ethernet (14), IPv4 (20) and UDP (8): what the kernel counts of a datagram on Ethernet."""


class TcPath:
    def __init__(self, link: Link):
        cfg, rng = link.config, link.rng
        self.duplicate = percent_u32(cfg.duplicate * 100)
        self.corrupt = percent_u32(cfg.corrupt * 100)
        self.reorder = percent_u32(cfg.reorder_pct)
        # tc sets gap 1 when reorder is given without one: every packet may be reordered.
        self.gap = cfg.reorder_gap or (1 if cfg.reorder_pct else 0)
        self.dup_source = CRandom(cfg.duplicate_correlation_pct, rng)
        self.corrupt_source = CRandom(cfg.corrupt_correlation_pct, rng)
        self.reorder_source = CRandom(cfg.reorder_correlation_pct, rng)
        self.counter = 0
        self.cfg = cfg
        # tc turns a rate into whole bytes per second.
        self.rate_bytes_per_s = max(1, int(cfg.rate_kbps * 1000) // 8) if cfg.rate_kbps else 0

    def submit(self, link: Link, datagram: bytes, now_ns: int, n: int, seq: int) -> None:
        from netem.link import Fate, Outcome

        rng = link.rng
        count = 2 if self.duplicate and happens(self.duplicate, self.dup_source, rng) else 1
        if link._loss.lost(rng):
            count -= 1
        if count == 0:
            link.stats.lost += 1
            link.fates.append(Fate(link.direction, n, seq, now_ns, -1, -1, Outcome.LOST))
            return
        if count == 2:  # the clone passes netem on its own, duplication off (sch_netem.c)
            if not link._loss.lost(rng):
                link.stats.duplicated += 1
                self._enqueue(link, datagram, now_ns, n, seq, Outcome.EXTRA_COPY)
        self._enqueue(link, datagram, now_ns, n, seq, Outcome.DELIVERED)

    def _enqueue(self, link: Link, data: bytes, now_ns: int, n: int, seq: int, outcome) -> None:
        from netem.link import Fate, Outcome, flip_bit

        rng, cfg, st = link.rng, link.config, link.stats
        if self.corrupt and happens(self.corrupt, self.corrupt_source, rng):
            data = flip_bit(data, rng)
            outcome = Outcome.CORRUPTED
            st.corrupted += 1
        queue = link._queue
        if len(queue) >= cfg.queue_limit:
            st.dropped += 1
            link.fates.append(Fate(link.direction, n, seq, now_ns, -1, -1, Outcome.DROPPED))
            return
        if self.gap == 0 or self.counter < self.gap - 1 or self.reorder < self.reorder_source.next(rng):
            delay = link._delay_ns(rng)
            start = now_ns
            if self.rate_bytes_per_s:
                if queue:  # the last packet queued is the reference: wait behind it
                    last = link._last_scheduled
                    delay = max(0, delay - (last - start))
                    start = last
                delay += self._transmission_ns(len(data))
            release = start + delay
            self.counter += 1
        else:  # sent at once, ahead of everything queued
            release = now_ns
            self.counter = 0
        link._last_scheduled = max(link._last_scheduled, release)
        link._order += 1
        heapq.heappush(queue, (release, link._order, n, seq, now_ns, data, outcome))

    def _transmission_ns(self, size: int) -> int:
        """sch_netem.c's packet_time_ns, for a datagram of `size` bytes."""
        cfg = self.cfg
        length = size + HEADER_BYTES + cfg.rate_overhead_bytes
        if cfg.rate_cell_bytes:
            cells = -(-length // cfg.rate_cell_bytes)
            length = cells * (cfg.rate_cell_bytes + cfg.rate_cell_overhead_bytes)
        return max(length, 0) * 1_000_000_000 // self.rate_bytes_per_s
