"""The compiled virtual-time kernel: the cores' equations, compiled by numba (docs/performance.md).

This mirrors, function for function, what the sans-I/O cores do in virtual
time (telemu/virtual_driver.py driving master/core.py, slave/core.py,
common/regulator.py, common/endpoint.py and netem/link.py), with state in
arrays instead of objects. It is an accelerator, not a second truth: every
float operation is written in the cores' order, numba calls the same libm
and draws from the same numpy Generator, and tests/test_compiled.py holds
it to byte-identical run directories against the cores for every
configuration it accepts. telemu/compiled_driver.py says which those are,
prepares the arrays and turns the results back into records.

What virtual time lets it skip: one session per sender and no key, so the
session rules reduce to freshness before the first datagram; datagrams are
never encoded, since a receiver can read a sender's samples from its
history, and a corrupted datagram's rejection is looked up in a table the
real codec made (CORRUPTION).
"""

from __future__ import annotations

import heapq
import math

import numba
import numpy as np

from common.compiled_core import (  # noqa: F401  (the regulator's indices are read through this module)
    EMPTY, EXPIRED, FRESH, INVALID, MISSING, R_ADOPTED, R_AHEAD, R_DUP, R_KNOWN, R_LATE, R_LOWEST, R_LOWEST_SET,
    R_MAXOCC, R_MISSED_N, R_NEXT, R_OCC, R_PACKETS, R_PLAYED, R_RESCUED, R_SIZE, R_STALE, R_STARTED, R_STORED,
    R_UNDERRUNS, RUNNING, SAFE_HOLD, arm_step, fire, interpolate, load_torque, model_step, pid_update, play,
    saturate, store, watchdog)
from master.compiled import master_tick
from slave.compiled import slave_tick

# Fate outcomes, as telemu/compiled_driver.py names them.
DELIVERED, EXTRA_COPY, CORRUPTED, LOST, DROPPED = 0, 1, 2, 3, 4
# Arrival statuses; the codec's reasons follow from FIRST_REASON (telemu/compiled_driver.py).
OK, DUP, IMPLAUSIBLE, NOT_FRESH, FIRST_REASON = 0, 1, 2, 3, 4

# Link counters.
L_COUNT, L_ORDER, L_LAST_SCHED, L_NEWEST_REL, L_FREE_NS, L_RECEIVED, L_DELIVERED, L_LOST = 0, 1, 2, 3, 4, 5, 6, 7
L_DUPLICATED, L_CORRUPTED, L_DROPPED, L_REORDERED, L_BAD, L_TRACE_AT, L_HAS_LAST, L_BN_HEAD, L_BN_LEN, L_NFATES = \
    8, 9, 10, 11, 12, 13, 14, 15, 16, 17
L_NCOPIES, L_SIZE = 18, 19
# Link floats.
F_LAST_DELAY_S, F_LAST_MS, F_MIN_MS, F_MAX_MS, F_SUM_MS, F_SIZE = 0, 1, 2, 3, 4, 5


@numba.njit(cache=True)
def py_round(x):
    """Python's round(x) for a float: half to even."""
    r = math.floor(x)
    diff = x - r
    if diff > 0.5 or (diff == 0.5 and r % 2.0 == 1.0):
        r += 1.0
    return np.int64(r)


# --- netem: one direction (netem/link.py, netem/models.py) ---------------------------------

@numba.njit(cache=True)
def lost(rng, lp, li):
    """LossModel.lost; li[L_BAD] is Gilbert-Elliott's state."""
    if lp.loss_kind == 0:
        return rng.random() < lp.p
    if li[L_BAD]:
        li[L_BAD] = 1 if rng.random() >= lp.r else 0
    else:
        li[L_BAD] = 1 if rng.random() < lp.p else 0
    return rng.random() >= (lp.h if li[L_BAD] else lp.k)


