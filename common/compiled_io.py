"""libc's clock and socket calls from compiled code: the I/O of the compiled real-time loops.

numba calls them directly, by name, with no interpreter between them
(docs/performance-log.md): waiting for a deadline is one
clock_nanosleep(TIMER_ABSTIME), reading a datagram one recvfrom, sending
one sendto. The loops themselves (master/compiled_loop.py,
slave/compiled_loop.py) share `begin_tick` and `end_tick` from here, netem
(netem/compiled_loop.py) the clock, the wait and the reading of addresses.

What they read and send goes into a batch (common/compiled_batch.py).
"""

from __future__ import annotations

import errno

import numpy as np
from numba import types

from telemu.common.adaptive import NONE, follower_report
from telemu.common.compiled_batch import BATCH_END, DRAIN_LIMIT, MAX_DATAGRAM, SIDE
from telemu.common.compiled_wire import CONTROL, FEEDBACK, accept, encode
from telemu.common.jit import entry_point, jit

# libc's symbols, resolved by name when numba links (so the loops can be cached); pointers are
# passed as intp, as the C ABI passes them.
_P, _I32 = types.intp, types.int32
_clock_gettime = types.ExternalFunction("clock_gettime", _I32(_I32, _P))
_clock_nanosleep = types.ExternalFunction("clock_nanosleep", _I32(_I32, _I32, _P, _P))
_recvfrom = types.ExternalFunction("recvfrom", _P(_I32, _P, types.uintp, _I32, _P, _P))
_sendto = types.ExternalFunction("sendto", _P(_I32, _P, types.uintp, _I32, _P, types.uint32))
_errno_location = types.ExternalFunction("__errno_location", types.CPointer(_I32)())
_ppoll = types.ExternalFunction("ppoll", _I32(_P, types.uintp, _P, _P))

TIMER_ABSTIME, MSG_DONTWAIT, MSG_PEEK, POLLIN = 1, 0x40, 0x02, 0x0001
EINTR, EAGAIN = errno.EINTR, errno.EAGAIN


@jit
def now_ns(clock, scratch):
    """clock_gettime(clock), ns (scratch[0:2] holds the timespec)."""
    _clock_gettime(clock, scratch.ctypes.data)
    return scratch[0] * 1_000_000_000 + scratch[1]


@jit
def wait_until(clock, deadline_ns, scratch):
    """Sleep to the absolute deadline (retrying after a signal); returns the lateness, ns."""
    scratch[2] = deadline_ns // 1_000_000_000
    scratch[3] = deadline_ns % 1_000_000_000
    while _clock_nanosleep(clock, TIMER_ABSTIME, scratch[2:].ctypes.data, 0) == EINTR:
        pass
    return now_ns(clock, scratch) - deadline_ns


@jit
def poll_fds(fds):
    """struct pollfd for each fd (POLLIN; a negative fd is ignored), one int64 each: fd | events << 32."""
    out = np.zeros(len(fds), np.int64)
    for i in range(len(fds)):
        out[i] = (fds[i] & 0xFFFFFFFF) | (POLLIN << 32)
    return out


@jit
def wait_readable(clock, deadline_ns, pollfds, scratch):
    """Sleep until the deadline or until one of `pollfds` is readable, whichever comes first."""
    remaining = deadline_ns - now_ns(clock, scratch)
    if remaining <= 0:
        return
    scratch[2] = remaining // 1_000_000_000
    scratch[3] = remaining % 1_000_000_000
    _ppoll(pollfds.ctypes.data, len(pollfds), scratch[2:].ctypes.data, 0)


@jit
def readable(fd, scratch):
    """Whether a datagram waits on fd (a peek that takes nothing)."""
    return _recvfrom(fd, scratch[7:].ctypes.data, 1, MSG_DONTWAIT | MSG_PEEK, 0, 0) >= 0


