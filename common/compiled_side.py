"""What the master's and the slave's compiled loops share on the Python side (docs/realtime.md).

A `CompiledSide` holds one endpoint's arrays and calls its compiled
`run_ticks`; `unsupported` says why no compiled loop can run a setup. The
driver (common/realtime_driver.py) calls `run`, reads `batch`, and takes the
records from the endpoint's subclass (common/compiled_records.py).
`load_compiled` and `LoopReport` serve netem's shell too. Nothing here
needs numba until `run_ticks` is called.
"""

from __future__ import annotations

import socket
import sys
from collections.abc import Callable
from typing import Any

import numpy as np

from telemu.common.compiled_batch import CLOCKS, Batch, LoopIo, sockaddr


def unsupported(key: bytes | None, *socks: socket.socket) -> str | None:
    """Why no compiled loop can run here, or None: what every side needs."""
    if not sys.platform.startswith("linux") or sys.byteorder != "little":
        return "the compiled loop runs on little-endian Linux only"
    if key is not None:
        return "keyed datagrams are checked by the cores' codec only"
    if any(sock.family != socket.AF_INET for sock in socks):
        return "the compiled loop reads IPv4 sockets only"
    return None


class CompiledSide:
    """One endpoint's compiled loop: its I/O, its batch, and its kernel's arguments."""

    row_floats: np.dtype
    """The side's row floats (common/compiled_batch.py's Batch)."""

    def __init__(self, run_ticks: Callable, sock: socket.socket, peer: tuple[str, int],
                 side: socket.socket | None, clock: str, t0: int, period_ns: int, arguments: tuple):
        self.batch = Batch(self.row_floats)
        self._run_ticks = run_ticks
        self._io = LoopIo(sock.fileno(), sockaddr(peer), side.fileno() if side is not None else -1, CLOCKS[clock],
                          t0, period_ns)
        self._arguments = arguments
        self.ticks = 0
        """Ticks run compiled so far."""

    def prepare(self) -> None:
        """Load the loop from numba's cache (or compile it) with a call that runs no tick."""
        from telemu.common.compiled_io import compiled_entry

        self._run_ticks = compiled_entry(self._run_ticks, (0, 0, 0, 0, self._io, self.batch.arrays,
                                                           *self._arguments))

    def set_epoch(self, t0: int) -> None:
        """The run's epoch, once the go has fixed it (common/readiness.py)."""
        self._io = self._io._replace(t0=t0)

    def run(self, k: int, k_end: int, phase: int, late: int) -> tuple[int, int, int]:
        """Ticks k..k_end-1 at their deadlines: (next tick, why it returned, that tick's lateness)."""
        reached, why, late = self._call(k, k_end, phase, late)
        self.ticks += reached - k
        return reached, why, late

    def _call(self, k: int, k_end: int, phase: int, late: int) -> Any:
        return self._run_ticks(k, k_end, phase, late, self._io, self.batch.arrays, *self._arguments)


def load_compiled(make: Callable[[], Any]) -> Any:
    """The compiled loop `make` builds, loaded from numba's cache (or compiled); else why the
    Python loop runs, a string (`make` may return one itself). A process calls this before it
    says it is ready (common/readiness.py), so the choice is made before the epoch."""
    try:
        fast = make()
        if isinstance(fast, str):
            return fast
        fast.prepare()
    except Exception as e:  # numba's own failure: the Python loop still runs the core
        return f"the compiled loop could not be built: {type(e).__name__}: {e}"
    return fast


class LoopReport:
    """Which loop ran, and why it changed: a process's stats' "loop" entry (docs/realtime.md)."""

    def __init__(self, fast: Any):
        self.started = not isinstance(fast, str)
        self.compiled = self.started
        """The compiled loop runs now."""
        self.reason = "" if self.started else fast
        """Why the Python loop runs (or took over)."""
        self.fallback: int | float | None = None
        """Where the Python loop took over (a tick, or seconds into the run)."""

    def fall_back(self, at: int | float, reason: str) -> None:
        self.compiled = False
        self.fallback, self.reason = at, reason

    def stats(self, progress: tuple[str, int], fallback: str) -> dict[str, Any]:
        """The entry, with how far the compiled loop came and the key its fallback is named by."""
        return {"compiled": self.started, progress[0]: progress[1], fallback: self.fallback,
                "python_because": self.reason}
