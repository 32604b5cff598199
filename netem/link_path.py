"""One impaired direction's packet path, written once and compiled (common/jit.py): loss,
duplication, corruption, the rate-limited bottleneck, delay and its drift, the release queue.

As in Linux netem, each packet is timestamped on the way in (release =
arrival + delay) and kept in a queue ordered by release time. `allow` lets
packets overtake one another; `fifo` holds a packet until every earlier one
has been released.

Everything a direction remembers is one `LinkRecord`: its params, its
scalars (a LINK record: counts, the models' memory, the queue's sizes), the
release queue (a binary heap of (release, order, slot) rows; `order` is
unique, so the pop order is heapq's), the copies queued, by slot, with a
stack of the free slots, the bottleneck's departures (a ring) and the fates
decided and not yet taken. `submit` and `release_due` are what every engine
calls: netem/link.py's `Link` from Python, the virtual-time kernel
(telemu/compiled_kernel.py) and netem's compiled real-time loop
(netem/compiled_loop.py) from compiled code. The caller keeps each slot's
datagram; a corrupted copy's bit is flipped on its way out.
"""

from __future__ import annotations

import enum
import math
from typing import NamedTuple

import numpy as np

from telemu.common.jit import inline, jit
from telemu.netem.config import LinkConfig
from telemu.netem.models import MAX_DELAY_NS, DelayNumbers, LossNumbers, draw_delay_s, draw_lost

MAX_IN_FLIGHT = 100_000
"""Packets held per direction at most (bottleneck and delay queue together); more are dropped."""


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


OUTCOMES = tuple(o.value for o in Outcome)
"""Every outcome, by its code here (the fates' outcome column)."""
DELIVERED, EXTRA_COPY, CORRUPTED, LOST, DROPPED, UNDELIVERED = range(len(OUTCOMES))
RELEASED = OUTCOMES[:3]
"""The outcomes of packets that netem sent on."""

LINK = np.dtype([
    ("count", np.int64), ("order", np.int64), ("last_scheduled", np.int64), ("newest_released", np.int64),
    ("received", np.int64), ("delivered", np.int64), ("lost", np.int64), ("duplicated", np.int64),
    ("corrupted", np.int64), ("dropped", np.int64), ("reordered", np.int64),
    ("last_delay_ms", np.float64), ("min_delay_ms", np.float64), ("max_delay_ms", np.float64),
    ("sum_delay_ms", np.float64),
    ("bad", np.bool_), ("trace_at", np.int64), ("has_last", np.bool_), ("last_delay_s", np.float64),
    ("bottleneck_free_ns", np.int64), ("bottleneck_head", np.int64), ("bottleneck_len", np.int64),
    ("queued", np.int64), ("free", np.int64), ("fates", np.int64),
])
"""One direction's scalars: the packets seen (`count`, each packet's index) and the copies queued
(`order`), the latest release scheduled and the newest packet released; the counts (LinkStats'
fields); the models' memory (Gilbert-Elliott's state, a trace's position, the last delay drawn, for
the correlation); the bottleneck; how many copies are queued, slots free, and fates not yet taken."""

COPY_N, COPY_SEQ, COPY_ARRIVAL, COPY_OUTCOME, COPY_BIT, COPY_SHORT = range(6)
"""A queued copy's row: its packet's index, sequence id (int64 bits), arrival, outcome, the bit to
flip (-1: none), and whether the datagram was too short to have a sequence id."""
FATE_COLUMNS = ("index", "seq", "arrival_ns", "scheduled_ns", "released_ns", "outcome", "short")
"""A fate's row (netem.csv's columns, and `short` as a copy's)."""


class LinkParams(NamedTuple):
    """A direction's config as the path takes it."""

    delay: DelayNumbers
    loss: LossNumbers
    duplicate: float
    corrupt: float
    rate_kbps: float
    queue_limit: int
    fifo: bool
    rho: float
    """delay_correlation."""
    drift: np.ndarray
    """delay_drift's points, [t_s, offset_ms, spread] rows (spread 1 when not given); none: 0 rows."""
    floor_s: float
    """The delay model's least delay, s: a drift's spread narrows towards it."""


