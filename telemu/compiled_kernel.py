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

EMPTY = -1
# Fate outcomes, as telemu/compiled_driver.py names them.
DELIVERED, EXTRA_COPY, CORRUPTED, LOST, DROPPED = 0, 1, 2, 3, 4
# Arrival statuses; the codec's reasons follow from FIRST_REASON (telemu/compiled_driver.py).
OK, DUP, IMPLAUSIBLE, NOT_FRESH, FIRST_REASON = 0, 1, 2, 3, 4
# States and their events (common/states.py).
RUNNING, DEGRADED, SAFE_HOLD = 0, 1, 2
FRESH, MISSING, EXPIRED, INVALID = 0, 1, 2, 3

# Regulator counters and scalars, in one int64 array per receiver.
R_KNOWN, R_NEXT, R_STARTED, R_LOWEST, R_LOWEST_SET = 0, 1, 2, 3, 4
R_PACKETS, R_DUP, R_STORED, R_PLAYED, R_RESCUED, R_UNDERRUNS, R_LATE, R_STALE, R_AHEAD = 5, 6, 7, 8, 9, 10, 11, 12, 13
R_OCC, R_MAXOCC, R_ADOPTED, R_MISSED_N, R_SIZE = 14, 15, 16, 17, 18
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


@numba.njit(cache=True)
def saturate(u, limit):
    return limit if u > limit else -limit if u < -limit else u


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


# --- the delay regulator (common/regulator.py) ---------------------------------------------

@numba.njit(cache=True)
def count_past(ri, missed, lo, hi):
    """DelayRegulator._count_past. `missed` holds the sequences that underran, ascending (playout
    adds them one tick at a time): those in lo..hi are a contiguous block of it."""
    n = ri[R_MISSED_N]
    late = 0
    if n > 0:
        i = np.searchsorted(missed[:n], lo, side="left")
        j = np.searchsorted(missed[:n], hi, side="right")
        late = j - i
        if late > 0:
            missed[i:n - late] = missed[j:n]
            ri[R_MISSED_N] = n - late
    ri[R_LATE] += late
    ri[R_STALE] += hi - lo + 1 - late


@numba.njit(cache=True)
def store(ri, cell_seq, cell_value, own_arrived, packet_seen, missed, history, seq, count):
    """DelayRegulator.store of the packet of `seq` carrying history[seq], history[seq-1], ..."""
    n = len(cell_seq)
    slot = seq % n
    if packet_seen[slot] == seq:
        ri[R_DUP] += 1
        return
    packet_seen[slot] = seq
    ri[R_PACKETS] += 1
    oldest = max(seq - count + 1, 0)
    started = ri[R_STARTED] == 1
    if not started and (ri[R_LOWEST_SET] == 0 or oldest < ri[R_LOWEST]):
        ri[R_LOWEST] = oldest
        ri[R_LOWEST_SET] = 1
        ri[R_KNOWN] = min(ri[R_KNOWN], oldest - 1)
    floor = ri[R_NEXT] if started else ri[R_LOWEST]
    if seq >= floor:
        own_arrived[slot] = seq
    else:
        count_past(ri, missed, oldest, seq)
        return
    if oldest < floor:
        count_past(ri, missed, oldest, floor - 1)
    top = seq
    if seq >= floor + n:
        ri[R_AHEAD] += min(seq - (floor + n) + 1, seq - oldest + 1)
        top = floor + n - 1
    known = max(ri[R_KNOWN], floor - 1)
    for s in range(top, max(known, oldest - 1), -1):
        c = s % n
        if cell_seq[c] != s:
            cell_seq[c] = s
            cell_value[c, :] = history[s, :]
            ri[R_STORED] += 1
            ri[R_OCC] += 1
    while known < top and cell_seq[(known + 1) % n] == known + 1:
        known += 1
    ri[R_KNOWN] = known
    if ri[R_OCC] > ri[R_MAXOCC]:
        ri[R_MAXOCC] = ri[R_OCC]


