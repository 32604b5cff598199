"""What master and slave cores share, and the contract both drivers hold them to.

`Endpoint` is that contract: the only methods the real-time driver
(common/realtime_driver.py) and the virtual-time driver
(telemu/virtual_driver.py) call. `EndpointCore` implements it over:

- `Outbox`: the sender's newest samples, one datagram per tick;
- `Inbox`: every datagram that arrives is checked before it may touch the
  regulator (docs/security.md). The checks are, in order: the codec (size,
  CRC, tag, finite values), the kind, physical plausibility, and the
  session. A datagram may start a new sender session only if it is fresh;
  without a key, a live session is never retired. Each datagram's fate is
  logged as an `Arrival`, against the receiver's next tick: the replay
  record.

The plausibility and session rules are written once, compiled (common/jit.py),
over a `SessionState`: the Inbox calls them, and so do the compiled engines
(common/compiled_wire.py, telemu/compiled_kernel.py).
"""

from __future__ import annotations

import enum
from collections import Counter, deque
from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol

import numpy as np

from telemu.common import codec
from telemu.common.auth import ReplayWindow
from telemu.common.codec import Kind, Reason, Rejection
from telemu.common.config import Inbound
from telemu.common.jit import FastCall, RecordView, inline
from telemu.common.regulator import DelayRegulator, reset, store, switch_stats
from telemu.common.states import MACHINE_FIELDS, State, StateMachine


class Status(enum.StrEnum):
    """What became of one arriving datagram, besides the codec's own rejections."""

    OK = "ok"
    """Stored into the regulator."""
    DUPLICATE = "dup"
    """A sequence id this session had already delivered (a netem copy, or a replay)."""
    WRONG_KIND = "wrong_kind"
    IMPLAUSIBLE = "implausible"
    """A sample outside the configured physical range (plant.i_max_A, max_angle_rad, max_speed_rad_s),
    a sequence id beyond MAX_SEQ, or a schedule block where none belongs (or out of range)."""
    OLD_SESSION = "old_session"
    """From a sender session this receiver has retired."""
    NOT_FRESH = "not_fresh"
    """It would start a new session, but was sent longer than regulator.fresh_ms ago."""
    LIVE_SESSION = "live_session"
    """Without a key: from a new session while the current one is alive."""
    PENDING = "pending"
    """Without a key: from a new session, not yet confirmed by TAKEOVER_DATAGRAMS in order."""
    TOO_OLD = "too_old"
    """With a key: below the anti-replay window."""


STATUSES = (Status.OK.value, Status.DUPLICATE.value, Status.IMPLAUSIBLE.value, Status.NOT_FRESH.value,
            *(r.value for r in Reason), Status.WRONG_KIND.value, Status.OLD_SESSION.value,
            Status.LIVE_SESSION.value, Status.PENDING.value, Status.TOO_OLD.value)
"""Every status an arrival can have, by number: the compiled engines' codes (the virtual-time kernel
uses the first ones: telemu/compiled_kernel.py)."""
OK, DUP, IMPLAUSIBLE, NOT_FRESH, OLD_SESSION, LIVE_SESSION, PENDING = (
    STATUSES.index(s.value) for s in (Status.OK, Status.DUPLICATE, Status.IMPLAUSIBLE, Status.NOT_FRESH,
                                      Status.OLD_SESSION, Status.LIVE_SESSION, Status.PENDING))
ADOPTED = -1
"""What `judge_session` gives when the datagram's session is (now) the receiver's."""
DELIVERED = frozenset({Status.OK.value, Status.DUPLICATE.value})
"""The statuses of datagrams that reached the regulator, which replay delivers again."""
TAKEOVER_DATAGRAMS = 8
"""Without a key, a new session replaces a silent one after this many in-order datagrams."""
RETIRED_SESSIONS = 16
"""Sender sessions a receiver remembers as replaced, to refuse their stragglers (old_session)."""
MAX_SEQ = 2**63 - 1
"""The largest plausible sequence id. It counts the sender's ticks, and 2^63 of them at 1 kHz take
292 million years: a larger one is forged, and refusing it keeps every id an int64 (the compiled
loops' arithmetic, docs/realtime.md)."""


