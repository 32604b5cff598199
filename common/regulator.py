"""The delay regulator (paper §3): random network delay in, constant delay out.

Each datagram carries its sender's sample of tick `seq` and the 31 before
it. The receiver keeps `cells` cells indexed by sample sequence and, at its
own tick k, plays sample k - L ("fixed" mode). A sample is therefore always
exactly L ticks old when played, unless it is missing (an underrun), in
which case the last played value is held.

"threshold" mode is the paper's own start-up rule: nothing plays until the
buffer holds `L` consecutive samples from the oldest one seen, then one
sample plays per tick. It needs no shared epoch, but the resulting delay
depends on when the first packets arrived (see docs/paper-notes.md).
Counting consecutive samples, not the span up to the newest sequence id,
means one far-future id cannot start playout early (docs/security.md).

"latest" mode is no regulator at all, for ablation: each tick plays the
newest sample received so far, whatever its age, and skips the older ones
still waiting; a tick with nothing newer holds the last value (an
underrun). The delay is then the network's, random.

"adaptive" mode is fixed mode with a delay that changes at announced
ticks (common/adaptive.py, docs/adaptive.md): a playhead says which sample
is due, and every sample's availability delay is measured.

The regulator is sans-I/O: ticks and samples come in as arguments. It is
written once, compiled (common/jit.py): `store`, `play` and `reset` act on a
`RegulatorState`, the compiled engines call them from their loops, and
`DelayRegulator` is the cores' object over the same state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from telemu.common.adaptive import (
    PLAYHEAD_FIELDS,
    WINDOW_FIELDS,
    AvailabilityWindow,
    Playhead,
    playhead_due,
    switch_rows,
    window_add,
    window_array,
)
from telemu.common.jit import FastCall, RecordView, inline, jit

EMPTY = -1
MODES = ("fixed", "threshold", "latest", "adaptive")
FIXED, THRESHOLD, LATEST, ADAPTIVE = range(len(MODES))


@dataclass
class RegulatorStats:
    """Counts since the last reset; sample counts unless named packets."""

    packets: int = 0
    """Packets stored (accepted by the codec and the session check)."""
    duplicate_packets: int = 0
    """Packets whose sequence id had already been stored."""
    stored: int = 0
    """Samples stored before their playout tick."""
    played: int = 0
    """Samples played on time."""
    rescued: int = 0
    """Samples played on time although their own packet had not arrived."""
    underruns: int = 0
    """Playout ticks whose sample was missing; the last value was held."""
    late: int = 0
    """Samples that first arrived after their playout tick (they underran)."""
    stale: int = 0
    """Redundant copies of samples that had already been played."""
    ahead: int = 0
    """Samples dropped for being further ahead than the buffer holds."""
    occupancy: int = 0
    """Samples stored and not yet played, now."""
    max_occupancy: int = 0


STATS_FIELDS = tuple(RegulatorStats.__dataclass_fields__)

REGULATOR = np.dtype([
    ("mode", np.int64), *PLAYHEAD_FIELDS, ("next", np.int64), ("known", np.int64), ("started", np.bool_),
    ("lowest", np.int64), ("lowest_set", np.bool_), ("newest", np.int64), ("missed_n", np.int64),
    *((name, np.int64) for name in STATS_FIELDS),
    ("held_for_switch", np.int64), ("skipped_for_switch", np.int64), *WINDOW_FIELDS,
])
"""A receiver's scalars: its mode's code; its playhead (common/adaptive.py: `delay` is L, in every
mode; the rest serve adaptive mode); the next sample to play, once started; every sample up to
`known` is stored or past; threshold mode's start (`started`, and the oldest sample seen, once a
packet has set it); the newest sample stored (latest mode plays it); how many sequences `missed`
holds; the RegulatorStats counts; adaptive mode's ticks held while L was raised (not underruns),
its samples never played because L was lowered past them, and its availability window's scalars."""

SEQ, OWN, SEEN = range(3)
"""The columns of RegulatorState.cells: the sequence a cell holds (or EMPTY); the sequence whose
own packet, not a later one's redundant copy, reached it; the last packet stored into it (a second
one of the same sequence is a duplicate)."""


