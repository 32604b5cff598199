"""A compiled loop's batch: the buffers it fills between two returns to the driver (docs/realtime.md).

Every datagram it read (bytes, the tick it came before, when), and for each
tick its lateness, its time and the datagram it sent; the driver
(common/realtime_driver.py) hands them all to the core. Plain numpy: the
driver imports this without numba.
"""

from __future__ import annotations

import socket
import struct
from typing import Any, NamedTuple

import numpy as np

CLOCKS = {"monotonic": 1, "wall": 0}
"""CLOCK_MONOTONIC (time.monotonic_ns) and CLOCK_REALTIME (time.time_ns)."""
MAX_DATAGRAM = 2048
"""Bytes read per datagram, as common/process.py reads them: a longer one shows as oversize."""
DRAIN_LIMIT = 256
"""Datagrams read per tick at most, as common/process.py's DatagramReader."""
BATCH_TICKS = 16
"""Ticks per return to the driver at a 1 ms tick (proportionally fewer at a shorter one), where
the driver writes the batch's records: short enough to fit before the next deadline, long
enough to amortise the return."""
BATCH_DATAGRAMS = 1024
"""Datagrams a batch holds; a loop returns early when fewer than a drain's worth remain free."""
BATCH_END, SIDE, PYTHON = 0, 1, 2
"""Why a loop returned: the batch is done, a side input waits (the operator, netem's live control),
or (netem only) a datagram needs the pair's rules."""
ARRIVAL, RELEASE = 0, 1
"""netem's events: a datagram read, a release time (netem/compiled_loop.py)."""
_I64 = np.int64
ARRIVAL_META = np.dtype([("tick", _I64), ("at_ns", _I64), ("length", _I64), ("status", _I64), ("seq", _I64),
                         ("session", _I64), ("delay_ns", _I64)])
"""Per datagram read: the tick it came before, when it was read (ns since the epoch), its length, and
its Arrival's status (a STATUSES number), seq (a u64's bits), session and delay (common/endpoint.py)."""
TICK_META = np.dtype([("lateness_ns", _I64), ("at_ns", _I64), ("sent_bytes", _I64)])
"""Per tick of a batch: how late it began, its time (ns since the epoch), the length of the datagram it sent."""
ROW_INTS = np.dtype([("state", _I64), ("played", _I64), ("occupancy", _I64), ("underruns", _I64)])
"""Per tick: its row's state (0 RUNNING, 1 DEGRADED, 2 SAFE_HOLD), the seq played (-1 if held), and the
regulator's occupancy and underruns."""
COUNTS = np.dtype([("foreign", _I64), ("send_errors", _I64), ("recv_errors", _I64), ("arrivals", _I64)])
"""What an endpoint's loop counted since the driver last took them: datagrams from strangers, failed
sends and reads, and the datagrams in the batch."""


class LoopIo(NamedTuple):
    """What an endpoint's loop talks through and keeps time by."""

    fd: int
    peer: np.ndarray
    """The struct sockaddr_in it sends to and hears from (`sockaddr`)."""
    side_fd: int
    """A side input's socket (the operator's), or -1."""
    clock: int
    """CLOCKS' number of the run's clock."""
    t0: int
    """The epoch, ns on that clock."""
    period_ns: int


class Wire(NamedTuple):
    """What an endpoint's loop receives by and sends as (common/compiled_wire.py's `accept`)."""

    kind: int
    """The Kind it receives (a FEEDBACK master sends CONTROL, and so on)."""
    limits: np.ndarray
    """The largest plausible sample's components."""
    fresh_ns: int
    takeover_ns: int
    """The Inbox's freshness and takeover times (common/endpoint.py)."""
    session: Any
    """The receiver's SessionState."""
    own_session: int
    """The session it sends as."""
    schedule: Any
    """The adaptive regulator's parts (common/adaptive.py's Schedule), `on` False in fixed mode."""


class BatchArrays(NamedTuple):
    """A batch as its loop takes it (`Batch.arrays`)."""

    arrivals: tuple
    meta: np.ndarray
    sent: tuple
    ticks: np.ndarray
    counts: np.ndarray
    scratch: np.ndarray
    address: np.ndarray
    rows: np.ndarray
    row_ints: np.ndarray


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

    def __init__(self, row_floats: np.dtype, capacity: int = BATCH_DATAGRAMS, ticks: int = BATCH_TICKS):
        """`row_floats`: the side's row floats, a record of float64 fields (master/compiled.py's
        MASTER_FLOATS, slave/compiled.py's SLAVE_FLOATS)."""
        self.capacity = capacity
        self.arrays = BatchArrays(
            arrivals=views(np.zeros((capacity, MAX_DATAGRAM // 8))),
            meta=np.zeros(capacity, ARRIVAL_META),
            sent=views(np.zeros((ticks, 1408 // 8))),
            ticks=np.zeros(ticks, TICK_META),
            counts=np.zeros(1, COUNTS),
            scratch=np.zeros(8, np.int64),  # two timespecs, a socklen_t and a peeked byte
            address=np.zeros(16, np.uint8),  # the sockaddr a datagram came from
            rows=np.zeros(ticks, row_floats),
            row_ints=np.zeros(ticks, ROW_INTS),
        )

    @property
    def arrivals_held(self) -> int:
        return int(self.arrays.counts[0]["arrivals"])

    def take_counts(self, into: dict[str, int]) -> None:
        """The batch's counts into `into` (`take_counts`); the next batch starts with no arrival."""
        take_counts(self.arrays.counts, into)
        self.arrays.counts[0]["arrivals"] = 0


def take_counts(counts: np.ndarray, into: dict[str, int]) -> None:
    """Add a loop's counts (COUNTS, or netem's) of foreign datagrams and failed sends and reads to
    `into`, and start them again from 0."""
    for key in ("foreign", "send_errors", "recv_errors"):
        into[key] += int(counts[0][key])
        counts[0][key] = 0