@jit
def drain(fd, peer, clock, t0, tick, batch, wire, rx):
    """Read what waits on fd from `peer` (at most DRAIN_LIMIT, and what the batch holds), each
    into the batch and through `accept`."""
    meta, counts, scratch, addr = batch.meta, batch.counts[0], batch.scratch, batch.address
    u8, u32, i64, f64 = batch.arrivals
    for _ in range(DRAIN_LIMIT):
        i = counts.arrivals
        if i == len(meta):
            return
        scratch[6] = 16
        n = _recvfrom(fd, u8[i].ctypes.data, MAX_DATAGRAM, MSG_DONTWAIT, addr.ctypes.data, scratch[6:].ctypes.data)
        if n < 0:
            count_read_error(counts)
            return
        if not same_peer(addr, peer):
            counts.foreign += 1
            continue
        at = now_ns(clock, scratch) - t0
        record = meta[i]
        record.tick, record.at_ns, record.length = tick, at, n
        counts.arrivals = i + 1
        accept((u8[i], u32[i], i64[i], f64[i]), n, at, tick, wire.kind, wire.limits, wire.fresh_ns,
               wire.takeover_ns, wire.session, rx, wire.schedule, record)


@jit
def count_read_error(counts):
    """A read that failed: counted (in a COUNTS record, or netem's) unless it only found nothing
    (EAGAIN) or met a signal."""
    error = _errno_location()[0]
    if error != EAGAIN and error != EINTR:
        counts.recv_errors += 1


@jit
def same_peer(address, peer):
    """Whether two struct sockaddr_in name the same IPv4 address and port."""
    for b in range(2, 8):
        if address[b] != peer[b]:
            return False
    return True


@jit
def begin_tick(k, phase, late, io, batch, wire, rx):
    """Wait for tick k and read what waits, unless `phase` is 1 (done already, `late` ns late);
    (its lateness, SIDE if the loop must return first, else BATCH_END). `io` is a LoopIo, `batch`
    BatchArrays (common/compiled_batch.py)."""
    if phase == 0:
        late = wait_until(io.clock, io.t0 + k * io.period_ns, batch.scratch)
        drain(io.fd, io.peer, io.clock, io.t0, k, batch, wire, rx)
        if io.side_fd >= 0 and readable(io.side_fd, batch.scratch):
            return late, SIDE
    return late, BATCH_END


@jit
def end_tick(k, j, late, now, io, batch, wire, rx, history):
    """Send tick k's datagram (batch tick j, sent at `now`), encoded from `history`, and note it;
    True if the batch must end, for the next tick's datagrams might not fit. With the adaptive
    regulator it carries the side's schedule block: the master's announcement, the slave's
    report (`follower_report`, on its regulator rx)."""
    sent = batch.sent
    outgoing = CONTROL if wire.kind == FEEDBACK else FEEDBACK  # the master hears feedback and sends control
    sched = wire.schedule
    a, b, c = NONE, 0, 0
    if sched.on and outgoing == CONTROL:
        m = sched.leader[0]
        a, b, c = m.announced_at, m.announced_control, m.announced_feedback
    elif sched.on:
        a, b, c = follower_report(sched.numbers, sched.follower, rx, k)
    n = encode((sent[0][j], sent[1][j], sent[2][j], sent[3][j]), outgoing, wire.own_session, k, now, history, k,
               (sched.on, a, b, c))
    send(io.fd, io.peer, batch, j, n)
    meta = batch.ticks[j]
    meta.lateness_ns, meta.at_ns, meta.sent_bytes = late, now, n
    return batch.counts[0].arrivals + DRAIN_LIMIT > len(batch.meta)


@jit
def send(fd, peer, batch, j, n):
    """Send the batch's datagram of tick j (n bytes) to peer; a failure is counted, as the shell does."""
    if _sendto(fd, batch.sent[0][j].ctypes.data, n, 0, peer.ctypes.data, 16) < 0:
        batch.counts[0].send_errors += 1


def compiled_entry(function, arguments: tuple):
    """Call `function` once with `arguments` (loading or compiling it), and return its compiled
    entry point for their types: calling that skips numba's dispatch, which types every argument
    on every call (for a namedtuple in a tuple, in Python: 230 µs for netem's against 11 µs)."""
    function(*arguments)
    return entry_point(function, arguments)
