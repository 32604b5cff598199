"""The wire codec: one datagram per tick per direction (docs/protocol.md).

Layout (version 2, little-endian), documented byte by byte in
docs/protocol.md:

    header   24 bytes  version u8, kind u8, flags u8, count u8,
                       session u32, seq u64, send_time_ns i64
    samples  count * width float64, newest first (sample seq, seq-1, ...)
    schedule 16 bytes  tick i64, a u32, b u32, only if FLAG_SCHEDULE (the
                       adaptive regulator's announcement or report,
                       common/adaptive.py)
    crc      4 bytes   CRC-32 of everything before it
    tag      16 bytes  truncated HMAC-SHA256 of everything before it,
                       only if FLAG_TAG

A control sample is one float (u in A); a feedback sample is two
(theta in rad, omega in rad/s).

`decode` never raises: bad input comes back as a `Rejection` with a reason,
so the receive path can count it and drop it.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

VERSION = 2
MAX_SAMPLES = 32
MAX_DATAGRAM_BYTES = 1400
TAG_BYTES = 16

FLAG_TAG = 0x02
"""Bit 0 carried the slave's actual state in version 1; it is now refused."""
FLAG_SCHEDULE = 0x04
"""A schedule block follows the samples; only regulator.mode = "adaptive" sends one."""
KNOWN_FLAGS = FLAG_TAG | FLAG_SCHEDULE

HEADER = struct.Struct("<BBBBIQq")
CRC = struct.Struct("<I")
SCHEDULE = struct.Struct("<qII")
HEADER_BYTES, SCHEDULE_BYTES, CRC_BYTES = HEADER.size, SCHEDULE.size, CRC.size


class Kind(enum.IntEnum):
    CONTROL = 1
    FEEDBACK = 2


SAMPLE_WIDTH = {Kind.CONTROL: 1, Kind.FEEDBACK: 2}
_KINDS = {int(k): k for k in Kind}


class Reason(enum.Enum):
    """Why a datagram was rejected; each is counted separately."""

    OVERSIZE = "oversize"
    TRUNCATED = "truncated"
    BAD_VERSION = "bad_version"
    BAD_KIND = "bad_kind"
    BAD_FLAGS = "bad_flags"
    BAD_COUNT = "bad_count"
    BAD_LENGTH = "bad_length"
    BAD_CRC = "bad_crc"
    BAD_TAG = "bad_tag"
    MISSING_TAG = "missing_tag"
    NON_FINITE = "non_finite"


@dataclass(frozen=True, slots=True)
class Rejection:
    reason: Reason


class Datagram(NamedTuple):
    kind: Kind
    session: int
    """Sender's random id, new at every process start."""
    seq: int
    """Sender's tick index k; samples[0] is the sample of tick k."""
    send_time_ns: int
    """Sender's clock at send, ns since the run's epoch."""
    samples: tuple[float, ...]
    """Flat, newest first: u's for control, (theta, omega) pairs for feedback."""
    schedule: tuple[int, int, int] | None = None
    """The schedule block (tick, a, b), if the datagram carries one."""

    @property
    def n_samples(self) -> int:
        return len(self.samples) // SAMPLE_WIDTH[self.kind]


_SAMPLE_STRUCTS = {n: struct.Struct(f"<{n}d") for n in range(1, 2 * MAX_SAMPLES + 1)}


def encode(
    kind: Kind,
    session: int,
    seq: int,
    send_time_ns: int,
    samples: Sequence[float],
    key: bytes | None = None,
    schedule: tuple[int, int, int] | None = None,
) -> bytes:
    """Encode one datagram. `samples` is flat and newest first."""
    width = SAMPLE_WIDTH[kind]
    n_values = len(samples)
    count = n_values // width
    if count * width != n_values or not 1 <= count <= MAX_SAMPLES:
        raise ValueError(f"{n_values} values is not 1..{MAX_SAMPLES} samples of width {width}")
    flags = (FLAG_TAG if key else 0) | (FLAG_SCHEDULE if schedule is not None else 0)
    body = HEADER.pack(VERSION, kind, flags, count, session, seq, send_time_ns)
    body += _SAMPLE_STRUCTS[n_values].pack(*samples)
    if schedule is not None:
        body += SCHEDULE.pack(*schedule)
    body += CRC.pack(zlib.crc32(body))
    if key:
        body += _tag(key, body)
    return body


