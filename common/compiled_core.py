"""The cores' per-tick numerics, compiled by numba: shared by both compiled engines (docs/performance.md).

The delay regulator (common/regulator.py), the PID (master/pid.py), the nominal model and the arm
(common/plant.py) and the loads (common/loads.py), with state in arrays
instead of objects. Every float operation is written in the cores' order and
numba calls the same libm, so a compiled step gives the cores' results bit
for bit: the virtual-time kernel (telemu/compiled_kernel.py) is held to
byte-identical run directories (tests/test_compiled.py), and the compiled
real-time loops (master/compiled_loop.py, slave/compiled_loop.py) to the
datagrams the cores would send, tick by tick, in every run (docs/realtime.md).
"""

from __future__ import annotations

import math

import numpy as np

from telemu.common.jit import jit
from telemu.common.plant import zoh

EMPTY = -1

# Regulator counters and scalars, in one int64 array per receiver.
R_KNOWN, R_NEXT, R_STARTED, R_LOWEST, R_LOWEST_SET = 0, 1, 2, 3, 4
R_PACKETS, R_DUP, R_STORED, R_PLAYED, R_RESCUED, R_UNDERRUNS, R_LATE, R_STALE, R_AHEAD = 5, 6, 7, 8, 9, 10, 11, 12, 13
R_OCC, R_MAXOCC, R_ADOPTED, R_MISSED_N, R_SIZE = 14, 15, 16, 17, 18


def zoh_array(params, T: float) -> np.ndarray:
    """The nominal model's exact discretisation [p12, p22, g1, g2] (common/plant.py), for model_step."""
    return np.array(zoh(params.B / params.J, params.Kt / params.J, T))


def receiver(cells: int, width: int, fixed: bool) -> tuple:
    """A receiver's regulator at its start: (ri, cell_seq, cell_value, own_arrived, packet_seen,
    missed, held), the arrays store and play take; `width` floats a sample."""
    ri = np.zeros(R_SIZE, np.int64)
    ri[R_KNOWN] = -1
    ri[R_STARTED] = 1 if fixed else 0
    return (ri, np.full(cells, EMPTY, np.int64), np.zeros((cells, width)), np.full(cells, EMPTY, np.int64),
            np.full(cells, EMPTY, np.int64), np.zeros(cells + 2, np.int64), np.zeros(width))


@jit
def reset(rx, fixed):
    """DelayRegulator.reset: forget every sample (a new sender session); the counts go on. The
    state is then receiver()'s, but for the counts and R_ADOPTED."""
    ri, cell_seq, cell_value, own_arrived, packet_seen, _missed, held = rx
    cell_seq[:] = EMPTY
    cell_value[:] = 0.0  # both receivers' initial value
    own_arrived[:] = EMPTY
    packet_seen[:] = EMPTY
    held[:] = 0.0
    ri[R_KNOWN], ri[R_NEXT], ri[R_STARTED], ri[R_LOWEST], ri[R_LOWEST_SET] = -1, 0, 1 if fixed else 0, 0, 0
    ri[R_OCC], ri[R_MISSED_N] = 0, 0


@jit
def saturate(u, limit):
    return limit if u > limit else -limit if u < -limit else u



# --- the delay regulator (common/regulator.py) ---------------------------------------------

@jit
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



@jit
def store(ri, cell_seq, cell_value, own_arrived, packet_seen, missed, values, seq, count):
    """DelayRegulator.store of the packet of `seq`; values[i] is the sample of seq - i (newest first)."""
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
            cell_value[c, :] = values[seq - s, :]
            ri[R_STORED] += 1
            ri[R_OCC] += 1
    while known < top and cell_seq[(known + 1) % n] == known + 1:
        known += 1
    ri[R_KNOWN] = known
    if ri[R_OCC] > ri[R_MAXOCC]:
        ri[R_MAXOCC] = ri[R_OCC]



@jit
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



# --- controller, model and arm --------------------------------------------------------------

@jit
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



@jit
def model_step(m, zoh, u):
    """LinearModel.step; m = [theta, omega], zoh = [p12, p22, g1, g2]."""
    theta, omega = m[0], m[1]
    m[0] = theta + zoh[0] * omega + zoh[2] * u
    m[1] = zoh[1] * omega + zoh[3] * u



@jit
def interpolate(table, t):
    """common/tables.interpolate over table[:, 0] (times) and table[:, 1] (values)."""
    if t <= table[0, 0]:
        return table[0, 1]
    if t >= table[-1, 0]:
        return table[-1, 1]
    i = np.searchsorted(table[:, 0], t, side="right")
    t0, y0, t1, y1 = table[i - 1, 0], table[i - 1, 1], table[i, 0], table[i, 1]
    return y0 + (y1 - y0) * (t - t0) / (t1 - t0)



@jit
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



@jit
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
