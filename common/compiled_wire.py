"""The wire's common path, compiled by numba: encode a datagram, and decide what an arriving one does.

This is common/codec.py and the Inbox of common/endpoint.py for the case a
compiled real-time loop handles (docs/realtime.md): no key, a fixed or
threshold regulator, one sender session. A datagram lives in one 8-byte
aligned buffer seen four ways (u8, u32, i64, f64), so each header field is
one indexed load: version, kind, flags and count are bytes 0-3, the session
u32[1], seq i64[1], send_time_ns i64[2], the samples f64[3:], and the CRC
the u32 after them (docs/protocol.md).

`accept` says ACCEPTED (and stores the samples, as Inbox.receive would),
REJECTED (the cores would refuse it and change nothing but a count), or
PYTHON: a case only the cores decide (a sender session replacing another,
a sequence id beyond 2^63). The cores see every datagram anyway: the
driver hands each one to them after the tick, and checks that they sent
what the loop sent.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from common.compiled_core import store

ACCEPTED, REJECTED, PYTHON = 0, 1, 2
VERSION, FLAG_TAG, FLAG_SCHEDULE, KNOWN_FLAGS = 2, 0x02, 0x04, 0x06
HEADER_BYTES, MAX_SAMPLES, MAX_DATAGRAM_BYTES, TAG_BYTES, SCHEDULE_BYTES = 24, 32, 1400, 16, 16
CONTROL, FEEDBACK = 1, 2
"""common/codec.py's Kind."""
WIDTH = (0, 1, 2)
"""Floats per sample, by kind."""
# Session state, one int64 array per receiver.
S_ADOPTED, S_PEER, S_LAST_ACCEPTED = 0, 1, 2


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


@numba.njit(cache=True)
def crc32(u8, n):
    crc = np.int64(0xFFFFFFFF)
    for i in range(n):
        crc = CRC_TABLE[(crc ^ u8[i]) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


@numba.njit(cache=True)
def encode(buf, kind, session, seq, send_time_ns, history, k):
    """codec.encode of the sample of tick k and the 31 before it (history[j % 32] is tick j's),
    without key or schedule, into buf = (u8, u32, i64, f64); returns its length."""
    u8, u32, i64, f64 = buf
    width = WIDTH[kind]
    count = min(k + 1, MAX_SAMPLES)
    u8[0], u8[1], u8[2], u8[3] = VERSION, kind, 0, count
    u32[1] = session
    i64[1] = seq
    i64[2] = send_time_ns
    for i in range(count):
        for j in range(width):
            f64[3 + i * width + j] = history[(k - i) % MAX_SAMPLES, j]
    crc_at = HEADER_BYTES + 8 * count * width
    u32[crc_at // 4] = crc32(u8, crc_at)
    return crc_at + 4


@numba.njit(cache=True)
def accept(buf, n, now_ns, kind, limits, fresh_ns, takeover_ns, session, rx):
    """What Inbox.receive does with the n-byte datagram in buf, arriving at now_ns:
    ACCEPTED (stored into the regulator rx), REJECTED or PYTHON (see the module's docstring)."""
    u8, u32, i64, f64 = buf
    if n > MAX_DATAGRAM_BYTES or n < HEADER_BYTES + 4:
        return REJECTED
    version, got, flags, count = np.int64(u8[0]), np.int64(u8[1]), np.int64(u8[2]), np.int64(u8[3])
    if version != VERSION or got < 1 or got > 2 or flags & ~KNOWN_FLAGS or count < 1 or count > MAX_SAMPLES:
        return REJECTED
    n_values = count * WIDTH[got]
    crc_at = HEADER_BYTES + 8 * n_values + (SCHEDULE_BYTES if flags & FLAG_SCHEDULE else 0)
    if n != crc_at + 4 + (TAG_BYTES if flags & FLAG_TAG else 0) or u32[crc_at // 4] != crc32(u8, crc_at):
        return REJECTED  # without a key a tag is not checked, as codec.decode does
    for i in range(n_values):
        if not math.isfinite(f64[3 + i]):
            return REJECTED
    if got != kind or flags & FLAG_SCHEDULE:  # wrong kind; a schedule block is implausible here
        return REJECTED
    width = WIDTH[kind]
    for component in range(width):
        limit = limits[component]
        for i in range(count):
            v = f64[3 + i * width + component]
            if not (-limit <= v <= limit):
                return REJECTED
    sender, seq, sent_at = np.int64(u32[1]), i64[1], i64[2]
    if seq < 0:
        return PYTHON  # a u64 beyond int64: the cores' arithmetic, not ours
    if session[S_ADOPTED] == 0 or sender != session[S_PEER]:
        if sent_at < now_ns - fresh_ns or sent_at > now_ns + fresh_ns:
            return REJECTED  # not fresh (written so that no int64 can overflow)
        if session[S_ADOPTED] == 0:
            session[S_ADOPTED], session[S_PEER] = 1, sender
        elif now_ns - session[S_LAST_ACCEPTED] < takeover_ns:
            return REJECTED  # another session while this one is alive
        else:
            return PYTHON  # a takeover: the cores' candidate rules
    ri, cell_seq, cell_value, own, seen, missed, held = rx
    store(ri, cell_seq, cell_value, own, seen, missed, f64[3:3 + n_values].reshape((count, width)), seq, count)
    session[S_LAST_ACCEPTED] = now_ns
    return ACCEPTED