class RegulatorState(NamedTuple):
    """One receiver's regulator, every part named: what `store`, `play` and `reset` act on. Few
    arrays, on purpose: a compiled call passes every field of each (common/jit.py, `inline`)."""

    scalars: np.ndarray
    """One REGULATOR record."""
    cells: np.ndarray
    """(cells, 3) int64: SEQ, OWN, SEEN of each cell."""
    cell_value: np.ndarray
    """Each cell's sample: (cells, width) floats."""
    missed: np.ndarray
    """The sequences that underran, ascending, until they arrive late or leave the window."""
    held: np.ndarray
    """The value played last (width floats): the sender's initial state, 0, until a sample plays."""
    switches: np.ndarray
    """Adaptive mode: the playhead's switches taken (common/adaptive.py)."""
    window: np.ndarray
    """Adaptive mode: the availability window's delays and histogram (window_size 0 otherwise)."""


def regulator_state(delay_ticks: int, width: int, cells: int = 1024, mode: str = "fixed",
                    window_ticks: int = 0) -> RegulatorState:
    """A receiver's regulator at its start: L = delay_ticks, `width` floats a sample."""
    if not 0 <= delay_ticks < cells:
        raise ValueError(f"delay of {delay_ticks} ticks needs 0 <= L < cells={cells}")
    if mode not in MODES:
        raise ValueError(f"unknown regulator mode {mode!r}")
    scalars = np.zeros(1, REGULATOR)
    s = scalars[0]
    s["mode"], s["delay"] = MODES.index(mode), delay_ticks
    size = window_ticks if mode == "adaptive" else 0
    s["window_size"], s["window_cap"] = size, cells
    reg = RegulatorState(scalars, np.empty((cells, 3), np.int64), np.zeros((cells, width)),
                         np.zeros(cells + 2, np.int64), np.zeros(width), switch_rows(), window_array(size, cells))
    reset(reg)
    return reg


@jit
def reset(reg):
    """Forget every sample; used when the sender's session changes.

    The counts go on: they are the run's, not the session's. Only the occupancy, which
    describes the samples, goes back to 0."""
    r = reg.scalars[0]
    reg.cells[:] = EMPTY
    reg.cell_value[:] = 0.0
    reg.held[:] = 0.0
    r.known, r.next, r.lowest, r.lowest_set, r.newest, r.missed_n = -1, 0, 0, False, -1, 0
    r.started = r.mode != THRESHOLD  # threshold mode starts once the buffer spans L samples
    r.occupancy = 0


@inline
def _count_past(reg, lo, hi, tick):
    """Samples lo..hi arrived after their playout: late if they underran, else stale. Those that
    underran are a contiguous block of the ascending `missed`; how late each came is what an
    adaptive L must grow to."""
    r = reg.scalars[0]
    missed, n = reg.missed, r.missed_n
    late = 0
    if n > 0:
        i = np.searchsorted(missed[:n], lo, side="left")
        j = np.searchsorted(missed[:n], hi, side="right")
        late = j - i
        for m in range(i, j):
            window_add(r, reg.window, tick - missed[m])
        if late > 0:
            missed[i:n - late] = missed[j:n]
            r.missed_n = n - late
    r.late += late
    r.stale += hi - lo + 1 - late


