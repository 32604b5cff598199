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

With `slot`, a due packet leaves only while a slot is open (netem_dequeue):
a slot opens a drawn time after the last one closed, lets out up to its
packets and bytes, and closes; a slot that opened before the head packet
was due is drawn again from that packet's time.

`Link.submit` hands each packet here; what this records (fates, counts, the
release queue) is the Link's own record (netem/link_path.py).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from telemu.netem.link_path import CORRUPTED, DELIVERED, EXTRA_COPY, Outcome
from telemu.netem.models import MAX_DELAY_NS
from telemu.netem.tc_models import TcDelay
from telemu.netem.tc_random import CRandom, draw_u32, happens, percent_u32, tabledist

if TYPE_CHECKING:
    from telemu.netem.link import Link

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
        self.slots = Slots(cfg.slot) if cfg.slot is not None else None

    def submit(self, link: Link, datagram: bytes, now_ns: int, n: int, seq: int, short: int) -> None:
        rng = link.rng
        if self.slots is not None and self.slots.next_ns is None:
            self.slots.open_after(now_ns, rng)  # the first slot, from the first packet (the kernel: from its setup)
        count = 2 if self.duplicate and happens(self.duplicate, self.dup_source, rng) else 1
        if link.lost():
            count -= 1
        if count == 0:
            link.count("lost")
            link.fate(n, seq, short, now_ns, Outcome.LOST)
            return
        # The clone passes netem on its own, duplication off (sch_netem.c).
        if count == 2 and not link.lost():
            link.count("duplicated")
            self._enqueue(link, datagram, now_ns, n, seq, short, EXTRA_COPY)
        self._enqueue(link, datagram, now_ns, n, seq, short, DELIVERED)

    def _enqueue(self, link: Link, data: bytes, now_ns: int, n: int, seq: int, short: int, outcome: int) -> None:
        rng, cfg = link.rng, link.config
        bit = -1
        if self.corrupt and happens(self.corrupt, self.corrupt_source, rng):
            bit = link.corrupt_bit(len(data))
            outcome = CORRUPTED
            link.count("corrupted")
        if link.queued >= cfg.queue_limit:
            link.count("dropped")
            link.fate(n, seq, short, now_ns, Outcome.DROPPED)
            return
        if self.gap == 0 or self.counter < self.gap - 1 or self.reorder < self.reorder_source.next(rng):
            delay = link.delay_ns()
            start = now_ns
            if self.rate_bytes_per_s:
                if link.queued:  # the last packet queued is the reference: wait behind it
                    last = link.last_scheduled
                    delay = max(0, delay - (last - start))
                    start = last
                delay += self._transmission_ns(len(data))
            release = start + delay
            self.counter += 1
        else:  # sent at once, ahead of everything queued
            release = now_ns
            self.counter = 0
        link.enqueue(release, n, seq, short, now_ns, data, outcome, bit)

    def _transmission_ns(self, size: int) -> int:
        """sch_netem.c's packet_time_ns, for a datagram of `size` bytes."""
        cfg = self.cfg
        length = size + HEADER_BYTES + cfg.rate_overhead_bytes
        if cfg.rate_cell_bytes:
            cells = -(-length // cfg.rate_cell_bytes)
            length = cells * (cfg.rate_cell_bytes + cfg.rate_cell_overhead_bytes)
        return max(length, 0) * 1_000_000_000 // self.rate_bytes_per_s


class Slots:
    """sch_netem.c's slot state: when the next slot opens, and what the open one still lets out."""

    def __init__(self, slot):
        self.slot = slot
        self.table = None
        if slot.distribution:
            self.table = TcDelay(delay_ms=slot.delay_ms, jitter_ms=slot.jitter_ms,
                                 distribution=slot.distribution).table
        self.next_ns: int | None = None
        self.packets_left = 0
        self.bytes_left = 0

    def open_after(self, now_ns: int, rng) -> None:
        """get_slot_next: the next slot opens a drawn time after now, with its full allowance."""
        s = self.slot
        if s.distribution:
            gap = max(0, tabledist(round(s.delay_ms * 1e6), round(s.jitter_ms * 1e6), draw_u32(rng), self.table))
        else:
            lo, hi = round(s.min_ms * 1e6), round(s.max_ms * 1e6)
            gap = lo + ((draw_u32(rng) * (hi - lo)) >> 32)
        self.next_ns = now_ns + min(gap, MAX_DELAY_NS)
        self.packets_left = s.packets or (1 << 62)
        self.bytes_left = s.bytes or (1 << 62)

    def gate(self, due_ns: int, rng) -> int:
        """When the head packet, due at due_ns, may leave: a slot that opened before it was due
        has passed unused, and the next is drawn from the packet's time."""
        if self.next_ns is None or self.next_ns < due_ns:
            self.open_after(due_ns, rng)
        opens = self.next_ns if self.next_ns is not None else due_ns  # open_after set it
        return max(due_ns, opens)

    def sent(self, size: int, now_ns: int, rng) -> None:
        self.packets_left -= 1
        self.bytes_left -= size + HEADER_BYTES
        if self.packets_left <= 0 or self.bytes_left <= 0:
            self.open_after(now_ns, rng)