class Arrival(NamedTuple):
    """One datagram handed to a core: the replay record (docs/recording.md)."""

    tick: int
    """The receiver tick before whose playout the datagram was handed in."""
    seq: int
    session: int
    status: str
    """A `Status`, or a codec rejection reason."""
    delay_ns: int
    """Arrival time minus the sender's timestamp (one clock on one host); 0 if rejected."""


class Endpoint(Protocol):
    """A master or slave core, as both drivers see it."""

    name: str
    """"master" or "slave": its files, telemetry and stats are named after it."""
    Row: type
    """The NamedTuple of its per-tick rows; the CSV columns are its fields."""

    @property
    def state(self) -> State: ...

    def receive(self, datagram: bytes, now_ns: int) -> Arrival:
        """A datagram arrived at now_ns (ns since the epoch); never raises."""

    def tick(self, k: int, now_ns: int) -> tuple[bytes, Any]:
        """Run tick k at now_ns: the datagram to send and the row."""

    def stats(self) -> dict[str, Any]:
        """Every count so far, JSON-ready (written to <name>_stats.json)."""

    def telemetry(self) -> dict[str, Any]:
        """The live readouts for the dashboard, JSON-ready."""

    def peer_datagram(self, seq: int, now_ns: int) -> bytes:
        """A plausible datagram of its peer's, for warming up (EndpointCore.peer_datagram)."""


SESSION = np.dtype([
    ("adopted", np.bool_), ("peer", np.int64), ("last_accepted_ns", np.int64), ("candidate", np.int64),
    ("candidate_seq", np.int64), ("candidate_count", np.int64), ("resyncs", np.int64),
    ("last_delay_ns", np.int64), ("retired_n", np.int64),
    ("second", np.int64), ("second_floor_ns", np.int64), ("last_second", np.int64), ("last_floor_ns", np.int64),
])
"""A receiver's view of its sender: whether a session is adopted and which; when a datagram was
last accepted, and its delay; the candidate replacing a silent sender (its session, its newest seq,
how many in order); how many times a new session replaced the old; how many sessions are retired;
and the delay floor, the smallest delay accepted in the current second of the receiver's clock
and in the last complete one (-1: none yet), from which the clock offset is estimated
(common/clock_offset.py)."""


class SessionState(NamedTuple):
    scalars: np.ndarray
    """One SESSION record."""
    retired: np.ndarray
    """The sessions replaced, a ring of RETIRED_SESSIONS by retired_n: their stragglers are refused."""
    counts: np.ndarray
    """Datagrams by status (a STATUSES number), for the compiled loops (the Inbox counts by name)."""


def session_state() -> SessionState:
    """A receiver's session state before any datagram."""
    scalars = np.zeros(1, SESSION)
    scalars[0]["candidate"] = -1
    scalars[0]["second"] = scalars[0]["last_second"] = -1
    return SessionState(scalars, np.zeros(RETIRED_SESSIONS, np.int64), np.zeros(len(STATUSES), np.int64))


@inline
def plausible(values, limits):
    """Whether every sample's components lie within +-limits (values: one row per sample)."""
    for component in range(values.shape[1]):
        limit = limits[component]
        for i in range(values.shape[0]):
            v = values[i, component]
            if not (-limit <= v <= limit):
                return False
    return True


@inline
def judge_session(sess, sender, seq, sent_at, now_ns, fresh_ns, takeover_ns, keyed, rx):
    """Whether a datagram of session `sender` may speak for the sender (docs/security.md: sessions):
    ADOPTED if its session is, or now becomes, the receiver's (a new session resets the regulator
    rx); else why not, a STATUSES number."""
    s = sess.scalars[0]
    if s.adopted and sender == s.peer:
        return ADOPTED
    for i in range(min(s.retired_n, RETIRED_SESSIONS)):
        if sess.retired[i] == sender:
            return OLD_SESSION  # a straggler from a sender that has since restarted
    if sent_at < now_ns - fresh_ns or sent_at > now_ns + fresh_ns:
        return NOT_FRESH  # written so that no int64 can overflow
    if s.adopted and not keyed:
        if now_ns - s.last_accepted_ns < takeover_ns:
            return LIVE_SESSION
        # The current sender has gone silent: a new one must show itself in order.
        if sender != s.candidate:
            s.candidate, s.candidate_seq, s.candidate_count = sender, seq, 1
        elif seq > s.candidate_seq:
            s.candidate_seq = seq
            s.candidate_count += 1
        if s.candidate_count < TAKEOVER_DATAGRAMS:
            return PENDING
    if s.adopted:
        # A new sender process: its samples are a new stream.
        sess.retired[s.retired_n % RETIRED_SESSIONS] = s.peer
        s.retired_n += 1
        reset(rx)
        s.resyncs += 1
    s.adopted, s.peer, s.candidate = True, sender, -1
    return ADOPTED


