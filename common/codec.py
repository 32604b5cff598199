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
so the receive path can count it and drop it. Every rule of a datagram's
shape is `frame_verdict`, compiled: `decode` calls it from Python and the
compiled real-time loops call it on their receive path
(common/compiled_wire.py), so both refuse the same bytes for the same
reason because they run the same code.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from telemu.common.jit import FastCall, jit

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


REASONS = tuple(Reason)
"""Each Reason by its code: the number `frame_verdict` returns."""
(_OVERSIZE, _TRUNCATED, _BAD_VERSION, _BAD_KIND, _BAD_FLAGS, _BAD_COUNT, _BAD_LENGTH,
 _BAD_CRC) = (REASONS.index(r) for r in (Reason.OVERSIZE, Reason.TRUNCATED, Reason.BAD_VERSION, Reason.BAD_KIND,
                                         Reason.BAD_FLAGS, Reason.BAD_COUNT, Reason.BAD_LENGTH, Reason.BAD_CRC))
WIDTH = (0, SAMPLE_WIDTH[Kind.CONTROL], SAMPLE_WIDTH[Kind.FEEDBACK])
"""Floats per sample, by kind's number (0 is no kind)."""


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
    fault, crc_at, finite = _frame_verdict(np.frombuffer(data, np.uint8), len(data))
    if fault >= 0:
        return Rejection(REASONS[fault])
    _, kind, flags, count, session, seq, send_time_ns = HEADER.unpack_from(data)
    if key:
        if not flags & FLAG_TAG:
            return Rejection(Reason.MISSING_TAG)
        signed = crc_at + CRC.size
        if not hmac.compare_digest(data[signed:], _tag(key, data[:signed])):
            return Rejection(Reason.BAD_TAG)
    if not finite:
        return Rejection(Reason.NON_FINITE)
    samples = _SAMPLE_STRUCTS[count * WIDTH[kind]].unpack_from(data, HEADER.size)
    if flags & FLAG_SCHEDULE:
        return Datagram(_KINDS[kind], session, seq, send_time_ns, samples,
                        SCHEDULE.unpack_from(data, crc_at - SCHEDULE.size))
    return Datagram(_KINDS[kind], session, seq, send_time_ns, samples)


@jit
def frame_verdict(u8, n):
    """The rules of a datagram's shape, in their order, on the n bytes of u8 (any bytes at all):
    (the code in REASONS of the first it breaks, or -1; where its CRC sits; whether every sample is
    finite). The tag, which needs a key, is `decode`'s alone: it is checked after the CRC and
    before the samples' finiteness."""
    if n > MAX_DATAGRAM_BYTES:
        return _OVERSIZE, 0, False
    if n < HEADER_BYTES + CRC_BYTES:
        return _TRUNCATED, 0, False
    version, kind, flags, count = np.int64(u8[0]), np.int64(u8[1]), np.int64(u8[2]), np.int64(u8[3])
    if version != VERSION:
        return _BAD_VERSION, 0, False
    if kind < 1 or kind > 2:
        return _BAD_KIND, 0, False
    if flags & ~KNOWN_FLAGS:
        return _BAD_FLAGS, 0, False
    if count < 1 or count > MAX_SAMPLES:
        return _BAD_COUNT, 0, False
    n_values = count * WIDTH[kind]
    crc_at = HEADER_BYTES + 8 * n_values + (SCHEDULE_BYTES if flags & FLAG_SCHEDULE else 0)
    if n != crc_at + CRC_BYTES + (TAG_BYTES if flags & FLAG_TAG else 0):
        return _BAD_LENGTH, 0, False
    if _u32_at(u8, crc_at) != crc32(u8, crc_at):
        return _BAD_CRC, 0, False
    for i in range(n_values):
        at = HEADER_BYTES + 8 * i
        # IEEE 754: a double is infinite or NaN exactly when its 11 exponent bits are all set
        # (the top 7 bits of its last byte, little-endian, and the top 4 of the one before).
        if u8[at + 7] & 0x7F == 0x7F and u8[at + 6] & 0xF0 == 0xF0:
            return -1, crc_at, False
    return -1, crc_at, True


_frame_verdict = FastCall(frame_verdict)
"""Every datagram's call, past numba's dispatch (common/jit.py). One for the module: its argument is
always a datagram's bytes as a one-dimensional uint8 array, whatever the datagram."""


def _crc_table() -> np.ndarray:
    table = np.zeros(256, np.int64)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        table[i] = c
    return table


CRC_TABLE = _crc_table()
"""CRC-32 (ISO-HDLC, reflected 0xEDB88320): zlib.crc32's, byte at a time."""


@jit
def crc32(u8, n):
    """zlib.crc32 of the first n bytes of u8 (`encode` uses zlib's own, and a test holds the two equal)."""
    crc = np.int64(0xFFFFFFFF)
    for i in range(n):
        crc = CRC_TABLE[(crc ^ u8[i]) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


@jit
def _u32_at(u8, i):
    return np.int64(u8[i]) | (np.int64(u8[i + 1]) << 8) | (np.int64(u8[i + 2]) << 16) | (np.int64(u8[i + 3]) << 24)


def peek_seq(data: bytes) -> int:
    """The sequence id in a datagram's header, without validating anything; -1 if too short.

    For labels only: netem's fate log, and the arrival log of a rejected datagram.
    """
    if len(data) < HEADER.size:
        return -1
    return HEADER.unpack_from(data)[5]


def _tag(key: bytes, signed: bytes) -> bytes:
    return hmac.new(key, signed, hashlib.sha256).digest()[:TAG_BYTES]
