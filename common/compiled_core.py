"""The delay regulator's compiled twin, shared by both compiled engines (docs/performance-log.md).

The delay regulator (common/regulator.py), with state in arrays instead of
objects. Every operation is written in the core's order, so a compiled step gives the cores' results bit
numba calls the same libm, so a compiled step gives the cores' results bit
for bit: the virtual-time kernel (telemu/compiled_kernel.py) is held to
byte-identical run directories (tests/test_compiled.py), and the compiled
real-time loops (master/compiled_loop.py, slave/compiled_loop.py) to the
datagrams the cores would send, tick by tick, in every run (docs/realtime.md).
"""

from __future__ import annotations

import numpy as np

from telemu.common.jit import jit

EMPTY = -1

# Regulator counters and scalars, in one int64 array per receiver.
R_KNOWN, R_NEXT, R_STARTED, R_LOWEST, R_LOWEST_SET = 0, 1, 2, 3, 4
R_PACKETS, R_DUP, R_STORED, R_PLAYED, R_RESCUED, R_UNDERRUNS, R_LATE, R_STALE, R_AHEAD = 5, 6, 7, 8, 9, 10, 11, 12, 13
R_OCC, R_MAXOCC, R_ADOPTED, R_MISSED_N, R_SIZE = 14, 15, 16, 17, 18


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