FLOOR_LIMIT_NS = 60_000_000_000
"""Delays beyond +-60 s (a clock offset or a delay of minutes) do not count towards a floor."""


@inline
def accepted(sess, now_ns, delay_ns):
    """A datagram was stored: the sender is alive at now_ns, and its delay counts towards this
    second's floor."""
    s = sess.scalars[0]
    s.last_accepted_ns, s.last_delay_ns = now_ns, delay_ns
    if not -FLOOR_LIMIT_NS <= delay_ns <= FLOOR_LIMIT_NS:
        return  # a sender's timestamp telemu's clocks could not give: no floor, no offset moved by it
    second = now_ns // 1_000_000_000
    if second != s.second:
        if s.second >= 0:
            s.last_second, s.last_floor_ns = s.second, s.second_floor_ns
        s.second, s.second_floor_ns = second, delay_ns
    elif delay_ns < s.second_floor_ns:
        s.second_floor_ns = delay_ns


def floor_telemetry(session: Any) -> dict[str, Any]:
    """The last delay and the last complete second's floor, from a SESSION record (telemetry)."""
    out: dict[str, Any] = {"delay_ms": int(session["last_delay_ns"]) / 1e6}
    if session["last_second"] >= 0:
        out["floor_second"], out["floor_ms"] = int(session["last_second"]), int(session["last_floor_ns"]) / 1e6
    return out


@inline
def admit(sess, rx, values, limits, sender, seq, sent_at, now_ns, fresh_ns, takeover_ns, tick):
    """The Inbox's checks of an unkeyed datagram's samples, once the codec, the kind and the
    sequence id have passed (docs/security.md): plausibility, then the session; then the samples
    into the regulator rx, before receiver tick `tick`. Its status: OK, DUP, or why not."""
    if not plausible(values, limits):
        return IMPLAUSIBLE
    verdict = judge_session(sess, sender, seq, sent_at, now_ns, fresh_ns, takeover_ns, False, rx)
    if verdict != ADOPTED:
        return verdict
    duplicate = store(rx, values, seq, tick)
    accepted(sess, now_ns, now_ns - sent_at)
    return DUP if duplicate else OK


class Outbox:
    """The sender's side: samples of ticks k, k-1, ..., k-31, newest first."""

    def __init__(self, kind: Kind, session: int, key: bytes | None = None):
        self.kind = kind
        self.session = session
        self.key = key
        self._values: deque[float] = deque(maxlen=codec.MAX_SAMPLES * codec.SAMPLE_WIDTH[kind])
        self.sent = 0

    def datagram(self, seq: int, now_ns: int, sample: tuple[float, ...],
                 schedule: tuple[int, int, int] | None = None) -> bytes:
        """Push the sample of tick `seq` and encode the datagram to send (with a schedule block)."""
        values = self._values
        for v in reversed(sample):
            values.appendleft(v)
        self.sent += 1
        return codec.encode(self.kind, self.session, seq, now_ns, values, self.key, schedule)


class ScheduleHandler(Protocol):
    """What an adaptive core does with a datagram's schedule block (common/adaptive.py)."""

    def valid(self, block: tuple[int, int, int], tick: int) -> bool:
        """Whether the block's values are in range; nothing changes."""

    def take(self, block: tuple[int, int, int], tick: int) -> None:
        """Act on a block whose datagram was accepted."""

    def quiet_block(self) -> tuple[int, int, int]:
        """A valid block that announces nothing (a peer's first, before any switch)."""