@numba.njit(cache=True)
def play(ri, cell_seq, cell_value, own_arrived, missed, held, tick, delay, fixed):
    """DelayRegulator.play at `tick`: the seq played (-1 if held) and whether it underran;
    the value is left in `held`."""
    n = len(cell_seq)
    if ri[R_STARTED] == 0:
        low = ri[R_LOWEST]
        if ri[R_LOWEST_SET] == 0 or ri[R_KNOWN] - low + 1 < delay:
            return -1, False
        nxt = low
        ri[R_STARTED] = 1
    else:
        due = tick - delay if fixed else ri[R_NEXT]
        if due < 0:
            return -1, False
        nxt = due
    ri[R_NEXT] = nxt + 1
    c = nxt % n
    if cell_seq[c] == nxt:
        cell_seq[c] = EMPTY
        held[:] = cell_value[c, :]
        ri[R_PLAYED] += 1
        ri[R_OCC] -= 1
        if own_arrived[c] != nxt:
            ri[R_RESCUED] += 1
        return nxt, False
    m = ri[R_MISSED_N]
    missed[m] = nxt
    m += 1
    if m > n:  # keep only the window's: the sequences after nxt - cells
        gone = np.searchsorted(missed[:m], nxt - n, side="right")
        missed[:m - gone] = missed[gone:m]
        m -= gone
    ri[R_MISSED_N] = m
    ri[R_UNDERRUNS] += 1
    return -1, True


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
    store(ri, cell_seq, cell_value, own_arrived, packet_seen, missed, history, seq, count)
    return DUP if ri[R_DUP] != before else OK


# --- the controllers (master/pid.py, master/controllers.py) ---------------------------------

@numba.njit(cache=True)
def pid_update(pid, e):
    """PID.update; pid = [kp, ki, kd, T, limit, integral, last_e, has_last]."""
    kp, ki, kd, T, limit = pid[0], pid[1], pid[2], pid[3], pid[4]
    d = 0.0 if pid[7] == 0.0 else kd * (e - pid[6]) / T
    pid[6] = e
    pid[7] = 1.0
    p = kp * e
    candidate = pid[5] + T * e
    u = p + ki * candidate + d
    if (u > limit and e > 0) or (u < -limit and e < 0):
        u = p + ki * pid[5] + d
    else:
        pid[5] = candidate
    return saturate(u, limit)


@numba.njit(cache=True)
def model_step(m, zoh, u):
    """LinearModel.step; m = [theta, omega], zoh = [p12, p22, g1, g2]."""
    theta, omega = m[0], m[1]
    m[0] = theta + zoh[0] * omega + zoh[2] * u
    m[1] = zoh[1] * omega + zoh[3] * u


@numba.njit(cache=True)
def load_torque(load, table, t, theta):
    """Load.torque; load = [kind, a, b, c, d] (common/loads.py)."""
    kind = load[0]
    if kind == 1.0:
        return load[1] * math.sin(theta)
    if kind == 2.0:
        return load[4] + load[1] * math.sin(2.0 * math.pi * load[2] * t + load[3])
    if kind == 3.0:
        return load[2] if t >= load[1] else 0.0
    if kind == 4.0:
        return interpolate(table, t)
    return 0.0


@numba.njit(cache=True)
def arm_step(arm, actual, load, table, h, substeps, u, t):
    """Arm.step: RK4 with `substeps` per tick, u held; actual = [Kt, J, B]."""
    torque = actual[0] * u
    inv_j = 1.0 / actual[1]
    B = actual[2]
    half = 0.5 * h
    th, om = arm[0], arm[1]
    if load[0] == 0.0:
        for _ in range(substeps):
            k1w = (torque - B * om) * inv_j
            k2t = om + half * k1w
            k2w = (torque - B * k2t) * inv_j
            k3t = om + half * k2w
            k3w = (torque - B * k3t) * inv_j
            k4t = om + h * k3w
            k4w = (torque - B * k4t) * inv_j
            th += h / 6.0 * (om + 2.0 * k2t + 2.0 * k3t + k4t)
            om += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
    else:
        for i in range(substeps):
            t0 = t + i * h
            k1t = om
            k1w = (torque - B * om - load_torque(load, table, t0, th)) * inv_j
            k2t = om + half * k1w
            k2w = (torque - B * k2t - load_torque(load, table, t0 + half, th + half * k1t)) * inv_j
            k3t = om + half * k2w
            k3w = (torque - B * k3t - load_torque(load, table, t0 + half, th + half * k2t)) * inv_j
            k4t = om + h * k3w
            k4w = (torque - B * k4t - load_torque(load, table, t0 + h, th + h * k3t)) * inv_j
            th += h / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
            om += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
    arm[0], arm[1] = th, om


@numba.njit(cache=True)
def watchdog(underrun, missing, limit):
    """A playout's event for the state machine, and the run of missing samples it extends
    (common/states.py's Watchdog): FRESH, MISSING, or EXPIRED after `limit` in a row."""
    if not underrun:
        return 0, FRESH
    missing += 1
    return missing, EXPIRED if missing >= limit else MISSING


