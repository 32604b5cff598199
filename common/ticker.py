"""Soft real-time waiting for the process shells (docs/realtime.md, docs/performance-log.md).

asyncio's `call_at` wakes ~0.5 ms late and uvloop's 1 ms timers fire early,
so a shell waits for a deadline in three stages:

1. coarse: `await asyncio.sleep` until `coarse_ns` before the deadline, so
   the event loop runs signals and anything else it has (at 1 kHz the wait
   is shorter than that, and the loop just gets a turn every `yield_every`
   waits);
2. fine: `select` on the given sockets until `spin_ns` before the deadline,
   handing every datagram that arrives to the caller at once (netem needs
   its arrival times); with no sockets this is a plain precise sleep;
3. spin: a brief busy-wait to the deadline itself.

With the kernel's timer slack set to 1 ns (`set_timer_slack`) the fine
stage wakes within a few µs of its timeout; the spin covers the rest.
Lateness is measured, never hidden: a late deadline returns at once.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import select
import socket
import time
from collections.abc import Callable, Sequence

from telemu.common.histogram import LogHistogram

PR_SET_TIMERSLACK = 29
PR_SET_PDEATHSIG = 1


def _prctl(option: int, value: int) -> bool:
    """Linux prctl(2); False where it is not available."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(option, value, 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def set_timer_slack(ns: int = 1) -> bool:
    """Ask the kernel to fire this process's timers within `ns` (default slack is 50 µs)."""
    return _prctl(PR_SET_TIMERSLACK, ns)


def die_with_parent(signum: int) -> bool:
    """Have the kernel send `signum` to this process when its parent dies."""
    return _prctl(PR_SET_PDEATHSIG, signum)


class DeadlineWaiter:
    def __init__(self, clock: Callable[[], int] = time.monotonic_ns, spin_ns: int = 40_000,
                 coarse_ns: int = 2_000_000, yield_every: int = 10):
        self.clock = clock
        self.spin_ns = spin_ns
        self.coarse_ns = coarse_ns
        self.yield_every = yield_every
        self._waits = 0

    async def wait(self, deadline_ns: int, sockets: Sequence[socket.socket] = (),
                   on_readable: Callable[[socket.socket], None] | None = None) -> int:
        """Wait until deadline_ns, serving readable sockets meanwhile; returns the lateness, ns."""
        clock = self.clock
        remaining = deadline_ns - clock()
        self._waits += 1
        if remaining > self.coarse_ns:
            await asyncio.sleep((remaining - self.coarse_ns) / 1e9)
        elif self._waits % self.yield_every == 0:
            await asyncio.sleep(0)
        spin = self.spin_ns
        while True:
            remaining = deadline_ns - clock()
            if remaining <= spin:
                break
            readable, _, _ = select.select(sockets, (), (), (remaining - spin) / 1e9)
            if on_readable is not None:
                for sock in readable:
                    on_readable(sock)
        while clock() < deadline_ns:
            pass
        return clock() - deadline_ns


class Lateness:
    """Per-event lateness in ns: whole-run percentiles from a fixed-size histogram, and the
    exact p99 of the most recent events. Memory stays flat however long the run."""

    def __init__(self, period_ns: int, recent: int = 1000):
        self.period_ns = period_ns
        self.histogram = LogHistogram()
        self._recent = [0] * recent
        self._next = 0
        self.overruns = 0
        """Events that started a whole period or more late."""

    def add(self, lateness_ns: int) -> None:
        self.histogram.add(lateness_ns)
        recent = self._recent
        recent[self._next % len(recent)] = lateness_ns
        self._next += 1
        if lateness_ns >= self.period_ns:
            self.overruns += 1

    def add_many(self, lateness_ns: list[int]) -> None:
        """`add` for each, in order (a compiled loop's batch)."""
        add = self.histogram.add
        recent, size, at, period, overruns = self._recent, len(self._recent), self._next, self.period_ns, 0
        for late in lateness_ns:
            add(late)
            recent[at % size] = late
            at += 1
            if late >= period:
                overruns += 1
        self._next = at
        self.overruns += overruns

    def __len__(self) -> int:
        return self.histogram.count

    def recent_p99_us(self) -> float:
        """The p99 of the last `recent` events (exact, interpolated as numpy's default), in µs."""
        n = min(self._next, len(self._recent))
        if not n:
            return 0.0
        values = sorted(self._recent[:n])
        rank = 0.99 * (n - 1)
        low = int(rank)
        high = min(low + 1, n - 1)
        return (values[low] + (values[high] - values[low]) * (rank - low)) / 1e3

    def summary_us(self) -> dict[str, float]:
        """Whole-run percentiles in µs, each within 0.8 % above the true value (common/histogram.py)."""
        h = self.histogram
        return {"p50": h.percentile(50) / 1e3, "p99": h.percentile(99) / 1e3,
                "p999": h.percentile(99.9) / 1e3, "max": h.max / 1e3, "mean": h.mean / 1e3,
                "count": h.count}