class LinkRecord(NamedTuple):
    params: LinkParams
    scalars: np.ndarray
    """One LINK record."""
    heap: np.ndarray
    """(release, order, slot) rows; the first `queued` are a binary heap."""
    copies: np.ndarray
    """Per slot, the copy it holds (COPY_* columns)."""
    free: np.ndarray
    """The free slots, a stack: the first `free` of them."""
    bottleneck: np.ndarray
    """When each packet at the bottleneck finishes transmission, ns: a ring."""
    fates: np.ndarray
    """The fates decided and not yet taken (FATE_COLUMNS rows)."""
    due: np.ndarray
    """The slots the last `release_due` released, in order."""


def link_params(cfg: LinkConfig) -> LinkParams:
    drift = np.zeros((0, 3))
    if cfg.delay_drift is not None:
        drift = np.array([(p[0], p[1], p[2] if len(p) == 3 else 1.0) for p in cfg.delay_drift], dtype=float)
    return LinkParams(cfg.delay.numbers(), cfg.loss.numbers(), cfg.duplicate, cfg.corrupt, cfg.rate_kbps,
                      cfg.queue_limit, cfg.reorder == "fifo", cfg.delay_correlation, drift,
                      cfg.delay.floor_ms() / 1000.0)


def link_record(cfg: LinkConfig, capacity: int = MAX_IN_FLIGHT, fate_capacity: int = 0) -> LinkRecord:
    """A direction at its start, holding up to `capacity` copies queued and (default: as many)
    fates not yet taken."""
    scalars = np.zeros(1, LINK)
    s = scalars[0]
    s["last_scheduled"], s["newest_released"], s["free"] = -(1 << 62), -1, capacity
    return LinkRecord(link_params(cfg), scalars, np.zeros((capacity, 3), np.int64), np.zeros((capacity, 6), np.int64),
                      np.arange(capacity - 1, -1, -1, dtype=np.int64), np.zeros(capacity + 1, np.int64),
                      np.zeros((fate_capacity or capacity + 2, len(FATE_COLUMNS)), np.int64),
                      np.zeros(capacity, np.int64))


def grown(link: LinkRecord, capacity: int, fate_capacity: int = 0) -> LinkRecord:
    """`link` with room for `capacity` copies queued: the same copies in the same slots, the heap,
    the bottleneck's ring from its head, the fates not yet taken."""
    s = link.scalars[0]
    old = len(link.copies)
    heap = np.zeros((capacity, 3), np.int64)
    heap[:s["queued"]] = link.heap[:s["queued"]]
    copies = np.zeros((capacity, 6), np.int64)
    copies[:old] = link.copies
    free = np.zeros(capacity, np.int64)
    free[:capacity - old] = np.arange(capacity - 1, old - 1, -1)  # the new slots, last taken
    free[capacity - old:capacity - old + s["free"]] = link.free[:s["free"]]
    ring = np.zeros(capacity + 1, np.int64)
    head, n, size = s["bottleneck_head"], s["bottleneck_len"], len(link.bottleneck)
    ring[:n] = [link.bottleneck[(head + j) % size] for j in range(n)]
    fates = np.zeros((fate_capacity or capacity + 2, len(FATE_COLUMNS)), np.int64)
    fates[:s["fates"]] = link.fates[:s["fates"]]
    scalars = link.scalars.copy()
    scalars[0]["free"] += capacity - old
    scalars[0]["bottleneck_head"] = 0
    return LinkRecord(link.params, scalars, heap, copies, free, ring, fates, np.zeros(capacity, np.int64))


# --- the release queue: a binary heap of (release, order, slot), least (release, order) first ----

@inline
def _before(heap, i, j):
    return heap[i, 0] < heap[j, 0] or (heap[i, 0] == heap[j, 0] and heap[i, 1] < heap[j, 1])


@inline
def _swap(heap, i, j):
    for c in range(3):
        heap[i, c], heap[j, c] = heap[j, c], heap[i, c]


@inline
def heap_push(link, release, order, slot):
    s = link.scalars[0]
    heap = link.heap
    i = s.queued
    heap[i, 0], heap[i, 1], heap[i, 2] = release, order, slot
    s.queued = i + 1
    while i > 0:
        parent = (i - 1) // 2
        if not _before(heap, i, parent):
            break
        _swap(heap, i, parent)
        i = parent