class Inbox:
    """The receiver's side: decode, check, and store into the regulator."""

    def __init__(self, kind: Kind, regulator: DelayRegulator, inbound: Inbound,
                 limits: Sequence[float], key: bytes | None = None):
        self.kind = kind
        self.regulator = regulator
        self.key = key
        self.width = codec.SAMPLE_WIDTH[kind]
        self.limits = tuple(limits)
        """The largest plausible |value| of each of a sample's `width` components."""
        self._limits = np.array(self.limits, np.float64)
        self._fresh_ns = inbound.fresh_ns
        self._takeover_ns = inbound.takeover_ns
        self._window_size = inbound.cells
        self.session = session_state()
        self._window: ReplayWindow | None = None
        self.counts: Counter[str] = Counter()
        """Datagrams by status (and by codec rejection reason)."""
        self.schedule: ScheduleHandler | None = None
        """Adaptive mode: every datagram must carry a schedule block, and this takes it."""
        self._admit, self._plausible, self._judge_session, self._accepted = (
            FastCall(f) for f in (admit, plausible, judge_session, accepted))
        """Each datagram's calls, past numba's dispatch (common/jit.py)."""

    _session = RecordView("session.scalars")

    def receive(self, data: bytes, tick: int, now_ns: int) -> Arrival:
        """Handle one datagram arriving before receiver tick `tick`; never raises."""
        d = codec.decode(data, self.key)
        if isinstance(d, Rejection):
            return self._refuse(Arrival(tick, codec.peek_seq(data), -1, d.reason.value, 0))
        if d.kind != self.kind:
            return self._refuse(Arrival(tick, d.seq, d.session, Status.WRONG_KIND, 0))
        values = np.asarray(d.samples, np.float64).reshape(-1, self.width)
        if d.seq > MAX_SEQ or not self._schedule_valid(d.schedule, tick):
            return self._refuse(Arrival(tick, d.seq, d.session, Status.IMPLAUSIBLE, 0))
        if self.key is None:  # unkeyed: one compiled call, as the compiled engines make it
            code = self._admit(self.session, self.regulator.state, values, self._limits, d.session, d.seq,
                               d.send_time_ns, now_ns, self._fresh_ns, self._takeover_ns, tick)
            status = STATUSES[code]
            self.counts[status] += 1
            delivered = code in (OK, DUP)
            if delivered and d.schedule is not None and self.schedule is not None:  # _schedule_valid: both
                self.schedule.take(d.schedule, tick)
            return Arrival(tick, d.seq, d.session, status, now_ns - d.send_time_ns if delivered else 0)
        if not self._plausible(values, self._limits):
            return self._refuse(Arrival(tick, d.seq, d.session, Status.IMPLAUSIBLE, 0))
        if d.session != self.peer_session:
            verdict = self._judge_session(self.session, d.session, d.seq, d.send_time_ns, now_ns, self._fresh_ns,
                                          self._takeover_ns, self.key is not None, self.regulator.state)
            if verdict != ADOPTED:
                return self._refuse(Arrival(tick, d.seq, d.session, STATUSES[verdict], 0))
            self._window = ReplayWindow(self._window_size) if self.key is not None else None
        if self._window is not None:
            seen = self._window.check(d.seq)
            if seen != ReplayWindow.NEW:
                status = Status.DUPLICATE if seen == ReplayWindow.DUPLICATE else Status.TOO_OLD
                return self._refuse(Arrival(tick, d.seq, d.session, status, 0))
        duplicate = self.regulator.store(d.seq, values, tick)
        if d.schedule is not None and self.schedule is not None:  # _schedule_valid: both or neither
            self.schedule.take(d.schedule, tick)
        delay_ns = now_ns - d.send_time_ns
        self._accepted(self.session, now_ns, delay_ns)
        status = Status.DUPLICATE if duplicate else Status.OK
        self.counts[status] += 1
        return Arrival(tick, d.seq, d.session, status, delay_ns)

    @property
    def peer_session(self) -> int | None:
        """The sender's session, once one is adopted."""
        return int(self._session["peer"]) if self._session["adopted"] else None

    @property
    def resyncs(self) -> int:
        """How many times a new sender session replaced the old one."""
        return int(self._session["resyncs"])

    @property
    def last_delay_ns(self) -> int:
        return int(self._session["last_delay_ns"])

    def _refuse(self, arrival: Arrival) -> Arrival:
        self.counts[arrival.status] += 1
        return arrival

    def _schedule_valid(self, block: tuple[int, int, int] | None, tick: int) -> bool:
        """A block if and only if this receiver is adaptive, and then one in range."""
        if self.schedule is None:
            return block is None
        return block is not None and self.schedule.valid(block, tick)

    @property
    def delivered(self) -> int:
        return self.counts[Status.OK] + self.counts[Status.DUPLICATE]

    def rejected(self) -> dict[str, int]:
        """Datagrams refused, by reason."""
        return {s: n for s, n in sorted(self.counts.items()) if s not in DELIVERED}