@inline
def store(reg, values, seq, tick):
    """Store the packet of `seq`, whose values[i] is the sample of seq - i (newest first, one row of
    `width` floats each); `tick` is the receiver's next tick, from which adaptive mode measures
    availability. Returns whether the packet was a duplicate."""
    r = reg.scalars[0]
    cells = reg.cells
    n = len(cells)
    slot = seq % n
    if cells[slot, SEEN] == seq:
        r.duplicate_packets += 1
        return True
    cells[slot, SEEN] = seq
    r.packets += 1
    oldest = max(seq - len(values) + 1, 0)
    if not r.started and (not r.lowest_set or oldest < r.lowest):
        # Not started yet and an older packet came in: the window now begins lower.
        r.lowest, r.lowest_set = oldest, True
        r.known = min(r.known, oldest - 1)
    floor = r.next if r.started else r.lowest
    if seq >= floor:
        cells[slot, OWN] = seq
    else:
        _count_past(reg, oldest, seq, tick)
        return False
    if oldest < floor:
        _count_past(reg, oldest, floor - 1, tick)
    top = seq
    if seq >= floor + n:
        r.ahead += min(seq - (floor + n) + 1, seq - oldest + 1)
        top = floor + n - 1
    # Every sample up to `known` is stored or past already: only newer ones can be new.
    known = max(r.known, floor - 1)
    cell_value = reg.cell_value
    for s in range(top, max(known, oldest - 1), -1):
        c = s % n
        if cells[c, SEQ] != s:
            cells[c, SEQ] = s
            for w in range(cell_value.shape[1]):
                cell_value[c, w] = values[seq - s, w]
            r.stored += 1
            r.occupancy += 1
            window_add(r, reg.window, tick - s)
    if top > r.newest:
        r.newest = top
    while known < top and cells[(known + 1) % n, SEQ] == known + 1:
        known += 1
    r.known = known
    if r.occupancy > r.max_occupancy:
        r.max_occupancy = r.occupancy
    return False


@inline
def play(reg, tick):
    """Play the sample due at receiver tick `tick`: (the seq played, or -1 if the value is held;
    whether it underran). The value played is left in `reg.held`."""
    r = reg.scalars[0]
    if r.mode == LATEST:
        return _play_latest(reg)
    if r.mode == ADAPTIVE:
        return _play_scheduled(reg, tick)
    if not r.started:
        # Threshold mode: start once the buffer spans L samples.
        if not r.lowest_set or r.known - r.lowest + 1 < r.delay:
            return -1, False
        r.started = True
        return _play_due(reg, r.lowest)
    due = tick - r.delay if r.mode == FIXED else r.next
    if due < 0:
        return -1, False  # before the sender's first tick: its initial state, not an underrun
    return _play_due(reg, due)


@inline
def _play_latest(reg):
    """Latest mode: the newest sample, skipping (as stale) older ones never played."""
    r = reg.scalars[0]
    cells = reg.cells
    n = len(cells)
    nxt, newest = r.next, r.newest
    if newest < 0:  # nothing from the sender yet: its initial state, not an underrun
        return -1, False
    if newest < nxt:  # nothing newer than what was played
        r.underruns += 1
        return -1, True
    for s in range(nxt, newest):  # bounded: stored samples lie within `cells` of nxt
        c = s % n
        if cells[c, SEQ] == s:
            cells[c, SEQ] = EMPTY
            r.occupancy -= 1
            r.stale += 1
    c = newest % n
    cells[c, SEQ] = EMPTY
    r.occupancy -= 1
    r.played += 1
    r.next = newest + 1
    reg.held[:] = reg.cell_value[c, :]
    return newest, False


@inline
def _play_scheduled(reg, tick):
    """Adaptive mode: the playhead's sample; the ones a lowered L jumps over are dropped."""
    r = reg.scalars[0]
    before = r.delay
    holding, due = playhead_due(r, reg.switches, tick)
    if holding:
        r.held_for_switch += 1
        return -1, False
    if due < 0:
        return -1, False
    nxt = r.next
    if due > nxt and r.delay < before:
        cells = reg.cells
        n = len(cells)
        for s in range(max(nxt, due - n), due):
            c = s % n
            if cells[c, SEQ] == s:
                cells[c, SEQ] = EMPTY
                r.occupancy -= 1
        r.skipped_for_switch += due - nxt
    return _play_due(reg, due)


@inline
def _play_due(reg, nxt):
    """Play sample `nxt`, or hold the last value if it is missing (an underrun)."""
    r = reg.scalars[0]
    r.next = nxt + 1
    cells = reg.cells
    n = len(cells)
    c = nxt % n
    if cells[c, SEQ] == nxt:
        cells[c, SEQ] = EMPTY
        reg.held[:] = reg.cell_value[c, :]
        r.played += 1
        r.occupancy -= 1
        if cells[c, OWN] != nxt:
            r.rescued += 1
        return nxt, False
    missed, m = reg.missed, r.missed_n
    missed[m] = nxt  # playout goes forward: `missed` stays ascending
    m += 1
    if m > n:  # keep only the window's: the sequences after nxt - cells
        gone = np.searchsorted(missed[:m], nxt - n, side="right")
        missed[:m - gone] = missed[gone:m]
        m -= gone
    r.missed_n = m
    r.underruns += 1
    return -1, True


