"""The wire's common path, compiled by numba: encode a datagram, and decide what an arriving one does.

This is what a compiled real-time loop runs (docs/realtime.md: no key, every
regulator) in front of the Inbox's own checks (`admit`, common/endpoint.py).
A datagram lives in one 8-byte aligned buffer seen four ways (u8, u32, i64,
f64), so each header field is one indexed load: version, kind, flags and
count are bytes 0-3, the session u32[1], seq i64[1], send_time_ns i64[2],
the samples f64[3:], then the schedule block if the flags say so (an i64
and two u32), and the CRC the u32 after them (docs/protocol.md).

`accept` decides as Inbox.receive does, check for check and in the same
order: the codec's verdict (codec.frame_verdict, the same function
codec.decode calls), the kind, the sequence id and the schedule block, then
`admit` (plausibility, the sessions' rules, the samples stored when it is
"ok" or "dup"), then the block taken; and it writes the Arrival the core
would log.
"""

from __future__ import annotations

import numpy as np

from telemu.common.adaptive import block_valid, take_block
from telemu.common.codec import (
    FLAG_SCHEDULE,
    HEADER_BYTES,
    MAX_SAMPLES,
    REASONS,
    SCHEDULE_BYTES,
    VERSION,
    WIDTH,
    Kind,
    Reason,
    crc32,
    frame_verdict,
)
from telemu.common.compiled_codes import STATUSES
from telemu.common.endpoint import Status, admit
from telemu.common.jit import inline, jit

CONTROL, FEEDBACK = int(Kind.CONTROL), int(Kind.FEEDBACK)
assert HEADER_BYTES == 24 and SCHEDULE_BYTES == 16  # the buffer's views below index the header by these
OK, DUP, IMPLAUSIBLE, WRONG_KIND = (STATUSES.index(s.value) for s in (Status.OK, Status.DUPLICATE,
                                                                      Status.IMPLAUSIBLE, Status.WRONG_KIND))
NON_FINITE = STATUSES.index(Reason.NON_FINITE.value)
STATUS_OF_REASON = np.array([STATUSES.index(r.value) for r in REASONS], dtype=np.int64)
"""The STATUSES number of each Reason, by its code in codec.REASONS."""


@jit
def encode(buf, kind, session, seq, send_time_ns, history, k, block):
    """codec.encode of the sample of tick k and the 31 before it (history[j % 32] is tick j's),
    without key, into buf = (u8, u32, i64, f64); returns its length. `block` is (with_block, a, b, c):
    with a schedule block (a: i64, b, c: u32) after the samples if with_block (the adaptive regulator)."""
    u8, u32, i64, f64 = buf
    width = WIDTH[kind]
    count = min(k + 1, MAX_SAMPLES)
    with_block, a, b, c = block
    u8[0], u8[1], u8[2], u8[3] = VERSION, kind, FLAG_SCHEDULE if with_block else 0, count
    u32[1] = session
    i64[1] = seq
    i64[2] = send_time_ns
    for i in range(count):
        for j in range(width):
            f64[3 + i * width + j] = history[(k - i) % MAX_SAMPLES, j]
    crc_at = HEADER_BYTES + 8 * count * width
    if with_block:
        at = crc_at // 8
        i64[at], u32[2 * at + 2], u32[2 * at + 3] = a, b, c
        crc_at += SCHEDULE_BYTES
    u32[crc_at // 4] = crc32(u8, crc_at)
    return crc_at + 4


@jit
def decode_reason(u8, n):
    """codec.decode's verdict, without a key, on the n-byte datagram in u8: its Reason's STATUSES
    index, or -1 if it decodes (codec.frame_verdict decides; without a key a tag is not checked)."""
    fault, _, finite = frame_verdict(u8, n)
    if fault >= 0:
        return STATUS_OF_REASON[fault]
    return -1 if finite else NON_FINITE


@jit
def accept(buf, n, now_ns, tick, kind, limits, fresh_ns, takeover_ns, session, rx, sched, record):
    """Inbox.receive of the n-byte datagram in buf, arriving at now_ns: its status (a STATUSES
    index), counted in the SessionState `session`; "ok" and "dup" store the samples into the
    regulator rx (before receiver tick `tick`), and with the adaptive regulator (`sched`, a
    common/adaptive.py Schedule) its block is judged before and taken after. The Arrival's
    status, seq, session and delay go into `record` (an ARRIVAL_META record)."""
    u8, u32, i64, _ = buf
    status = decode_reason(u8, n)
    if status >= 0:
        record.seq = i64[1] if n >= HEADER_BYTES else -1  # codec.peek_seq
        record.session = -1
    else:
        sender, seq = np.int64(u32[1]), i64[1]
        record.seq, record.session = seq, sender
        status = _judge(buf, sender, seq, i64[2], now_ns, tick, kind, limits, fresh_ns, takeover_ns, session, rx,
                        sched)
    record.status = status
    record.delay_ns = now_ns - i64[2] if status == OK or status == DUP else 0
    session.counts[status] += 1
    return status


@inline
def _judge(buf, sender, seq, sent_at, now_ns, tick, kind, limits, fresh_ns, takeover_ns, session, rx, sched):
    """The Inbox's checks of a datagram the codec decoded: the kind, the sequence id and the
    schedule block (one exactly when the regulator is adaptive, and in range), then `admit`'s
    (plausibility, the session, the samples stored), then the block taken."""
    u8, u32, i64, f64 = buf
    got, count = np.int64(u8[1]), np.int64(u8[3])
    if got != kind:
        return WRONG_KIND
    with_block = (np.int64(u8[2]) & FLAG_SCHEDULE) != 0
    if seq < 0 or with_block != sched.on:  # beyond MAX_SEQ; a block where none belongs, or none where one must be
        return IMPLAUSIBLE
    width = WIDTH[kind]
    at = 3 + count * width  # the block's i64 index, after the samples
    a, b, c = i64[at], np.int64(u32[2 * at + 2]), np.int64(u32[2 * at + 3])
    receives_control = kind == CONTROL
    if with_block and not block_valid(sched, receives_control, a, b, c, tick):
        return IMPLAUSIBLE
    status = admit(session, rx, f64[3:3 + count * width].reshape((count, width)), limits, sender, seq, sent_at,
                   now_ns, fresh_ns, takeover_ns, tick)
    if with_block and (status == OK or status == DUP):
        take_block(sched, receives_control, a, b, c, rx)
    return status
