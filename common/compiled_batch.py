"""A compiled loop's batch: the buffers it fills between two returns to the driver (docs/realtime.md).

Every datagram it read (bytes, the tick it came before, when), and for each
tick its lateness, its time and the datagram it sent; the driver
(common/realtime_driver.py) hands them all to the core. Plain numpy: the
driver imports this without numba.
"""

from __future__ import annotations

import socket
import struct

import numpy as np

from telemu.common.compiled_codes import A_SIZE

CLOCKS = {"monotonic": 1, "wall": 0}
"""CLOCK_MONOTONIC (time.monotonic_ns) and CLOCK_REALTIME (time.time_ns)."""
MAX_DATAGRAM = 2048
"""Bytes read per datagram, as common/process.py reads them: a longer one shows as oversize."""
DRAIN_LIMIT = 256
"""Datagrams read per tick at most, as common/process.py's DatagramReader."""
BATCH_TICKS = 16
"""Ticks per return to the driver at a 1 ms tick (proportionally fewer at a shorter one). The
driver then writes the batch's records (and in run.loop = "checked" hands it to the core, about
0.6 ms): short enough to fit before the next deadline, long enough to amortise the return."""
BATCH_DATAGRAMS = 1024
"""Datagrams a batch holds; a loop returns early when fewer than a drain's worth remain free."""
BATCH_END, SIDE, PYTHON = 0, 1, 2
"""Why a loop returned: the batch is done, a side input waits (the operator, netem's live control),
or (netem only) a datagram needs the pair's rules."""
ARRIVAL, RELEASE = 0, 1
"""netem's events: a datagram read, a release time (netem/compiled_loop.py)."""
ROW_FLOATS = 11
"""The most floats a row has (the slave's)."""
# Counts, one int64 array per batch: what the loop read or logged since the driver last took them.
C_FOREIGN, C_SEND_ERRORS, C_RECV_ERRORS, C_ARRIVALS, C_SIZE = 0, 1, 2, 3, 4
C_EVENTS = C_ARRIVALS
"""netem's batch counts its events (arrivals and releases) where an endpoint's counts datagrams."""


def views(base: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The u8, u32, i64 and f64 views of float64 buffers `base` (last axis: one datagram), so
    that each header field is one indexed load (common/compiled_wire.py)."""
    return base.view(np.uint8), base.view(np.uint32), base.view(np.int64), base


def sockaddr(address: tuple[str, int]) -> np.ndarray:
    """The struct sockaddr_in of an IPv4 (host, port), as bytes in an array."""
    raw = struct.pack("=H", socket.AF_INET) + struct.pack("!H", address[1]) + socket.inet_aton(address[0])
    out = np.zeros(16, np.uint8)
    out[:len(raw)] = np.frombuffer(raw, np.uint8)
    return out


class Batch:
    """The buffers a loop fills between two returns to the driver."""

    def __init__(self, capacity: int = BATCH_DATAGRAMS, ticks: int = BATCH_TICKS):
        self.capacity = capacity
        self.arrivals = views(np.zeros((capacity, MAX_DATAGRAM // 8)))
        self.arrival_meta = np.zeros((capacity, A_SIZE), np.int64)
        """Per datagram: the columns A_TICK .. A_DELAY of common/compiled_codes.py."""
        self.sent = views(np.zeros((ticks, 1408 // 8)))
        self.tick_meta = np.zeros((ticks, 3), np.int64)
        """Per tick of the batch: lateness (ns), the tick's time (ns since the epoch), the sent length."""
        self.rows = np.zeros((ticks, ROW_FLOATS))
        """Per tick: its row's floats, in its record's order (MasterRow's t..u, omega_fb; SlaveRow's
        t..load, u_arm, contact_Nm, penetration_rad)."""
        self.row_ints = np.zeros((ticks, 4), np.int64)
        """Per tick: its row's state (0 RUNNING, 1 DEGRADED, 2 SAFE_HOLD), the seq played, occupancy, underruns."""
        self.counts = np.zeros(C_SIZE, np.int64)
        self.scratch = np.zeros(8, np.int64)
        """Two timespecs, a socklen_t and a peeked byte."""
        self.address = np.zeros(16, np.uint8)
        """The sockaddr a datagram came from."""

    def as_tuple(self) -> tuple:
        return (self.arrivals, self.arrival_meta, self.sent, self.tick_meta, self.counts, self.scratch,
                self.address, self.rows, self.row_ints)
