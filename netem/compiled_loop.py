"""netem's compiled real-time loop (docs/realtime.md): read, schedule and release, all compiled.

`run_until` serves both directions until a time, as netem/shell.py's Python
loop does: it wakes at the next release, at the latest `ahead_ns` later
when arrivals may wait in their sockets (the delay floor is 2 ms or more and
the kernel stamps each arrival), else also for each arrival; reads every
datagram waiting, at its kernel stamp; schedules each with
netem/compiled.py (the link's own Generator, in the link's order) and sends
what is due, with libc's calls (common/compiled_io.py).

Each direction's state is its Link's own record (netem/link_path.py),
lent to the loop before the first packet and run with the link's generator,
by the same `submit` and `release_due` the Link calls: the pair's counts are
the loop's as it goes, and when the Python loop takes over (`hand_to`) the
links carry on from where the loop left their records, given the datagrams
queued in the loop's pool.

Every wake is logged as events (each arrival, then one release time), and
at each release the fates decided are gathered in the order the NetemPair
would take them; the shell writes those (`fates_in_order`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numba import types

from telemu.common.codec import HEADER_BYTES
from telemu.common.compiled_batch import (
    ARRIVAL,
    BATCH_END,
    CLOCKS,
    DRAIN_LIMIT,
    MAX_DATAGRAM,
    PYTHON,
    RELEASE,
    SIDE,
    sockaddr,
    views,
)
from telemu.common.compiled_io import (
    MSG_DONTWAIT,
    compiled_entry,
    count_read_error,
    now_ns,
    poll_fds,
    readable,
    same_peer,
    wait_readable,
    wait_until,
)
from telemu.common.directions import DIRECTIONS
from telemu.common.jit import jit
from telemu.netem.config import LinkConfig
from telemu.netem.link import Fate, fate_of
from telemu.netem.link_path import COPY_BIT, FATE_COLUMNS, MAX_IN_FLIGHT, release_due, submit

POOL = 4096
"""Copies held per direction. A wake that could need more hands the run to Python, whose
links hold up to MAX_IN_FLIGHT."""
EVENTS = 4096
"""Events logged per batch; a batch ends early when a wake might not fit."""
FATES = 2 * POOL + 4 * DRAIN_LIMIT
"""Fates held per direction and batch: a batch ends once POOL are decided, and a wake decides at
most two a datagram read and one a copy released."""


class Pace(NamedTuple):
    """How long a batch runs before the shell takes it, and what taking it costs in Python."""

    batch_ns: int
    """About how long a batch serves (the shell's soft end)."""
    soft_events: int
    """From this many events on, a batch looks for a gap before the next release..."""
    hard_events: int
    """...and ends at this many regardless, so that at a high rate no release waits long."""
    hand_over_ns: int
    per_event_ns: int
    """What the shell takes, generously: a batch ends where the next release is further away than
    hand_over_ns + per_event_ns an event, so no release waits for it."""


PACE = Pace(25_000_000, 96, 128, 300_000, 4_000)
"""Writing a batch's fates: about 3 µs an event measured, and 150 µs a batch (docs/performance-log.md)."""
SOL_SOCKET, SO_TIMESTAMPNS = 1, 35
SENDERS = ("master", "slave")
"""An arrival event's sender, by number."""

_P, _I32 = types.intp, types.int32
_recvmsg = types.ExternalFunction("recvmsg", _P(_I32, _P, _I32))
_sendto = types.ExternalFunction("sendto", _P(_I32, _P, types.uintp, _I32, _P, types.uint32))


EVENT = np.dtype([("kind", np.int64), ("sender", np.int64), ("at_ns", np.int64)])
"""An event of a wake: ARRIVAL or RELEASE, the sender (0 master, 1 slave; -1 for a release), and
when (ns since the epoch)."""
COUNTS = np.dtype([("foreign", np.int64), ("send_errors", np.int64), ("recv_errors", np.int64),
                   ("events", np.int64)])
"""An endpoint batch's counts (common/compiled_batch.py), with the events logged in place of the datagrams."""


class NetemIo(NamedTuple):
    """What netem's loop talks through and keeps time by."""

    master_fd: int
    master: np.ndarray
    """The master's struct sockaddr_in (common/compiled_batch.py's `sockaddr`)."""
    slave_fd: int
    slave: np.ndarray
    control_fd: int
    """The live control socket, or -1."""
    clock: int
    t0: int


class LoopLink(NamedTuple):
    """One direction as the loop runs it: the Link's own generator and record (netem/link_path.py),
    and the datagram each slot of its copies holds, with its size (-1: free)."""

    rng: np.random.Generator
    record: Any
    pool: np.ndarray
    sizes: np.ndarray


class Buffers(NamedTuple):
    """What the loop fills between two returns: the wake's events, the datagrams read, counts."""

    events: np.ndarray
    """EVENT records."""
    arrivals: tuple
    """The datagrams read, one an event (`views`), and their sizes."""
    sizes: np.ndarray
    counts: np.ndarray
    """One COUNTS record."""
    msghdr: np.ndarray
    """recvmsg's msghdr, iovec, control buffer and sender address; two timespecs."""
    iovec: np.ndarray
    control: np.ndarray
    address: np.ndarray
    scratch: np.ndarray
    fated: np.ndarray
    """The fates decided, in the order the pair takes them: at each release, master_to_slave's
    since the last, then slave_to_master's (netem/pair.py); [direction, *the fate's]."""
    fated_counts: np.ndarray
    """Each direction's fates taken into `fated` so far, and its rows."""

    @classmethod
    def new(cls) -> Buffers:
        return cls(events=np.zeros(EVENTS, EVENT), arrivals=views(np.zeros((EVENTS, MAX_DATAGRAM // 8))),
                   sizes=np.zeros(EVENTS, np.int64), counts=np.zeros(1, COUNTS), msghdr=np.zeros(7, np.int64),
                   iovec=np.zeros(2, np.int64), control=np.zeros(8, np.int64), address=np.zeros(16, np.uint8),
                   scratch=np.zeros(8, np.int64), fated=np.zeros((2 * FATES, 1 + len(FATE_COLUMNS)), np.int64),
                   fated_counts=np.zeros(3, np.int64))

    @property
    def logged(self) -> int:
        """The events logged in this batch."""
        return int(self.counts[0]["events"])

    def arrival(self, i: int) -> bytes:
        return self.arrivals[0][i, :self.sizes[i]].tobytes()


@jit
def _read(fd, peer, sender, clock, t0, to_clock, buffers, link):
    """Every datagram waiting on fd from `peer` (at most DRAIN_LIMIT), each logged and scheduled;
    False if the last one logged is left to Python (no free slot for its copies). `link` is
    (the generator, the LinkRecord, the pool of datagrams by slot, their sizes)."""
    events, sizes, msghdr, iovec, control, address = (buffers.events, buffers.sizes, buffers.msghdr, buffers.iovec,
                                                      buffers.control, buffers.address)
    counts = buffers.counts[0]
    rng, record, pool, pool_sizes = link
    u8, i64 = buffers.arrivals[0], buffers.arrivals[2]
    for _ in range(DRAIN_LIMIT):
        e = counts.events
        if e + 2 >= len(events):
            return True  # run_until leaves room for a whole wake: this is only a guard
        iovec[0], iovec[1] = u8[e].ctypes.data, MAX_DATAGRAM
        msghdr[0], msghdr[1], msghdr[2], msghdr[3] = address.ctypes.data, 16, iovec.ctypes.data, 1
        msghdr[4], msghdr[5], msghdr[6] = control.ctypes.data, 64, 0
        n = _recvmsg(fd, msghdr.ctypes.data, MSG_DONTWAIT)
        if n < 0:
            count_read_error(counts)
            return True
        if not same_peer(address, peer):
            counts.foreign += 1
            continue
        # The kernel's stamp (CLOCK_REALTIME) on our clock; a datagram not stamped, when read.
        if msghdr[5] >= 32 and control[1] == SOL_SOCKET | (SO_TIMESTAMPNS << 32):  # cmsg level, type
            at = control[2] * 1_000_000_000 + control[3] + to_clock
        else:
            at = now_ns(clock, buffers.scratch)
        at -= t0
        event = events[e]
        event.kind, event.sender, event.at_ns = ARRIVAL, sender, at
        sizes[e] = n
        counts.events = e + 1
        if record.scalars[0].free < 2:
            return False  # no room for its copies
        short = 1 if n < HEADER_BYTES else 0
        seq = -1 if short else i64[e, 1]
        for slot in submit(rng, record, seq, short, n, at, MAX_IN_FLIGHT):
            if slot >= 0:
                pool[slot, :n] = u8[e, :n]
                pool_sizes[slot] = n
    return True


@jit
def _release(fd, peer, link, now, counts):
    """Send every copy of one direction due by `now`, a flipped bit flipped, as Link.release_due."""
    record, pool, pool_sizes = link.record, link.pool, link.sizes
    if record.scalars[0].queued == 0 or record.heap[0, 0] > now:
        return
    m = release_due(record, now)
    for j in range(m):
        slot = record.due[j]
        bit = record.copies[slot, COPY_BIT]
        if bit >= 0:
            pool[slot, bit // 8] ^= np.uint8(1 << (bit % 8))
        if _sendto(fd, pool[slot].ctypes.data, pool_sizes[slot], 0, peer.ctypes.data, 16) < 0:
            counts.send_errors += 1
        pool_sizes[slot] = -1


@jit
def run_until(soft_ns, hard_ns, ahead_ns, idle_ns, pace, io, buffers, m2s, s2m):
    """Serve both directions until a wake after `soft_ns` (or `pace`'s soft_events events) leaves
    time to hand the batch over before the next release, or until `hard_ns` (both on the clock) or
    its hard_events events. It wakes at least every `ahead_ns` (arrivals read at their stamps) or, if
    that is 0, for each arrival and at least every `idle_ns`. Returns why it stopped: BATCH_END,
    SIDE (a live control request waits) or PYTHON (the last arrival logged is left to the pair)."""
    master_fd, master, slave_fd, slave, control_fd, clock, t0 = io
    events, counts, scratch = buffers.events, buffers.counts[0], buffers.scratch
    pollfds = poll_fds(np.array([master_fd, slave_fd, control_fd]))
    while True:
        now = now_ns(clock, scratch)
        if now >= hard_ns:
            return BATCH_END
        target = min(now + (ahead_ns or idle_ns), hard_ns, _next_release(m2s, s2m, t0, hard_ns))
        if ahead_ns:  # arrivals wait in their sockets: they are read at their stamps
            wait_until(clock, target, scratch)
        else:  # a packet may be due at once: wake for each arrival too
            wait_readable(clock, target, pollfds, scratch)
        # Arrivals are read at their kernel stamps, master's side first, as the Python loop does.
        to_clock = now_ns(clock, scratch) - now_ns(0, scratch[4:])
        if not _read(master_fd, master, 0, clock, t0, to_clock, buffers, m2s):
            return PYTHON
        if not _read(slave_fd, slave, 1, clock, t0, to_clock, buffers, s2m):
            return PYTHON
        now = now_ns(clock, scratch) - t0
        event = events[counts.events]
        event.kind, event.sender, event.at_ns = RELEASE, -1, now
        counts.events += 1
        _release(slave_fd, slave, m2s, now, counts)  # master_to_slave leaves towards the slave
        _release(master_fd, master, s2m, now, counts)
        _take_fates(m2s, 0, buffers.fated, buffers.fated_counts)
        _take_fates(s2m, 1, buffers.fated, buffers.fated_counts)
        if control_fd >= 0 and readable(control_fd, scratch):
            return SIDE
        if counts.events + 2 * DRAIN_LIMIT + 2 >= len(events) or max(m2s.record.scalars[0].fates,
                                                                       s2m.record.scalars[0].fates) >= POOL:
            return BATCH_END
        soft_events, hard_events, hand_over_ns, per_event_ns = pace
        if counts.events >= hard_events:
            return BATCH_END  # at a high rate there is no gap: hand over while it is still short
        if now + t0 >= soft_ns or counts.events >= soft_events:
            budget = hand_over_ns + per_event_ns * counts.events
            if _next_release(m2s, s2m, t0, hard_ns) - (now + t0) >= budget:
                return BATCH_END


@jit
def _take_fates(link, d, fated, fated_counts):
    """Direction d's fates since it was last taken, onto `fated`."""
    fates, decided = link.record.fates, link.record.scalars[0].fates
    at = fated_counts[2]
    for i in range(fated_counts[d], decided):
        fated[at, 0] = d
        fated[at, 1:] = fates[i]
        at += 1
    fated_counts[d], fated_counts[2] = decided, at


@jit
def _next_release(m2s, s2m, t0, otherwise):
    """The earliest release queued (on the clock), or `otherwise`."""
    out = otherwise
    for link in (m2s, s2m):
        record = link.record
        if record.scalars[0].queued > 0 and t0 + record.heap[0, 0] < out:
            out = t0 + record.heap[0, 0]
    return out


class CompiledNetem:
    """Both directions' records and pools, and netem's I/O; `run` serves until a time."""

    def __init__(self, pair, wires, clock: str, t0: int):
        self.pace = PACE
        self.buffers = Buffers.new()
        links = [pair.links[d] for d in DIRECTIONS]  # the loop runs the pair's own links
        self.links = tuple(LoopLink(link.rng, link.lend(POOL, FATES), np.zeros((POOL, MAX_DATAGRAM), np.uint8),
                                    np.full(POOL, -1, np.int64)) for link in links)
        self._io = NetemIo(wires.master_side.fileno(), sockaddr(wires.master), wires.slave_side.fileno(),
                           sockaddr(wires.slave), wires.control.fileno() if wires.control is not None else -1,
                           CLOCKS[clock], t0)

    def prepare(self) -> None:
        """Load the loop from numba's cache (or compile it) with a call that serves nothing."""
        self._arguments = (tuple(self.pace[1:]), self._io, self.buffers, *self.links)
        self._run = compiled_entry(run_until, (0, 0, 0, 0, *self._arguments))

    def set_epoch(self, t0: int) -> None:
        """The run's epoch, once the go has fixed it (common/readiness.py)."""
        self._io = self._io._replace(t0=t0)
        self._arguments = (self._arguments[0], self._io, *self._arguments[2:])

    def run(self, soft_ns: int, hard_ns: int, ahead_ns: int, idle_ns: int) -> int:
        return self._run(soft_ns, hard_ns, ahead_ns, idle_ns, *self._arguments)


    def fates_in_order(self) -> list[Fate]:
        """The batch's fates up to its last release, in the order the pair takes them: at each
        release, master_to_slave's since the last, then slave_to_master's (netem/pair.py)."""
        rows = self.buffers.fated[:self.buffers.fated_counts[2]].tolist()
        return [fate_of(DIRECTIONS[d], *row) for d, *row in rows]

    def hand_to(self, pair, last_arrival: bool = False) -> None:
        """The pair carries on from here (the Python loop takes over): each link from where the
        loop left its record, with the datagrams queued in the pool and its fates not yet taken;
        with `last_arrival`, the arrival the loop left to it."""
        for d, direction in enumerate(DIRECTIONS):
            pool, sizes = self.links[d].pool, self.links[d].sizes
            pair.links[direction].take_over(lambda slot, pool=pool, sizes=sizes: pool[slot, :sizes[slot]].tobytes(),
                                            int(self.buffers.fated_counts[d]))
        if last_arrival:
            i = self.buffers.logged - 1
            _, sender, at = self.buffers.events[i].tolist()
            pair.submit(SENDERS[sender], self.buffers.arrival(i), at)

    def clear(self) -> None:
        for link in self.links:
            link.record.scalars[0]["fates"] = 0
        self.buffers.counts[0]["events"] = 0
        self.buffers.fated_counts[:] = 0


def not_compiled(direction: str, cfg: LinkConfig) -> str | None:
    """What of a direction's config has no compiled path ("netem.<direction> has tc semantics", ...),
    or None: the compiled engines run it as netem/link.py does."""
    if cfg.semantics != "telemu":
        return f"netem.{direction} has tc semantics"
    return None  # telemu's own models only: tc-netem's need tc's semantics (netem/config.py)


def compiled_netem(pair, wires, clock: str, t0: int) -> CompiledNetem | str:
    """netem's compiled loop for a pair that has seen no packet yet, or why the Python loop runs."""
    from telemu.common.compiled_side import unsupported

    why = unsupported(None, wires.master_side, wires.slave_side)  # numba, Linux, IPv4
    if why is not None:
        return why
    for direction in DIRECTIONS:
        what = not_compiled(direction, pair.links[direction].config)
        if what is not None:
            return f"{what}: it runs only in Python"
    return CompiledNetem(pair, wires, clock, t0)