@numba.njit(cache=True)
def delay_s(rng, lp, li, lf):
    """DelayModel.sample, then the correlation of Link._next_delay_s."""
    kind = lp.delay_kind
    if kind == 0:
        d = lp.d0 / 1000.0
    elif kind == 1:
        d = (lp.d0 + (lp.d1 - lp.d0) * rng.random()) / 1000.0
    elif kind == 2:
        while True:
            x = rng.normal(lp.d0, lp.d1)
            if x >= 0:
                d = min(x, lp.max_delay_ms) / 1000.0
                break
    elif kind == 3:
        x = lp.d0 * min((1.0 - rng.random()) ** (-1.0 / lp.d1), lp.max_delay_ms / lp.d0)
        cap = lp.d2 if lp.d2 != 0.0 else lp.max_delay_ms
        d = min(x, cap) / 1000.0
    else:
        d = lp.trace[li[L_TRACE_AT]] / 1000.0
        li[L_TRACE_AT] = (li[L_TRACE_AT] + 1) % len(lp.trace)
    rho = lp.rho
    if rho != 0.0 and li[L_HAS_LAST]:
        d = rho * lf[F_LAST_DELAY_S] + (1.0 - rho) * d
    lf[F_LAST_DELAY_S] = d
    li[L_HAS_LAST] = 1
    return d


@numba.njit(cache=True)
def through_bottleneck(lp, li, bottleneck, size, now):
    """Link._through_bottleneck: when the packet leaves, or -1 if the queue is full."""
    while li[L_BN_LEN] > 0 and bottleneck[li[L_BN_HEAD]] <= now:
        li[L_BN_HEAD] = (li[L_BN_HEAD] + 1) % len(bottleneck)
        li[L_BN_LEN] -= 1
    if li[L_BN_LEN] >= lp.queue_limit:
        return -1
    start = max(now, li[L_FREE_NS])
    li[L_FREE_NS] = start + py_round(size * 8 / (lp.rate_kbps * 1e3) * 1e9)
    bottleneck[(li[L_BN_HEAD] + li[L_BN_LEN]) % len(bottleneck)] = li[L_FREE_NS]
    li[L_BN_LEN] += 1
    return li[L_FREE_NS]


@numba.njit(cache=True)
def fate(fates, li, n, seq, arrival, scheduled, released, outcome):
    i = li[L_NFATES]
    fates[i, 0], fates[i, 1], fates[i, 2], fates[i, 3], fates[i, 4], fates[i, 5] = \
        n, seq, arrival, scheduled, released, outcome
    li[L_NFATES] = i + 1


@numba.njit(cache=True)
def submit(rng, lp, li, lf, heap, copies, bottleneck, fates, seq, size, now, max_in_flight):
    """Link.submit of the datagram of `seq` (`size` bytes) at `now`."""
    n = li[L_COUNT]
    li[L_COUNT] += 1
    li[L_RECEIVED] += 1
    if lost(rng, lp, li):
        li[L_LOST] += 1
        fate(fates, li, n, seq, now, -1, -1, LOST)
        return
    extra = lp.duplicate != 0.0 and rng.random() < lp.duplicate
    for c in range(2 if extra else 1):
        outcome = EXTRA_COPY if c == 1 else DELIVERED
        if c == 1:
            li[L_DUPLICATED] += 1
        bit = -1
        if lp.corrupt != 0.0 and rng.random() < lp.corrupt:
            bit = rng.integers(0, size * 8)
            outcome = CORRUPTED
            li[L_CORRUPTED] += 1
        if len(heap) >= max_in_flight:
            departs = -1
        elif lp.rate_kbps != 0.0:
            departs = through_bottleneck(lp, li, bottleneck, size, now)
        else:
            departs = now
        if departs == -1:
            li[L_DROPPED] += 1
            fate(fates, li, n, seq, now, -1, -1, DROPPED)
            continue
        release = departs + py_round(delay_s(rng, lp, li, lf) * 1e9)
        if lp.fifo and release < li[L_LAST_SCHED]:
            release = li[L_LAST_SCHED]
        li[L_LAST_SCHED] = max(li[L_LAST_SCHED], release)
        li[L_ORDER] += 1
        i = li[L_NCOPIES]
        li[L_NCOPIES] = i + 1
        copies[i, 0], copies[i, 1], copies[i, 2], copies[i, 3], copies[i, 4] = n, seq, now, outcome, bit
        heapq.heappush(heap, (release, li[L_ORDER], i))