@inline
def heap_pop(link):
    """The least (release, order) row's release and slot, taken off the heap."""
    s = link.scalars[0]
    heap = link.heap
    release, slot = heap[0, 0], heap[0, 2]
    n = s.queued - 1
    s.queued = n
    if n > 0:
        heap[0, :] = heap[n, :]
        i = 0
        while True:
            left, right, least = 2 * i + 1, 2 * i + 2, i
            if left < n and _before(heap, left, least):
                least = left
            if right < n and _before(heap, right, least):
                least = right
            if least == i:
                break
            _swap(heap, i, least)
            i = least
    return release, slot


# --- the path ---------------------------------------------------------------------------------

@inline
def py_round(x):
    """Python's round(x) for a float: half to even."""
    r = math.floor(x)
    diff = x - r
    if diff > 0.5 or (diff == 0.5 and r % 2.0 == 1.0):
        r += 1.0
    return np.int64(r)


@inline
def fate(link, n, seq, short, arrival, scheduled, released, outcome):
    s = link.scalars[0]
    row = link.fates[s.fates]
    row[0], row[1], row[2], row[3], row[4], row[5], row[6] = n, seq, arrival, scheduled, released, outcome, short
    s.fates += 1


@inline
def next_delay_s(rng, link):
    """One delay from the model, then correlated with the last one drawn (delay_correlation)."""
    s, p = link.scalars[0], link.params
    d = draw_delay_s(rng, p.delay, s)
    if p.rho != 0.0 and s.has_last:
        d = p.rho * s.last_delay_s + (1.0 - p.rho) * d
    s.last_delay_s, s.has_last = d, True
    return d


@inline
def through_bottleneck(link, size, now):
    """When a packet of `size` bytes leaves the bottleneck, or -1 if its queue is full."""
    s, ring = link.scalars[0], link.bottleneck
    while s.bottleneck_len > 0 and ring[s.bottleneck_head] <= now:
        s.bottleneck_head = (s.bottleneck_head + 1) % len(ring)
        s.bottleneck_len -= 1
    if s.bottleneck_len >= link.params.queue_limit:
        return -1
    start = max(now, s.bottleneck_free_ns)
    s.bottleneck_free_ns = start + py_round(size * 8 / (link.params.rate_kbps * 1e3) * 1e9)
    ring[(s.bottleneck_head + s.bottleneck_len) % len(ring)] = s.bottleneck_free_ns
    s.bottleneck_len += 1
    return s.bottleneck_free_ns


@inline
def drift_at(points, now_ns):
    """delay_drift at now_ns (ns since the epoch): (the offset, ns; the spread), each linear
    between the points and held outside them."""
    t = now_ns / 1e9
    i = np.searchsorted(points[:, 0], t, side="right")
    if i == 0 or i == len(points):
        p = points[0] if i == 0 else points[len(points) - 1]
        return py_round(p[1] * 1e6), p[2]
    a, b = points[i - 1], points[i]
    w = (t - a[0]) / (b[0] - a[0])
    return py_round((a[1] + (b[1] - a[1]) * w) * 1e6), a[2] + (b[2] - a[2]) * w


@inline
def corrupt_bit(rng, size):
    """The bit a corruption flips, drawn uniformly from a datagram of `size` bytes; -1 for an
    empty one, which has none and draws nothing."""
    return rng.integers(0, size * 8) if size > 0 else -1


@inline
def take_slot(link, n, seq, short, arrival, outcome, bit):
    """A free slot, now holding this copy."""
    s = link.scalars[0]
    s.free -= 1
    slot = link.free[s.free]
    row = link.copies[slot]
    row[0], row[1], row[2], row[3], row[4], row[5] = n, seq, arrival, outcome, bit, short
    return slot


@inline
def enqueue(link, release, n, seq, short, arrival, outcome, bit):
    """Queue a copy for release at `release`; its slot."""
    s = link.scalars[0]
    s.last_scheduled = max(s.last_scheduled, release)
    s.order += 1
    slot = take_slot(link, n, seq, short, arrival, outcome, bit)
    heap_push(link, release, s.order, slot)
    return slot


