"""netem's compiled real-time loop (docs/realtime.md): read, schedule and release, all compiled.

`run_until` serves both directions until a time, as netem/shell.py's Python
loop does: it wakes at the next release, at the latest `ahead_ns` later
when arrivals may wait in their sockets (the delay floor is 2 ms or more and
the kernel stamps each arrival), else also for each arrival; reads every
datagram waiting, at its kernel stamp; schedules each with
netem/compiled.py (the link's own Generator, in the link's order) and sends
what is due, with libc's calls (common/compiled_io.py).

Every wake is logged as events (each arrival, then one release time), and
at each release the fates decided are gathered in the order the NetemPair
would take them; the shell writes those (`fates_in_order`). With run.loop =
"checked" it hands the events to the pair as well, which decides each fate
again, and each must be the loop's, field for field, or the run goes on in
Python. When the Python loop takes over, the pair carries on from the
loop's state (`hand_to`: each direction's queue, counters, models and
generator, as netem/link.py's `LinkState`).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numba import types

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
from telemu.netem.compiled import (
    F_LAST_DELAY_S,
    F_LAST_MS,
    F_MAX_MS,
    F_MIN_MS,
    F_SIZE,
    F_SUM_MS,
    L_BAD,
    L_BN_HEAD,
    L_BN_LEN,
    L_CORRUPTED,
    L_COUNT,
    L_DELIVERED,
    L_DROPPED,
    L_DUPLICATED,
    L_FREE_NS,
    L_HAS_LAST,
    L_LAST_SCHED,
    L_LOST,
    L_NCOPIES,
    L_NEWEST_REL,
    L_NFATES,
    L_ORDER,
    L_RECEIVED,
    L_REORDERED,
    L_SIZE,
    L_TRACE_AT,
    link_params,
    not_compiled,
    release_due,
    submit,
)
from telemu.netem.link import MAX_IN_FLIGHT, OUTCOMES, Fate, LinkState, LinkStats, Outcome

POOL = 4096
"""Datagrams held per direction. A wake that could need more hands the run to Python, whose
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
_OUTCOME = tuple(Outcome(o) for o in OUTCOMES)
"""The compiled path's outcome numbers, as the Link's Outcomes."""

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
        self.fated = np.zeros((2 * FATES, 7), np.int64)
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
    False if the last one logged is left to Python (a sequence id beyond 2^63, an empty
    datagram, or no free slot for its copies)."""
    events, arrivals, sizes, counts, msghdr, iovec, control, address, scratch, _, _ = buffers
    rng, lp, li, lf, heap, copies, bottleneck, fates, pool, pool_sizes, _due = link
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
        seq = -1 if n < 24 else i64[e, 1]
        first = li[L_NCOPIES]  # the copies it makes take the next slots of the ring
        if seq < -1 or n == 0 or pool_sizes[first % len(copies)] >= 0 or pool_sizes[(first + 1) % len(copies)] >= 0:
            return False  # a u64 sequence id beyond int64, an empty datagram, or no room
        submit(rng, lp, li, lf, heap, copies, bottleneck, fates, seq, n, at, MAX_IN_FLIGHT)
        for c in range(first, li[L_NCOPIES]):
            slot = c % len(copies)
            pool[slot, :n] = u8[e, :n]
            pool_sizes[slot] = n
    return True


@jit
def _release(fd, peer, link, now, counts):
    """Send every copy of one direction due by `now`, a flipped bit flipped, as Link.release_due."""
    _rng, _lp, li, lf, heap, copies, _bottleneck, fates, pool, pool_sizes, due = link
    if len(heap) == 0 or heap[0][0] > now:
        return
    m = release_due(li, lf, heap, copies, fates, now, due)
    for j in range(m):
        slot = due[j]
        bit = copies[slot, 4]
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
        if counts[C_EVENTS] + 2 * DRAIN_LIMIT + 2 >= len(events) or max(m2s[2][L_NFATES], s2m[2][L_NFATES]) >= POOL:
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
    fates, decided = link[7], link[2][L_NFATES]
    at = fated_counts[2]
    for i in range(fated_counts[d], decided):
        fated[at, 0] = d
        fated[at, 1:] = fates[i]
        at += 1
    fated_counts[d], fated_counts[2] = decided, at


@jit
def heap_rows(heap):
    """A queue's heap as an array, in its order. Read from the interpreter, a typed list first has
    numba compile its iterator, a quarter of a second that would stall the releases at the
    hand-over; this is cached, and loaded by `prepare`."""
    out = np.empty((len(heap), 3), np.int64)
    for j in range(len(heap)):
        out[j, 0], out[j, 1], out[j, 2] = heap[j]
    return out


@jit
def _next_release(m2s, s2m, t0, otherwise):
    """The earliest release queued (on the clock), or `otherwise`."""
    out = otherwise
    for link in (m2s, s2m):
        heap = link[4]
        if len(heap) > 0 and t0 + heap[0][0] < out:
            out = t0 + heap[0][0]
    return out


class CompiledNetem:
    """Both directions' arrays and netem's I/O; `run` serves until a time."""

    def __init__(self, pair, wires, clock: str, t0: int, checked: bool = False):
        self.pace = CHECKED_PACE if checked else PACE
        self.buffers = Buffers()
        self.configs = tuple(pair.links[d].config for d in DIRECTIONS)
        self.links = tuple(self._link(pair.links[d].config, pair.links[d].seed) for d in DIRECTIONS)
        self._io = (wires.master_side.fileno(), sockaddr(wires.master), wires.slave_side.fileno(),
                    sockaddr(wires.slave), wires.control.fileno() if wires.control is not None else -1,
                    CLOCKS[clock], t0)

    @staticmethod
    def _link(cfg, seed: int) -> tuple:
        """One direction at its start, as a new Link is."""
        li = np.zeros(L_SIZE, np.int64)
        li[L_LAST_SCHED], li[L_NEWEST_REL] = -(1 << 62), -1
        heap = numba.typed.List.empty_list(types.UniTuple(types.int64, 3))
        return (np.random.default_rng(seed), link_params(cfg), li, np.zeros(F_SIZE), heap,
                np.zeros((POOL, 5), np.int64), np.zeros(max(1, cfg.queue_limit), np.int64),
                np.zeros((FATES, 6), np.int64), np.zeros((POOL, MAX_DATAGRAM), np.uint8),
                np.full(POOL, -1, np.int64), np.zeros(POOL, np.int64))
        # (rng, params, ints, floats, heap, copies, bottleneck, fates, pool, pool sizes (-1: free), due)

    def prepare(self) -> None:
        """Load the loop from numba's cache (or compile it) with a call that serves nothing."""
        self._arguments = (tuple(self.pace[1:]), self._io, self.buffers.as_tuple(), *self.links)
        self._run = compiled_entry(run_until, (0, 0, 0, 0, *self._arguments))
        heap_rows(self.links[0][4])  # loaded now, not when a hand-over needs it

    def set_epoch(self, t0: int) -> None:
        """The run's epoch, once the go has fixed it (common/readiness.py)."""
        self._io = (*self._io[:6], t0)
        self._arguments = (self._arguments[0], self._io, *self._arguments[2:])

    def run(self, soft_ns: int, hard_ns: int, ahead_ns: int, idle_ns: int) -> int:
        return self._run(soft_ns, hard_ns, ahead_ns, idle_ns, *self._arguments)

    def fates(self, d: int) -> np.ndarray:
        """The fates direction d decided since the last `clear`: [n, seq, arrival, scheduled, released, outcome]."""
        li, fates = self.links[d][2], self.links[d][7]
        return fates[:li[L_NFATES]]

    def _events(self) -> np.ndarray:
        return self.buffers.events[:self.buffers.counts[C_EVENTS]]

    def fates_in_order(self) -> list[Fate]:
        """The batch's fates up to its last release, in the order the pair takes them: at each
        release, master_to_slave's since the last, then slave_to_master's (netem/pair.py)."""
        rows = self.buffers.fated[:self.buffers.fated_counts[2]].tolist()
        return [Fate(DIRECTIONS[d], n, seq, arrival, scheduled, released, _OUTCOME[o])
                for d, n, seq, arrival, scheduled, released, o in rows]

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

    def link_state(self, d: int) -> LinkState:
        """Direction d as its Link would hold it now; its fates not yet taken are those since
        the batch's last release."""
        rng, _, li, lf, heap, copies, bottleneck, _, pool, pool_sizes, _ = self.links[d]
        queue = []
        for release, order, i in heap_rows(heap).tolist():
            n, seq, arrival, outcome, bit = copies[i].tolist()
            data = bytearray(pool[i, :pool_sizes[i]].tobytes())
            if bit >= 0:  # the loop flips it on the way out, the Link on the way in
                data[bit // 8] ^= 1 << (bit % 8)
            queue.append((release, order, n, seq, arrival, bytes(data), _OUTCOME[outcome]))
        head, size = int(li[L_BN_HEAD]), len(bottleneck)
        taken, direction = int(self.buffers.fated_counts[d]), DIRECTIONS[d]
        return LinkState(
            self.configs[d], rng.bit_generator.state, int(li[L_COUNT]), int(li[L_ORDER]), int(li[L_LAST_SCHED]),
            int(li[L_NEWEST_REL]), int(li[L_FREE_NS]),
            tuple(int(bottleneck[(head + j) % size]) for j in range(li[L_BN_LEN])), tuple(queue),
            float(lf[F_LAST_DELAY_S]) if li[L_HAS_LAST] else None, int(li[L_BAD]), int(li[L_TRACE_AT]),
            self.link_stats(d),
            tuple(Fate(direction, n, seq, a, s, r, _OUTCOME[o]) for n, seq, a, s, r, o in
                  self.fates(d)[taken:].tolist()))

    def link_stats(self, d: int) -> LinkStats:
        """Direction d's counts, as its Link's `stats`."""
        li, lf = self.links[d][2], self.links[d][3]
        queued = int(li[L_NCOPIES] - li[L_DELIVERED])  # every copy queued, less those released (len(heap))
        return LinkStats(int(li[L_RECEIVED]), int(li[L_DELIVERED]), int(li[L_LOST]), int(li[L_DUPLICATED]),
                         int(li[L_CORRUPTED]), int(li[L_DROPPED]), int(li[L_REORDERED]), queued,
                         float(lf[F_LAST_MS]), float(lf[F_MIN_MS]), float(lf[F_MAX_MS]), float(lf[F_SUM_MS]))

    def share_stats(self, pair) -> None:
        """The pair's counts made the loop's, for what reads them (telemetry, `telemu ctl stats`)."""
        for d, direction in enumerate(DIRECTIONS):
            pair.links[direction].stats = self.link_stats(d)

    def hand_to(self, pair, last_arrival: bool = False) -> None:
        """The pair carries on from here (the Python loop takes over): each direction's state,
        its fates not yet taken and, with `last_arrival`, the arrival the loop left to it."""
        for d, direction in enumerate(DIRECTIONS):
            pair.links[direction].resume(self.link_state(d))
        if last_arrival:
            i = len(self._events()) - 1
            _, sender, at = self._events()[i].tolist()
            pair.submit(SENDERS[sender], self.buffers.arrival(i), at)

    def clear(self) -> None:
        for link in self.links:
            link[2][L_NFATES] = 0
        self.buffers.counts[C_EVENTS] = 0
        self.buffers.fated_counts[:] = 0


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