@numba.njit(cache=True)
def release_due(li, lf, heap, copies, fates, now, out):
    """Link.release_due: the copies due by `now`, into `out`; returns how many."""
    m = 0
    while len(heap) > 0 and heap[0][0] <= now:
        release, _, i = heapq.heappop(heap)
        n, seq, arrival, outcome = copies[i, 0], copies[i, 1], copies[i, 2], copies[i, 3]
        out[m] = i
        m += 1
        if n < li[L_NEWEST_REL]:
            li[L_REORDERED] += 1
        else:
            li[L_NEWEST_REL] = n
        delay_ms = (now - arrival) / 1e6
        li[L_DELIVERED] += 1
        lf[F_LAST_MS] = delay_ms
        lf[F_SUM_MS] += delay_ms
        if li[L_DELIVERED] == 1 or delay_ms < lf[F_MIN_MS]:
            lf[F_MIN_MS] = delay_ms
        if delay_ms > lf[F_MAX_MS]:
            lf[F_MAX_MS] = delay_ms
        fate(fates, li, n, seq, arrival, release, now, outcome)
    return m


# --- a receiver (common/endpoint.py) ---------------------------------------------------------

@numba.njit(cache=True)
def receive(ri, cell_seq, cell_value, own_arrived, packet_seen, missed, history, limits, seq, now, T_ns,
            fresh_ns):
    """Inbox.receive of a genuine datagram of `seq` (virtual time: one sender session, no key)."""
    count = min(seq + 1, 32)
    for component in range(history.shape[1]):
        limit = limits[component]
        lo = history[seq, component]
        hi = lo
        for s in range(seq - count + 1, seq + 1):
            v = history[s, component]
            lo = min(lo, v)
            hi = max(hi, v)
        if not (-limit <= lo and hi <= limit):
            return IMPLAUSIBLE
    if ri[R_ADOPTED] == 0:
        if abs(now - seq * T_ns) > fresh_ns:
            return NOT_FRESH
        ri[R_ADOPTED] = 1
    before = ri[R_DUP]
    store(ri, cell_seq, cell_value, own_arrived, packet_seen, missed, history[seq::-1], seq, count)
    return DUP if ri[R_DUP] != before else OK


# --- the reference and the ideal loop (master/references.py, master/ideal.py) ----------------

@numba.njit(cache=True)
def reference_values(kind, p, table, n, T):
    """r(k T) for k < n, as Reference.value gives it: kind 0 steps, 1 trapezoid, 2 sine, 3 chirp,
    4 waypoints or a CSV (both tables); p holds the kind's numbers."""
    out = np.empty(n)
    for k in range(n):
        t = k * T
        if kind == 0:
            r = 0.0
            for j in range(table.shape[0]):
                if t < table[j, 0]:
                    break
                r = table[j, 1]
        elif kind == 1:  # p = [start_s]; table = one cycle
            r = 0.0 if t < p[0] else interpolate(table, (t - p[0]) % table[-1, 0])
        elif kind == 2:  # p = [offset, amplitude, frequency, phase]
            r = p[0] + p[1] * math.sin(2 * math.pi * p[2] * t + p[3])
        elif kind == 3:  # p = [amplitude, f0, f1, sweep]
            d = p[3]
            if t <= d:
                cycles = p[1] * t + (p[2] - p[1]) * t * t / (2 * d)
            else:
                cycles = (p[1] + p[2]) * d / 2 + p[2] * (t - d)
            r = p[0] * math.sin(2 * math.pi * cycles)
        else:
            r = interpolate(table, t)
        out[k] = r
    return out


