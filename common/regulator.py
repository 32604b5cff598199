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
ticks (common/adaptive.py, docs/adaptive.md): a `Playhead` says which sample
is due, and every sample's availability delay is measured.

The regulator is sans-I/O: ticks and samples come in as arguments.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from telemu.common.adaptive import AvailabilityWindow, Playhead

EMPTY = -1
MODES = ("fixed", "threshold", "latest", "adaptive")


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


@dataclass
class Playout:
    """What one playout tick produced."""

    value: Any
    """A float (a control sample), or a tuple (a feedback sample's components)."""
    seq: int
    """Sequence played, or -1 if the value is held (underrun or not started)."""
    underrun: bool


@dataclass
class DelayRegulator:
    delay_ticks: int
    """L: regulated delay in ticks (fixed mode) or start threshold (threshold mode)."""
    initial: float | tuple[float, ...]
    """The value 'played' before any sample exists (the sender's initial state)."""
    cells: int = 1024
    mode: str = "fixed"
    stats: RegulatorStats = field(default_factory=RegulatorStats)
    window: AvailabilityWindow | None = None
    """Adaptive mode: where each sample's availability delay goes."""

    def __post_init__(self) -> None:
        if not 0 <= self.delay_ticks < self.cells:
            raise ValueError(f"delay of {self.delay_ticks} ticks needs 0 <= L < cells={self.cells}")
        if self.mode not in MODES:
            raise ValueError(f"unknown regulator mode {self.mode!r}")
        self.playhead = Playhead(self.delay_ticks) if self.mode == "adaptive" else None
        self.held_for_switch = 0
        """Adaptive mode: ticks that held the last value while L was raised (not underruns)."""
        self.skipped_for_switch = 0
        """Adaptive mode: samples never played because L was lowered past them."""
        self.reset()

    def reset(self) -> None:
        """Forget every sample; used when the sender's session changes.

        The counts go on: they are the run's, not the session's. Only the
        occupancy, which describes the samples, goes back to 0.
        """
        n = self.cells
        self._cell_seq = [EMPTY] * n
        self._cell_value: list[float | tuple[float, ...]] = [self.initial] * n
        self._own_arrived = [EMPTY] * n
        self._missed: set[int] = set()
        """Sequences that underran, until they arrive late or leave the window."""
        self._known = -1
        self._packet_seen = [EMPTY] * n
        self._held = self.initial
        self._next = 0
        """The next sample to play, once playout has started."""
        self._started = self.mode != "threshold"
        """Threshold mode starts once the buffer spans L samples; the others at once."""
        self._lowest_seen = 0
        self._lowest_set = False
        """Threshold mode, before it starts: whether a packet has set `_lowest_seen` yet."""
        self._newest = -1
        """The newest sequence stored (latest mode plays it)."""
        self.stats.occupancy = 0

    def store(self, seq: int, flat: Sequence[float], width: int = 1, tick: int = 0) -> None:
        """Store a packet carrying the samples of seq, seq-1, ... newest first.

        `flat` holds `width` floats per sample; a sample is played as a float
        when width is 1 and as a tuple otherwise. `tick` is the receiver's next
        tick, from which adaptive mode measures availability.
        """
        st = self.stats
        n = self.cells
        slot = seq % n
        if self._packet_seen[slot] == seq:
            st.duplicate_packets += 1
            return
        self._packet_seen[slot] = seq
        st.packets += 1
        count = len(flat) // width
        oldest = max(seq - count + 1, 0)
        if not self._started and (not self._lowest_set or oldest < self._lowest_seen):
            # Not started yet and an older packet came in: the window now begins lower.
            self._lowest_seen, self._lowest_set = oldest, True
            self._known = min(self._known, oldest - 1)
        floor = self._next if self._started else self._lowest_seen
        if seq >= floor:
            self._own_arrived[slot] = seq
        else:
            self._count_past(oldest, seq, tick)
            return
        if oldest < floor:
            self._count_past(oldest, floor - 1, tick)
        top = seq
        if seq >= floor + n:
            st.ahead += min(seq - (floor + n) + 1, seq - oldest + 1)
            top = floor + n - 1
        # Every sample up to `known` is stored or past already: only newer ones can be new.
        known = max(self._known, floor - 1)
        cell_seq, cell_value = self._cell_seq, self._cell_value
        window = self.window
        for s in range(top, max(known, oldest - 1), -1):
            c = s % n
            if cell_seq[c] != s:
                cell_seq[c] = s
                i = seq - s
                cell_value[c] = flat[i] if width == 1 else tuple(flat[i * width:(i + 1) * width])
                st.stored += 1
                st.occupancy += 1
                if window is not None:
                    window.add(tick - s)
        if top > self._newest:
            self._newest = top
        while known < top and cell_seq[(known + 1) % n] == known + 1:
            known += 1
        self._known = known
        if st.occupancy > st.max_occupancy:
            st.max_occupancy = st.occupancy

    def _play_latest(self) -> Playout:
        """Latest mode: the newest sample, skipping (as stale) older ones never played."""
        st = self.stats
        nxt, newest = self._next, self._newest
        if newest < 0:  # nothing from the sender yet: its initial state, not an underrun
            return Playout(self._held, -1, False)
        if newest < nxt:  # nothing newer than what was played
            st.underruns += 1
            return Playout(self._held, -1, True)
        cell_seq = self._cell_seq
        for s in range(nxt, newest):  # bounded: stored samples lie within `cells` of nxt
            c = s % self.cells
            if cell_seq[c] == s:
                cell_seq[c] = EMPTY
                st.occupancy -= 1
                st.stale += 1
        c = newest % self.cells
        cell_seq[c] = EMPTY
        st.occupancy -= 1
        st.played += 1
        self._next = newest + 1
        value = self._held = self._cell_value[c]
        return Playout(value, newest, False)

    def _count_past(self, lo: int, hi: int, tick: int) -> None:
        """Samples lo..hi arrived after their playout: late if they underran, else stale."""
        late = 0
        missed = self._missed
        if missed:
            for s in [s for s in missed if lo <= s <= hi]:
                missed.discard(s)
                late += 1
                if self.window is not None:
                    self.window.add(tick - s)  # how late it came is what L must grow to
        self.stats.late += late
        self.stats.stale += hi - lo + 1 - late

    def play(self, tick: int) -> Playout:
        """Play the sample due at receiver tick `tick`."""
        if self.mode == "latest":
            return self._play_latest()
        if self.playhead is not None:
            return self._play_scheduled(tick, self.playhead)
        if not self._started:
            # Threshold mode: start once the buffer spans L samples.
            low = self._lowest_seen
            if not self._lowest_set or self._known - low + 1 < self.delay_ticks:
                return Playout(self._held, -1, False)
            nxt = self._next = low
            self._started = True
        else:
            nxt = self._next
            due = tick - self.delay_ticks if self.mode == "fixed" else nxt
            if due < 0:
                # Before the sender's first tick: its initial state, not an underrun.
                return Playout(self._held, -1, False)
            nxt = due
        return self._play_due(nxt)

    def _play_scheduled(self, tick: int, playhead: Playhead) -> Playout:
        """Adaptive mode: the playhead's sample; the ones a lowered L jumps over are dropped."""
        before = self.delay_ticks
        due = playhead.due(tick)
        self.delay_ticks = playhead.delay
        st = self.stats
        if due is None:
            self.held_for_switch += 1
            return Playout(self._held, -1, False)
        if due < 0:
            return Playout(self._held, -1, False)
        nxt = self._next
        if due > nxt and self.delay_ticks < before:
            cell_seq = self._cell_seq
            for s in range(max(nxt, due - self.cells), due):
                c = s % self.cells
                if cell_seq[c] == s:
                    cell_seq[c] = EMPTY
                    st.occupancy -= 1
            self.skipped_for_switch += due - nxt
        return self._play_due(due)

    def _play_due(self, nxt: int) -> Playout:
        """Play sample `nxt`, or hold the last value if it is missing (an underrun)."""
        self._next = nxt + 1
        st = self.stats
        c = nxt % self.cells
        if self._cell_seq[c] == nxt:
            self._cell_seq[c] = EMPTY
            value = self._held = self._cell_value[c]
            st.played += 1
            st.occupancy -= 1
            if self._own_arrived[c] != nxt:
                st.rescued += 1
            return Playout(value, nxt, False)
        missed = self._missed
        missed.add(nxt)
        if len(missed) > self.cells:
            oldest_kept = nxt - self.cells
            self._missed = {s for s in missed if s > oldest_kept}
        st.underruns += 1
        return Playout(self._held, -1, True)