@inline
def submit(rng, link, seq, short, size, now, max_in_flight):
    """A packet of `size` bytes arrives at `now`: loss, duplication, corruption, the bottleneck,
    the delay (drifted), the order. Returns the slots of its copies queued (-1: none); its fates
    decided (lost, dropped) are recorded. `seq` is its sequence id (int64 bits; `short`: it has
    none)."""
    s, p = link.scalars[0], link.params
    n = s.count
    s.count += 1
    s.received += 1
    first, second = -1, -1
    if draw_lost(rng, p.loss, s):
        s.lost += 1
        fate(link, n, seq, short, now, -1, -1, LOST)
        return first, second
    extra = p.duplicate != 0.0 and rng.random() < p.duplicate
    for c in range(2 if extra else 1):
        outcome = EXTRA_COPY if c == 1 else DELIVERED
        if c == 1:
            s.duplicated += 1
        bit = -1
        if p.corrupt != 0.0 and rng.random() < p.corrupt:
            bit = corrupt_bit(rng, size)
            outcome = CORRUPTED
            s.corrupted += 1
        if s.queued >= max_in_flight or s.free == 0:
            departs = -1
        elif p.rate_kbps != 0.0:
            departs = through_bottleneck(link, size, now)
        else:
            departs = now
        if departs == -1:
            s.dropped += 1
            fate(link, n, seq, short, now, -1, -1, DROPPED)
            continue
        delay_s = next_delay_s(rng, link)
        if len(p.drift) == 0:
            release = departs + py_round(delay_s * 1e9)
        else:
            offset_ns, spread = drift_at(p.drift, now)
            if spread != 1.0:
                delay_s = p.floor_s + (delay_s - p.floor_s) * spread
            # Clamped as every drawn delay is (netem/models.py): a netem can run it.
            release = departs + min(py_round(delay_s * 1e9) + offset_ns, MAX_DELAY_NS)
        if p.fifo and release < s.last_scheduled:
            release = s.last_scheduled
        slot = enqueue(link, release, n, seq, short, now, outcome, bit)
        if c == 0:
            first = slot
        else:
            second = slot
    return first, second


@jit
def submit_held(held, link, seq, short, size, now, max_in_flight):
    """`submit`, drawing from a HeldGenerator: how Python calls it for each packet (common/jit.py)."""
    return submit(held.rng, link, seq, short, size, now, max_in_flight)


@jit
def draw_lost_held(held, link):
    """tc's path: the loss model's decision for one copy (`draw_lost`), from Python."""
    return draw_lost(held.rng, link.params.loss, link.scalars[0])


@jit
def draw_delay_s_held(held, link):
    """tc's path: one delay from the model alone (`draw_delay_s`), from Python."""
    return draw_delay_s(held.rng, link.params.delay, link.scalars[0])


@jit
def corrupt_bit_held(held, size):
    """tc's path: the bit a corrupted copy has flipped (`corrupt_bit`), from Python."""
    return corrupt_bit(held.rng, size)


@inline
def release_one(link, now, scheduled):
    """Release the head of the queue at `now` (logged as scheduled for `scheduled`): its slot,
    free again once the caller has sent what it holds."""
    s = link.scalars[0]
    _, slot = heap_pop(link)
    row = link.copies[slot]
    n, arrival = row[COPY_N], row[COPY_ARRIVAL]
    if n < s.newest_released:
        s.reordered += 1
    else:
        s.newest_released = n
    delay_ms = (now - arrival) / 1e6
    s.delivered += 1
    s.last_delay_ms = delay_ms
    s.sum_delay_ms += delay_ms
    if s.delivered == 1 or delay_ms < s.min_delay_ms:
        s.min_delay_ms = delay_ms
    if delay_ms > s.max_delay_ms:
        s.max_delay_ms = delay_ms
    fate(link, n, row[COPY_SEQ], row[COPY_SHORT], arrival, scheduled, now, row[COPY_OUTCOME])
    link.free[s.free] = slot
    s.free += 1
    return slot


@inline
def release_due(link, now):
    """Every copy due by `now`, in release order: how many, their slots in link.due."""
    m = 0
    while link.scalars[0].queued > 0 and link.heap[0, 0] <= now:
        link.due[m] = release_one(link, now, link.heap[0, 0])
        m += 1
    return m