@numba.njit(cache=True)
def ideal_values(reference, pid, zoh):
    """master.ideal.IdealLoop under C, the PID: theta_ideal(k) for each r(k)."""
    model = np.zeros(2)
    out = np.empty(len(reference))
    for k in range(len(reference)):
        theta = model[0]
        out[k] = theta
        model_step(model, zoh, pid_update(pid, reference[k] - theta))
    return out


# --- the whole run ---------------------------------------------------------------------------

@numba.njit(cache=True)
def run(n_ticks, T, T_ns, reference, m2s, s2m, rng_m2s, rng_s2m, reg, ctl, sl, master, slave, corruption, out):
    """Both endpoints and both directions for n_ticks; every record into the arrays of `out`.

    `reg` = (cells, L_c, L_f, fixed, fresh_ns, watchdog_c, watchdog_f, max_in_flight);
    `ctl` = the master's controller (kind, PID, gains, ZOH, L_rt, smo offset, limit);
    `sl` = the slave (nominal ZOH, MTC, actual arm, load, limits); `master` and `slave` their
    states at tick 0 (master/compiled.py, slave/compiled.py).
    """
    cells, L_c, L_f, fixed, fresh_ns, wd_c, wd_f, max_in_flight = reg
    (master_f, master_i, slave_f, slave_i, fates_m2s, fates_s2m, arrivals_slave, arrivals_master,
     statuses, tallies) = out
    # netem
    heaps = ([(np.int64(0), np.int64(0), np.int64(0))], [(np.int64(0), np.int64(0), np.int64(0))])
    heaps[0].pop()
    heaps[1].pop()
    lis = (np.zeros(L_SIZE, np.int64), np.zeros(L_SIZE, np.int64))
    lfs = (np.zeros(F_SIZE), np.zeros(F_SIZE))
    for li in lis:
        li[L_LAST_SCHED] = -(1 << 62)
        li[L_NEWEST_REL] = -1
    copies = (np.zeros((2 * n_ticks + 1, 5), np.int64), np.zeros((2 * n_ticks + 1, 5), np.int64))
    bottlenecks = (np.zeros(max(1, m2s.queue_limit), np.int64), np.zeros(max(1, s2m.queue_limit), np.int64))
    due = np.zeros(2 * n_ticks + 2, np.int64)
    # receivers: slave (control, width 1), master (feedback, width 2)
    ris = (np.zeros(R_SIZE, np.int64), np.zeros(R_SIZE, np.int64))
    cell_seqs = (np.full(cells, EMPTY, np.int64), np.full(cells, EMPTY, np.int64))
    cell_values = (np.zeros((cells, 1)), np.zeros((cells, 2)))
    owns = (np.full(cells, EMPTY, np.int64), np.full(cells, EMPTY, np.int64))
    seens = (np.full(cells, EMPTY, np.int64), np.full(cells, EMPTY, np.int64))
    misseds = (np.zeros(cells + 2, np.int64), np.zeros(cells + 2, np.int64))
    helds = (np.zeros(1), np.zeros(2))
    for ri in ris:
        ri[R_KNOWN] = -1
        ri[R_STARTED] = 1 if fixed else 0
    n_arrivals = np.zeros(2, np.int64)
    # histories: what each sender sent, by seq (the master's u; the slave's feedback sample)
    u_history = np.zeros((n_ticks, 1))
    fb_history = np.zeros((n_ticks, 2))
    limits_c = np.array([sl.i_max])
    limits_f = np.array([sl.max_angle, sl.max_speed])
    for k in range(n_ticks):
        now = k * T_ns
        # netem releases what is due into the receivers: master_to_slave first, as NetemPair does.
        for direction in range(2):
            li, lf, heap, cp = lis[direction], lfs[direction], heaps[direction], copies[direction]
            if len(heap) == 0 or heap[0][0] > now:
                continue
            fates = fates_m2s if direction == 0 else fates_s2m
            m = release_due(li, lf, heap, cp, fates, now, due)
            r = direction  # 0: the slave receives, 1: the master
            ri, arrivals = ris[r], (arrivals_slave if r == 0 else arrivals_master)
            history, limits = (u_history, limits_c) if r == 0 else (fb_history, limits_f)
            sender_session = ctl.session if r == 0 else sl.session
            for j in range(m):
                i = due[j]
                seq, bit = cp[i, 1], cp[i, 4]
                a = n_arrivals[r]
                n_arrivals[r] = a + 1
                arrivals[a, 0] = k
                if bit >= 0:
                    reason, logged_seq = corruption_of(corruption, r, min(seq + 1, 32), bit, seq)
                    arrivals[a, 1], arrivals[a, 2], arrivals[a, 3], arrivals[a, 4] = logged_seq, -1, reason, 0
                    statuses[r, reason] += 1
                    continue
                status = receive(ri, cell_seqs[r], cell_values[r], owns[r], seens[r], misseds[r], history,
                                 limits, seq, now, T_ns, fresh_ns)
                statuses[r, status] += 1
                delay = now - seq * T_ns if status <= DUP else 0
                arrivals[a, 1], arrivals[a, 2], arrivals[a, 3], arrivals[a, 4] = seq, sender_session, status, delay

        # the slave's tick (slave/core.py), then the master's (master/core.py)
        rx = (ris[0], cell_seqs[0], cell_values[0], owns[0], seens[0], misseds[0], helds[0])
        played = slave_tick(k, T, sl, slave, rx, L_c, fixed, wd_c, slave_f[k], fb_history[k])
        ri = ris[0]
        slave_i[k, 0], slave_i[k, 1], slave_i[k, 2], slave_i[k, 3] = \
            slave[0][0], played, ri[R_OCC], ri[R_UNDERRUNS]
        submit(rng_s2m, s2m, lis[1], lfs[1], heaps[1], copies[1], bottlenecks[1], fates_s2m, k,
               28 + 16 * min(k + 1, 32), now, max_in_flight)
        rx = (ris[1], cell_seqs[1], cell_values[1], owns[1], seens[1], misseds[1], helds[1])
        played, u = master_tick(k, T, ctl, master, rx, L_f, fixed, wd_f, reference[k], master_f[k])
        u_history[k, 0] = u
        ri = ris[1]
        master_i[k, 0], master_i[k, 1], master_i[k, 2], master_i[k, 3] = \
            master[0][0], played, ri[R_OCC], ri[R_UNDERRUNS]
        submit(rng_m2s, m2s, lis[0], lfs[0], heaps[0], copies[0], bottlenecks[0], fates_m2s, k,
               28 + 8 * min(k + 1, 32), now, max_in_flight)

    # What the cores' stats() would say: the regulators', the links', and the endpoints' own.
    for r in range(2):
        tallies[r, :R_SIZE] = ris[r]
    for d in range(2):
        tallies[2 + d, :L_SIZE] = lis[d]
    tallies[4, 0], tallies[4, 1], tallies[4, 2], tallies[4, 3] = slave[0][2], slave[0][3], master[0][2], master[0][3]
    tallies[4, 4], tallies[4, 5] = n_arrivals[0], n_arrivals[1]
    return lfs[0], lfs[1]


@numba.njit(cache=True)
def corruption_of(table, receiver, count, bit, seq):
    """The codec's reason for a datagram with one bit flipped, and the seq its header then shows.
    table[r, count, bit] covers the first four bytes (version, kind, flags, count); a flip past
    them fails the CRC, whose code is table[r, 0, 0]. A flip in the top bit of seq shows as a
    negative int64 here (telemu/compiled_driver.py reads it back unsigned)."""
    reason = table[receiver, count, bit] if bit < 32 else table[receiver, 0, 0]
    logged = seq
    if 64 <= bit < 128:
        logged = seq ^ (np.int64(1) << (bit - 64))
    return reason, logged
