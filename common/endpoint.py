"""What master and slave cores share: sending the last 32 samples, and receiving into a regulator.

`Outbox` keeps the sender's newest samples and encodes one datagram per
tick. `Inbox` decodes what arrives, counts and drops anything bad by reason,
resynchronises the regulator on a new peer session, stores the rest, and
logs each arrival against the receiver's next tick (the replay record).
"""

from __future__ import annotations

from collections import Counter, deque
from typing import NamedTuple

from common import codec
from common.codec import Datagram, Kind, Rejection
from common.regulator import DelayRegulator, Playout
from common.states import State, StateMachine, Watchdog

ACCEPTED = "ok"
DUPLICATE = "dup"
WRONG_KIND = "wrong_kind"
OLD_SESSION = "old_session"


class Outbox:
    """The sender's side: samples of ticks k, k-1, ..., k-31, newest first."""

    def __init__(self, kind: Kind, session: int, key: bytes | None = None):
        self.kind = kind
        self.session = session
        self.key = key
        self.width = codec.SAMPLE_WIDTH[kind]
        self._values: deque[float] = deque(maxlen=codec.MAX_SAMPLES * self.width)
        self.sent = 0

    def datagram(self, seq: int, now_ns: int, sample: tuple[float, ...],
                 actual: tuple[float, float] | None = None) -> bytes:
        """Push the sample of tick `seq` and encode the datagram to send."""
        values = self._values
        for v in reversed(sample):
            values.appendleft(v)
        self.sent += 1
        return codec.encode(self.kind, self.session, seq, now_ns, values, actual, self.key)


class Arrival(NamedTuple):
    """One datagram handed to a core: the replay record (docs/recording.md).
    A NamedTuple: one is made for every datagram, and these are cheap."""

    tick: int
    """The receiver tick before whose playout the datagram was stored."""
    seq: int
    session: int
    status: str
    """ok, dup, wrong_kind, old_session, or a codec rejection reason."""
    delay_ns: int
    """Arrival time minus the sender's timestamp (one clock on one host)."""


class Inbox:
    """The receiver's side: decode, check, store into the regulator."""

    def __init__(self, kind: Kind, regulator: DelayRegulator, key: bytes | None = None):
        self.kind = kind
        self.regulator = regulator
        self.key = key
        self.width = codec.SAMPLE_WIDTH[kind]
        self.peer_session: int | None = None
        self.rejected: Counter[str] = Counter()
        """Dropped datagrams by reason."""
        self.resyncs = 0
        self._retired: deque[int] = deque(maxlen=16)
        self.last_actual: tuple[float, float] | None = None
        self.last_delay_ns = 0

    def receive(self, data: bytes, tick: int, now_ns: int) -> Arrival:
        """Handle one datagram arriving before receiver tick `tick`; never raises."""
        d = codec.decode(data, self.key)
        if isinstance(d, Rejection):
            self.rejected[d.reason.value] += 1
            return Arrival(tick, codec.peek_seq(data), -1, d.reason.value, 0)
        if d.kind != self.kind:
            self.rejected[WRONG_KIND] += 1
            return Arrival(tick, d.seq, d.session, WRONG_KIND, 0)
        return self.accept(d, tick, now_ns)

    def accept(self, d: Datagram, tick: int, now_ns: int) -> Arrival:
        if d.session != self.peer_session:
            if d.session in self._retired:
                # A straggler from a sender that has since restarted.
                self.rejected[OLD_SESSION] += 1
                return Arrival(tick, d.seq, d.session, OLD_SESSION, 0)
            if self.peer_session is not None:
                # A new sender process: its samples are a new stream (SPEC §7).
                self._retired.append(self.peer_session)
                self.regulator.reset()
                self.resyncs += 1
            self.peer_session = d.session
        reg = self.regulator
        before = reg.stats.duplicate_packets
        reg.store(d.seq, d.samples, self.width)
        if d.actual is not None:
            self.last_actual = d.actual
        self.last_delay_ns = now_ns - d.send_time_ns
        status = DUPLICATE if reg.stats.duplicate_packets != before else ACCEPTED
        return Arrival(tick, d.seq, d.session, status, self.last_delay_ns)


class EndpointCore:
    """What master and slave cores share: a regulated stream in, a stream out, a state machine.

    A subclass's `tick(k, now_ns)` starts with `self._play(k)` and returns the
    datagram to send and the CSV row.
    """

    def __init__(self, config, inbound: Kind, delay_ticks: int, initial, transitions,
                 watchdog_ms: float, session: int, key: bytes | None):
        self.regulator = DelayRegulator(delay_ticks, initial, config.regulator.cells,
                                        config.regulator.mode)
        self.inbox = Inbox(inbound, self.regulator, key)
        outbound = Kind.FEEDBACK if inbound == Kind.CONTROL else Kind.CONTROL
        self.outbox = Outbox(outbound, session, key)
        self.machine = StateMachine(transitions)
        self.watchdog = Watchdog(max(1, round(watchdog_ms / config.run.tick_ms)))
        self.next_tick = 0
        self.last: tuple = ()
        """The last row, for telemetry."""

    @property
    def state(self) -> State:
        return self.machine.state

    def receive(self, data: bytes, now_ns: int) -> Arrival:
        """A datagram arrived at now_ns (ns since the epoch), before tick `next_tick`."""
        return self.inbox.receive(data, self.next_tick, now_ns)

    def _play(self, k: int) -> tuple[Playout, State]:
        """Start tick k: play the regulator and let the watchdog judge the result."""
        if k != self.next_tick:
            raise ValueError(f"tick {k} out of order; expected {self.next_tick}")
        self.next_tick = k + 1
        played = self.regulator.play(k)
        return played, self.machine.fire(self.watchdog.observe(not played.underrun))