@dataclass
class Playout:
    """What one playout tick produced."""

    value: Any
    """A float (a control sample), or a tuple (a feedback sample's components)."""
    seq: int
    """Sequence played, or -1 if the value is held (underrun or not started)."""
    underrun: bool


def switch_stats(reg: RegulatorState) -> dict[str, Any]:
    """Adaptive mode: the switches a receiver's regulator took (docs/adaptive.md), as its stats say them."""
    head = Playhead(0, reg.scalars, reg.switches)
    r = reg.scalars[0]
    return {"switch_count": head.switch_count, "delay_ticks": head.delay,
            "held_for_switch": int(r["held_for_switch"]), "skipped_for_switch": int(r["skipped_for_switch"]),
            "switches": [s._asdict() for s in head.switches]}


class DelayRegulator:
    """The regulator as the cores hold it: a RegulatorState, stepped by `store` and `play`.

    `delay_ticks` is L (fixed mode) or the start threshold (threshold mode); a sample is
    `width` floats, played as a float when width is 1 and as a tuple otherwise.
    """

    def __init__(self, delay_ticks: int, width: int = 1, cells: int = 1024, mode: str = "fixed",
                 window_ticks: int = 0):
        self.state = regulator_state(delay_ticks, width, cells, mode, window_ticks)
        self.cells, self.mode, self.width = cells, mode, width
        adaptive = mode == "adaptive"
        scalars = self.state.scalars
        self.playhead = Playhead(0, scalars, self.state.switches) if adaptive else None
        self.window = AvailabilityWindow(0, 0, scalars, self.state.window) if adaptive and window_ticks else None
        self._store = FastCall(store)
        """A keyed receiver's call for each datagram, past numba's dispatch (common/jit.py)."""

    _scalars = RecordView("state.scalars")

    @property
    def delay_ticks(self) -> int:
        return int(self._scalars["delay"])

    @property
    def stats(self) -> RegulatorStats:
        """The counts now."""
        r = self._scalars
        return RegulatorStats(*(int(r[name]) for name in STATS_FIELDS))

    @property
    def occupancy(self) -> int:
        return int(self._scalars["occupancy"])

    @property
    def underruns(self) -> int:
        return int(self._scalars["underruns"])

    @property
    def held_for_switch(self) -> int:
        return int(self._scalars["held_for_switch"])

    @property
    def skipped_for_switch(self) -> int:
        return int(self._scalars["skipped_for_switch"])

    def reset(self) -> None:
        reset(self.state)

    def store(self, seq: int, flat: Sequence[float] | np.ndarray, tick: int = 0) -> bool:
        """Store a packet carrying the samples of seq, seq-1, ... newest first (`width` floats
        each, flat, or one row each); `tick` is the receiver's next tick. Returns whether it was a
        duplicate."""
        # C-ordered whatever the caller gave: the FastCall runs the machine code of that layout.
        values = np.ascontiguousarray(flat, dtype=np.float64).reshape(-1, self.width)
        return bool(self._store(self.state, values, seq, tick))

    def play(self, tick: int) -> Playout:
        """Play the sample due at receiver tick `tick`."""
        seq, underrun = play(self.state, tick)
        held = self.state.held
        value = float(held[0]) if self.width == 1 else tuple(held.tolist())
        return Playout(value, int(seq), bool(underrun))


@jit
def note_row(row_ints, state, played, rx):
    """A row's integers (common/compiled_batch.py's ROW_INTS record), for the compiled engines: the
    state's code, the seq played (-1 if held), and the regulator rx's occupancy and underruns."""
    r = rx.scalars[0]
    row_ints.state, row_ints.played, row_ints.occupancy, row_ints.underruns = state, played, r.occupancy, r.underruns
