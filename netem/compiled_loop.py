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
would take them; the shell writes those (`fates_in_order`). With run.loop =
"checked" the loop runs on records of its own and hands the events to the
pair as well, whose Python driver decides each fate again, and each must be
the loop's, field for field, or the run goes on in Python.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import types

from telemu.common.codec import HEADER_BYTES
from telemu.common.compiled_batch import (
    ARRIVAL,
    BATCH_END,
    C_EVENTS,
    C_FOREIGN,
    C_SEND_ERRORS,
    C_SIZE,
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
from telemu.netem.link import Fate, Link, fate_of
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
CHECKED_PACE = Pace(10_000_000, 32, 64, 300_000, 10_000)
"""run.loop = "checked": the pair decides every fate again, about 7 µs an event."""
SOL_SOCKET, SO_TIMESTAMPNS = 1, 35
SENDERS = ("master", "slave")
"""An arrival event's sender, by number."""

_P, _I32 = types.intp, types.int32
_recvmsg = types.ExternalFunction("recvmsg", _P(_I32, _P, _I32))
_sendto = types.ExternalFunction("sendto", _P(_I32, _P, types.uintp, _I32, _P, types.uint32))


class Buffers:
    """What the loop fills between two returns: the wake's events, the datagrams read, counts."""

    def __init__(self):
        self.events = np.zeros((EVENTS, 3), np.int64)
        """Per event: ARRIVAL or RELEASE, the sender (0 master, 1 slave) or -1, the time (ns since the epoch)."""
        self.arrivals = views(np.zeros((EVENTS, MAX_DATAGRAM // 8)))
        self.sizes = np.zeros(EVENTS, np.int64)
        self.counts = np.zeros(C_SIZE, np.int64)
        """Indexed as every batch's (common/compiled_batch.py), C_EVENTS the events logged."""
        # recvmsg's msghdr, iovec, control buffer and sender address; two timespecs
        self.msghdr = np.zeros(7, np.int64)
        self.iovec = np.zeros(2, np.int64)
        self.control = np.zeros(8, np.int64)
        self.address = np.zeros(16, np.uint8)
        self.scratch = np.zeros(8, np.int64)
        self.fated = np.zeros((2 * FATES, 1 + len(FATE_COLUMNS)), np.int64)
        """The fates decided, in the order the pair takes them: at each release, master_to_slave's
        since the last, then slave_to_master's (netem/pair.py); [direction, *the fate's]."""
        self.fated_counts = np.zeros(3, np.int64)
        """Each direction's fates taken into `fated` so far, and its rows."""

    def as_tuple(self) -> tuple:
        return (self.events, self.arrivals, self.sizes, self.counts, self.msghdr, self.iovec, self.control,
                self.address, self.scratch, self.fated, self.fated_counts)

    def arrival(self, i: int) -> bytes:
        return self.arrivals[0][i, :self.sizes[i]].tobytes()


@jit
def _read(fd, peer, sender, clock, t0, to_clock, buffers, link):
    """Every datagram waiting on fd from `peer` (at most DRAIN_LIMIT), each logged and scheduled;
    False if the last one logged is left to Python (no free slot for its copies). `link` is
    (the generator, the LinkRecord, the pool of datagrams by slot, their sizes)."""
    events, arrivals, sizes, counts, msghdr, iovec, control, address, scratch, _, _ = buffers
    rng, record, pool, pool_sizes = link
    u8, i64 = arrivals[0], arrivals[2]
    for _ in range(DRAIN_LIMIT):
        e = counts[C_EVENTS]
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
            counts[C_FOREIGN] += 1
            continue
        # The kernel's stamp (CLOCK_REALTIME) on our clock; a datagram not stamped, when read.
        if msghdr[5] >= 32 and control[1] == SOL_SOCKET | (SO_TIMESTAMPNS << 32):  # cmsg level, type
            at = control[2] * 1_000_000_000 + control[3] + to_clock
        else:
            at = now_ns(clock, scratch)
        at -= t0
        events[e, 0], events[e, 1], events[e, 2] = ARRIVAL, sender, at
        sizes[e] = n
        counts[C_EVENTS] = e + 1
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
    _rng, record, pool, pool_sizes = link
    if record.scalars[0].queued == 0 or record.heap[0, 0] > now:
        return
    m = release_due(record, now)
    for j in range(m):
        slot = record.due[j]
        bit = record.copies[slot, COPY_BIT]
        if bit >= 0:
            pool[slot, bit // 8] ^= np.uint8(1 << (bit % 8))
        if _sendto(fd, pool[slot].ctypes.data, pool_sizes[slot], 0, peer.ctypes.data, 16) < 0:
            counts[C_SEND_ERRORS] += 1
        pool_sizes[slot] = -1


@jit
def run_until(soft_ns, hard_ns, ahead_ns, idle_ns, pace, io, buffers, m2s, s2m):
    """Serve both directions until a wake after `soft_ns` (or `pace`'s soft_events events) leaves
    time to hand the batch over before the next release, or until `hard_ns` (both on the clock) or
    its hard_events events. It wakes at least every `ahead_ns` (arrivals read at their stamps) or, if
    that is 0, for each arrival and at least every `idle_ns`. Returns why it stopped: BATCH_END,
    SIDE (a live control request waits) or PYTHON (the last arrival logged is left to the pair)."""
    master_fd, master, slave_fd, slave, control_fd, clock, t0 = io
    events, counts, scratch = buffers[0], buffers[3], buffers[8]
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
        e = counts[C_EVENTS]
        events[e, 0], events[e, 1], events[e, 2] = RELEASE, -1, now
        counts[C_EVENTS] = e + 1
        _release(slave_fd, slave, m2s, now, counts)  # master_to_slave leaves towards the slave
        _release(master_fd, master, s2m, now, counts)
        _take_fates(m2s, 0, buffers[9], buffers[10])
        _take_fates(s2m, 1, buffers[9], buffers[10])
        if control_fd >= 0 and readable(control_fd, scratch):
            return SIDE
        if counts[C_EVENTS] + 2 * DRAIN_LIMIT + 2 >= len(events) or max(m2s[1].scalars[0].fates,
                                                                          s2m[1].scalars[0].fates) >= POOL:
            return BATCH_END
        soft_events, hard_events, hand_over_ns, per_event_ns = pace
        if counts[C_EVENTS] >= hard_events:
            return BATCH_END  # at a high rate there is no gap: hand over while it is still short
        if now + t0 >= soft_ns or counts[C_EVENTS] >= soft_events:
            budget = hand_over_ns + per_event_ns * counts[C_EVENTS]
            if _next_release(m2s, s2m, t0, hard_ns) - (now + t0) >= budget:
                return BATCH_END


@jit
def _take_fates(link, d, fated, fated_counts):
    """Direction d's fates since it was last taken, onto `fated`."""
    fates, decided = link[1].fates, link[1].scalars[0].fates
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
        record = link[1]
        if record.scalars[0].queued > 0 and t0 + record.heap[0, 0] < out:
            out = t0 + record.heap[0, 0]
    return out


class CompiledNetem:
    """Both directions' records and pools, and netem's I/O; `run` serves until a time."""

    def __init__(self, pair, wires, clock: str, t0: int, checked: bool = False):
        self.pace = CHECKED_PACE if checked else PACE
        self.buffers = Buffers()
        # Checked, the loop runs links of its own beside the pair's; else it runs the pair's.
        links = [Link(d, pair.links[d].config, pair.links[d].seed) if checked else pair.links[d] for d in DIRECTIONS]
        self.links = tuple((link.rng, link.lend(POOL, FATES), np.zeros((POOL, MAX_DATAGRAM), np.uint8),
                            np.full(POOL, -1, np.int64)) for link in links)
        # (the generator, the record, the datagram each slot holds, its size (-1: free))
        self._io = (wires.master_side.fileno(), sockaddr(wires.master), wires.slave_side.fileno(),
                    sockaddr(wires.slave), wires.control.fileno() if wires.control is not None else -1,
                    CLOCKS[clock], t0)

    def prepare(self) -> None:
        """Load the loop from numba's cache (or compile it) with a call that serves nothing."""
        self._arguments = (tuple(self.pace[1:]), self._io, self.buffers.as_tuple(), *self.links)
        self._run = compiled_entry(run_until, (0, 0, 0, 0, *self._arguments))

    def set_epoch(self, t0: int) -> None:
        """The run's epoch, once the go has fixed it (common/readiness.py)."""
        self._io = (*self._io[:6], t0)
        self._arguments = (self._arguments[0], self._io, *self._arguments[2:])

    def run(self, soft_ns: int, hard_ns: int, ahead_ns: int, idle_ns: int) -> int:
        return self._run(soft_ns, hard_ns, ahead_ns, idle_ns, *self._arguments)

    def _events(self) -> np.ndarray:
        return self.buffers.events[:self.buffers.counts[C_EVENTS]]

    def fates_in_order(self) -> list[Fate]:
        """The batch's fates up to its last release, in the order the pair takes them: at each
        release, master_to_slave's since the last, then slave_to_master's (netem/pair.py)."""
        rows = self.buffers.fated[:self.buffers.fated_counts[2]].tolist()
        return [fate_of(DIRECTIONS[d], *row) for d, *row in rows]

    def replay(self, pair, why: int) -> list[Fate]:
        """run.loop = "checked": the batch's events handed to the pair in order (each arrival
        submitted, at each release its fates taken); the fates it took. A batch the loop ended
        by leaving its last arrival to the pair ends with the pair given that arrival too."""
        events = self._events().tolist()
        decided = []
        for i, (kind, sender, at) in enumerate(events):
            if kind == ARRIVAL:
                pair.submit(SENDERS[sender], self.buffers.arrival(i), at)
            else:
                pair.release_due(at)
                decided.extend(pair.take_fates())
        return decided

    def hand_to(self, pair, last_arrival: bool = False) -> None:
        """The pair carries on from here (the Python loop takes over): each link from where the
        loop left its record, with the datagrams queued in the pool and its fates not yet taken;
        with `last_arrival`, the arrival the loop left to it."""
        for d, direction in enumerate(DIRECTIONS):
            _, _, pool, sizes = self.links[d]
            pair.links[direction].take_over(lambda slot, pool=pool, sizes=sizes: pool[slot, :sizes[slot]].tobytes(),
                                            int(self.buffers.fated_counts[d]))
        if last_arrival:
            i = len(self._events()) - 1
            _, sender, at = self._events()[i].tolist()
            pair.submit(SENDERS[sender], self.buffers.arrival(i), at)

    def clear(self) -> None:
        for link in self.links:
            link[1].scalars[0]["fates"] = 0
        self.buffers.counts[C_EVENTS] = 0
        self.buffers.fated_counts[:] = 0


def not_compiled(direction: str, cfg: LinkConfig) -> str | None:
    """What of a direction's config has no compiled path ("netem.<direction> has tc semantics", ...),
    or None: the compiled engines run it as netem/link.py does."""
    if cfg.semantics != "telemu":
        return f"netem.{direction} has tc semantics"
    return None  # telemu's own models only: tc-netem's need tc's semantics (netem/config.py)


def compiled_netem(pair, wires, clock: str, t0: int, checked: bool = False) -> CompiledNetem | str:
    """netem's compiled loop for a pair that has seen no packet yet, or why the Python loop runs."""
    from telemu.common.compiled_side import unsupported

    why = unsupported(None, "fixed", wires.master_side, wires.slave_side)  # numba, Linux, IPv4
    if why is not None:
        return why
    for direction in DIRECTIONS:
        what = not_compiled(direction, pair.links[direction].config)
        if what is not None:
            return f"{what}: it runs only in Python"
    return CompiledNetem(pair, wires, clock, t0, checked)