@numba.njit(cache=True)
def fire(state, event, slave):
    """The transition tables of common/states.py."""
    if event == FRESH:
        return RUNNING
    if event == MISSING:
        return state
    return SAFE_HOLD if slave else DEGRADED


# --- the reference and the ideal loop (master/references.py, master/ideal.py) ----------------

@numba.njit(cache=True)
def interpolate(table, t):
    """common/tables.interpolate over table[:, 0] (times) and table[:, 1] (values)."""
    if t <= table[0, 0]:
        return table[0, 1]
    if t >= table[-1, 0]:
        return table[-1, 1]
    i = np.searchsorted(table[:, 0], t, side="right")
    t0, y0, t1, y1 = table[i - 1, 0], table[i - 1, 1], table[i, 0], table[i, 1]
    return y0 + (y1 - y0) * (t - t0) / (t1 - t0)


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
def run(n_ticks, T, T_ns, reference, m2s, s2m, rng_m2s, rng_s2m, reg, ctl, sl, corruption, out):
    """Both endpoints and both directions for n_ticks; every record into the arrays of `out`.

    `reg` = (cells, L_c, L_f, fixed, fresh_ns, watchdog_c, watchdog_f, max_in_flight);
    `ctl` = the master's controller (kind, PID, gains, ZOH, L_rt, smo offset, limit);
    `sl` = the slave (nominal ZOH, MTC, actual arm, load, limits).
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
    # the master
    kind, pid, asp, smo_cd, zoh_n, L_rt, offset, i_max = ctl.kind, ctl.pid.copy(), ctl.asp, ctl.smo, \
        ctl.zoh, ctl.round_trip, ctl.offset, ctl.i_max
    model_m = np.zeros(2)
    observer = np.array([offset, 0.0])
    ring = L_rt + 1
    delayed_y = np.zeros(ring)
    delayed_x = np.zeros((ring, 2))
    delayed_u = np.zeros(ring)
    last_eps, has_last_eps = 0.0, False
    u_o, sigma_prev = 0.0, 0.0
    accel = ctl.accel_per_amp
    decay_a = ctl.a
    m_state, m_missing, m_changes, m_nonfinite = RUNNING, 0, 0, 0
    # the slave
    model_s = np.zeros(2)
    arm = np.array([sl.theta0, 0.0])
    z, z_dot = 0.0, 0.0
    s_state, s_missing, s_changes, s_invalid = RUNNING, 0, 0, 0
    h = T / sl.substeps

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

        # the slave's tick (slave/core.py)
        lim, spd = sl.max_angle, sl.max_speed
        valid = (abs(model_s[0]) <= lim and abs(model_s[1]) <= spd and abs(arm[0]) <= lim
                 and abs(arm[1]) <= spd)
        if not valid:
            s_invalid += 1
            if not (abs(model_s[0]) <= lim and abs(model_s[1]) <= spd):
                model_s[0] = arm[0] if abs(arm[0]) <= lim else 0.0
                model_s[1] = 0.0
                z, z_dot = 0.0, 0.0
        played, underrun = play(ris[0], cell_seqs[0], cell_values[0], owns[0], misseds[0], helds[0], k, L_c,
                                fixed)
        s_missing, event = watchdog(underrun, s_missing, wd_c)
        if not valid:
            event = INVALID
        new = fire(s_state, event, True)
        if new != s_state:
            s_changes += 1
            s_state = new
        t = k * T
        u_slv = 0.0 if s_state == SAFE_HOLD else helds[0][0]
        theta_m, omega_m = model_s[0], model_s[1]
        theta_a, omega_a = arm[0], arm[1]
        e = theta_a - theta_m
        if sl.law == 0:
            u_aux = -sl.gain * (2.0 * e + sl.k * z)
        elif sl.law == 1:
            u_aux = sl.gain * sl.k * z
        else:
            u_aux = 0.0
        u_arm = saturate(u_slv + u_aux, sl.i_max)
        if not (u_arm != u_slv + u_aux):
            z, z_dot = z + sl.mtc_zoh[0] * z_dot + sl.mtc_zoh[2] * e, sl.mtc_zoh[1] * z_dot + sl.mtc_zoh[3] * e
        load_now = load_torque(sl.load, sl.table, t, theta_a)
        if sl.send_actual:
            fb_history[k, 0], fb_history[k, 1] = theta_a, omega_a
        else:
            fb_history[k, 0], fb_history[k, 1] = theta_m, omega_m
        model_step(model_s, sl.zoh, u_slv)
        arm_step(arm, sl.actual, sl.load, sl.table, h, sl.substeps, u_arm, t)
        ri = ris[0]
        row = slave_f[k]
        row[0], row[1], row[2], row[3], row[4], row[5], row[6], row[7], row[8] = \
            t, u_slv, theta_m, omega_m, theta_a, omega_a, u_aux, load_now, u_arm
        slave_i[k, 0], slave_i[k, 1], slave_i[k, 2], slave_i[k, 3] = s_state, played, ri[R_OCC], ri[R_UNDERRUNS]
        submit(rng_s2m, s2m, lis[1], lfs[1], heaps[1], copies[1], bottlenecks[1], fates_s2m, k,
               28 + 16 * min(k + 1, 32), now, max_in_flight)

        # the master's tick (master/core.py)
        played, underrun = play(ris[1], cell_seqs[1], cell_values[1], owns[1], misseds[1], helds[1], k, L_f,
                                fixed)
        m_missing, event = watchdog(underrun, m_missing, wd_f)
        new = fire(m_state, event, False)
        if new != m_state:
            m_changes += 1
            m_state = new
        theta_fb, omega_fb = helds[1][0], helds[1][1]
        r_k = reference[k]
        if kind == 0:  # pid on the feedback
            theta_hat = theta_fb
            u = pid_update(pid, r_k - theta_fb)
        elif kind == 1 or kind == 2:  # sp, asp: _Delayed.push(y) is y(k - L_rt), 0 before the start
            y = model_m[0]
            delayed_y[k % ring] = y
            eps = theta_fb - delayed_y[(k + 1) % ring]
            theta_hat = y + eps
            if kind == 1:
                u = pid_update(pid, r_k - theta_hat)
                model_step(model_m, zoh_n, u)
            else:
                u_r = pid_update(pid, r_k - y)
                mm = asp[0] * eps + (0.0 if not has_last_eps else asp[1] * (eps - last_eps) / T)
                last_eps, has_last_eps = eps, True
                model_step(model_m, zoh_n, u_r)
                u = saturate(u_r - mm, i_max)
        else:  # smo (eq. 15-30)
            e_o = theta_fb - observer[0]
            sigma = smo_cd[0] * e_o + (omega_fb - observer[1])
            u_o += ((1.0 + smo_cd[1] * T) * sigma - sigma_prev) / T
            sigma_prev = sigma
            delayed_x[k % ring, 0], delayed_x[k % ring, 1] = model_m[0], model_m[1]
            th_then, om_then = delayed_x[(k + 1) % ring, 0], delayed_x[(k + 1) % ring, 1]
            d_th, d_om = observer[0] - th_then, observer[1] - om_then
            decay = zoh_n[1] ** float(L_rt)
            if decay_a == 0.0:
                d_theta = d_th + L_rt * T * d_om
            else:
                d_theta = d_th + (1.0 - decay) / decay_a * d_om
            theta_hat = model_m[0] + d_theta
            u = pid_update(pid, r_k - theta_hat)
            delayed_u[k % ring] = u
            model_step(observer, zoh_n, delayed_u[(k + 1) % ring] + u_o / accel)
            model_step(model_m, zoh_n, u)
        if not math.isfinite(u):
            m_nonfinite += 1
            u = 0.0
        u_history[k, 0] = u
        ri = ris[1]
        row = master_f[k]
        row[0], row[1], row[2], row[3], row[4], row[5] = k * T, r_k, theta_fb, theta_hat, u, omega_fb
        master_i[k, 0], master_i[k, 1], master_i[k, 2], master_i[k, 3] = m_state, played, ri[R_OCC], ri[R_UNDERRUNS]
        submit(rng_m2s, m2s, lis[0], lfs[0], heaps[0], copies[0], bottlenecks[0], fates_m2s, k,
               28 + 8 * min(k + 1, 32), now, max_in_flight)

    # What the cores' stats() would say: the regulators', the links', and the endpoints' own.
    for r in range(2):
        tallies[r, :R_SIZE] = ris[r]
    for d in range(2):
        tallies[2 + d, :L_SIZE] = lis[d]
    tallies[4, 0], tallies[4, 1], tallies[4, 2], tallies[4, 3] = s_changes, s_invalid, m_changes, m_nonfinite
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