def watchdog_ticks(ms: float, tick_ms: float) -> int:
    """A watchdog of `ms`, in ticks (at least one)."""
    return max(1, round(ms / tick_ms))


class EndpointCore:
    """The shared half of a master or slave core: a regulated stream in, a stream out, a state.

    A subclass's `tick(k, now_ns)` starts with `self._start(k)` and returns the
    datagram to send and its row.
    """

    name = "endpoint"

    def __init__(self, inbound_kind: Kind, inbound: Inbound, limits: Sequence[float],
                 transitions: dict, watchdog: int, session: int, key: bytes | None,
                 machine_fields: list = MACHINE_FIELDS):
        width = codec.SAMPLE_WIDTH[inbound_kind]
        self.regulator = DelayRegulator(inbound.delay_ticks, width, inbound.cells, inbound.mode, inbound.window_ticks)
        self.inbox = Inbox(inbound_kind, self.regulator, inbound, limits, key)
        outbound = Kind.FEEDBACK if inbound_kind == Kind.CONTROL else Kind.CONTROL
        self.outbox = Outbox(outbound, session, key)
        self.machine = StateMachine(transitions, watchdog_ticks=watchdog, fields=machine_fields)
        self.next_tick = 0
        self.last: Any = None
        """The last row, for telemetry."""

    @property
    def state(self) -> State:
        return self.machine.state

    @property
    def delay_ticks(self) -> int:
        """L now (the adaptive regulator moves it); a compiled loop says the same of its own."""
        return self.regulator.delay_ticks

    def receive(self, data: bytes, now_ns: int) -> Arrival:
        return self.inbox.receive(data, self.next_tick, now_ns)

    def peer_datagram(self, seq: int, now_ns: int) -> bytes:
        """A plausible datagram as this core's peer would send it at tick `seq` (its samples at
        rest): for warming up a core before a run (common/realtime_driver.py)."""
        inbox = self.inbox
        block = inbox.schedule.quiet_block() if inbox.schedule is not None else None
        count = min(seq + 1, codec.MAX_SAMPLES)
        return codec.encode(inbox.kind, 1, seq, now_ns, [0.0] * (count * inbox.width), inbox.key, block)

    def _start(self, k: int) -> None:
        """Tick k begins: ticks run in order."""
        if k != self.next_tick:
            raise ValueError(f"tick {k} out of order; expected {self.next_tick}")
        self.next_tick = k + 1

    def stats(self) -> dict[str, Any]:
        reg = self.regulator.stats
        inbox = self.inbox
        return {
            "session": self.outbox.session, "peer_session": inbox.peer_session,
            "sent": self.outbox.sent, "received": inbox.delivered,
            "duplicates": inbox.counts[Status.DUPLICATE], "rejected": inbox.rejected(),
            "resyncs": inbox.resyncs, "state_changes": self.machine.transitions,
            "regulator": {f: getattr(reg, f) for f in reg.__dataclass_fields__},
            **self._switch_stats(),
        }

    def _switch_stats(self) -> dict[str, Any]:
        """Adaptive mode: the switches this receiver took (docs/adaptive.md); nothing otherwise."""
        if self.regulator.playhead is None:
            return {}
        return switch_stats(self.regulator.state)

    def telemetry(self) -> dict[str, Any]:
        reg = self.regulator.stats
        inbox = self.inbox
        return {
            "state": self.state.value, "L_ticks": self.regulator.delay_ticks,
            "occupancy": reg.occupancy, "underruns": reg.underruns, "late": reg.late,
            "rescued": reg.rescued, "received": inbox.delivered,
            "duplicates": inbox.counts[Status.DUPLICATE],
            "rejected": sum(inbox.rejected().values()), **floor_telemetry(inbox.session.scalars[0]),
            "sent": self.outbox.sent,
        }