def decode(data: bytes, key: bytes | None = None) -> Datagram | Rejection:
    """Decode one datagram, or say why not. Never raises on any input.

    With `key`, a datagram must carry a valid tag; without it, a tagged
    datagram is accepted on its CRC alone (the tag is not checked).
    """
    size = len(data)
    if size > MAX_DATAGRAM_BYTES:
        return Rejection(Reason.OVERSIZE)
    if size < HEADER.size + CRC.size:
        return Rejection(Reason.TRUNCATED)
    version, kind, flags, count, session, seq, send_time_ns = HEADER.unpack_from(data)
    layout = _LAYOUTS.get((version, kind, flags, count))
    if layout is None:
        return Rejection(_header_fault(version, kind, flags, count))
    kind, values, crc_at, expected = layout
    if size != expected:
        return Rejection(Reason.BAD_LENGTH)
    if CRC.unpack_from(data, crc_at)[0] != zlib.crc32(memoryview(data)[:crc_at]):
        return Rejection(Reason.BAD_CRC)
    if key:
        if not flags & FLAG_TAG:
            return Rejection(Reason.MISSING_TAG)
        signed = crc_at + CRC.size
        if not hmac.compare_digest(data[signed:], _tag(key, data[:signed])):
            return Rejection(Reason.BAD_TAG)
    samples = values.unpack_from(data, HEADER.size)
    if not _all_finite(samples):
        return Rejection(Reason.NON_FINITE)
    if flags & FLAG_SCHEDULE:
        return Datagram(kind, session, seq, send_time_ns, samples,
                        SCHEDULE.unpack_from(data, crc_at - SCHEDULE.size))
    return Datagram(kind, session, seq, send_time_ns, samples)


def _make_layouts() -> dict[tuple[int, int, int, int], tuple]:
    """Every valid (version, kind, flags, count): what follows the header, and where."""
    layouts = {}
    for kind in Kind:
        for flags in (0, FLAG_TAG, FLAG_SCHEDULE, FLAG_TAG | FLAG_SCHEDULE):
            for count in range(1, MAX_SAMPLES + 1):
                n_values = count * SAMPLE_WIDTH[kind]
                crc_at = HEADER.size + 8 * n_values + (SCHEDULE.size if flags & FLAG_SCHEDULE else 0)
                size = crc_at + CRC.size + (TAG_BYTES if flags & FLAG_TAG else 0)
                layouts[(VERSION, int(kind), flags, count)] = (
                    kind, _SAMPLE_STRUCTS[n_values], crc_at, size)
    return layouts


def _header_fault(version: int, kind: int, flags: int, count: int) -> Reason:
    if version != VERSION:
        return Reason.BAD_VERSION
    if kind not in _KINDS:
        return Reason.BAD_KIND
    if flags & ~KNOWN_FLAGS:
        return Reason.BAD_FLAGS
    return Reason.BAD_COUNT


_LAYOUTS = _make_layouts()


def peek_seq(data: bytes) -> int:
    """The sequence id in a datagram's header, without validating anything; -1 if too short.

    For labels only: netem's fate log, and the arrival log of a rejected datagram.
    """
    if len(data) < HEADER.size:
        return -1
    return HEADER.unpack_from(data)[5]


def _all_finite(values: tuple[float, ...]) -> bool:
    # A finite sum means every term is finite (inf and NaN propagate); only an
    # overflowing sum of finite terms needs the term-by-term check.
    total = sum(values)
    if total - total == 0.0:
        return True
    return all(math.isfinite(v) for v in values)


def _tag(key: bytes, signed: bytes) -> bytes:
    return hmac.new(key, signed, hashlib.sha256).digest()[:TAG_BYTES]
