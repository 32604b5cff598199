"""One impaired direction of netem, sans-I/O (docs/netem.md): the `Link` the Python engines drive.

The packet's path is written once, compiled, in netem/link_path.py; a
`Link` owns one direction's `LinkRecord`, calls that path from Python, and
keeps what only Python holds: each queued copy's datagram, and the fates as
records. With `semantics = "tc"` the path is tc-netem's (netem/tc_link.py),
which queues and releases through the same record. The caller passes the
clock in and sends whatever `release_due` returns; nothing here reads a
clock. The pair of directions and their routing is `netem.pair.NetemPair`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from telemu.common.codec import peek_seq
from telemu.common.jit import FastCall, HeldGenerator, RecordView
from telemu.netem.config import LinkConfig
from telemu.netem.link_path import (
    COPY_BIT,
    MAX_IN_FLIGHT,
    OUTCOMES,
    RELEASED,
    LinkRecord,
    Outcome,
    corrupt_bit_held,
    draw_delay_s_held,
    draw_lost_held,
    enqueue,
    grown,
    link_params,
    link_record,
    py_round,
    release_due,
    release_one,
    submit_held,
)
from telemu.netem.models import IN_PYTHON
from telemu.netem.tc_link import TcPath

DRAIN_AT = 1024
"""The fates a Link's record holds before it turns them into records, at the latest: the
record holds as many more as a release can decide."""

__all__ = ["MAX_IN_FLIGHT", "OUTCOMES", "RELEASED", "Fate", "Link", "LinkStats", "Outcome", "link_stats"]

U64 = 1 << 64
_OUTCOME = tuple(Outcome)


@dataclass
class LinkStats:
    received: int = 0
    delivered: int = 0
    """Packets released, copies included."""
    lost: int = 0
    duplicated: int = 0
    corrupted: int = 0
    dropped: int = 0
    """Tail drops at the rate-limited bottleneck."""
    reordered: int = 0
    """Packets released after a packet that arrived later."""
    queued: int = 0
    last_delay_ms: float = 0.0
    min_delay_ms: float = 0.0
    """Over delivered packets; 0 until the first delivery."""
    max_delay_ms: float = 0.0
    sum_delay_ms: float = 0.0

    @property
    def mean_delay_ms(self) -> float:
        return self.sum_delay_ms / self.delivered if self.delivered else 0.0

    def as_dict(self) -> dict[str, float]:
        """Every count, and the mean delay, for JSON and telemetry."""
        return {**dataclasses.asdict(self), "mean_delay_ms": self.mean_delay_ms}


STATS_FIELDS = tuple(f.name for f in dataclasses.fields(LinkStats))


def link_stats(record: LinkRecord) -> LinkStats:
    """A direction's counts now, from its record."""
    s = record.scalars[0]
    return LinkStats(*(s[name].item() for name in STATS_FIELDS))


class Fate(NamedTuple):
    """One packet's fate; the columns of netem.csv (docs/recording.md)."""

    direction: str
    index: int  # type: ignore[assignment]  # netem.csv's column is "index"; tuple.index goes unused
    """netem's own count of packets in this direction, from 0."""
    seq: int
    """The packet's sequence id, read from its header (-1 if too short)."""
    arrival_ns: int
    scheduled_ns: int
    """arrival + drawn delay; -1 if it was not scheduled."""
    released_ns: int
    """When it was sent on; -1 if it was not released."""
    outcome: str


def fate_of(direction: str, n: int, seq: int, arrival: int, scheduled: int, released: int, outcome: int,
            short: int) -> Fate:
    """The Fate of a record's fate row (netem/link_path.py's FATE_COLUMNS): its sequence id as
    the header's u64, its outcome named."""
    return Fate(direction, n, -1 if short else seq % U64, arrival, scheduled, released, _OUTCOME[outcome])


def fates_of(direction: str, rows: np.ndarray) -> list[Fate]:
    return [fate_of(direction, *row) for row in rows.tolist()]


def as_int64(seq: int) -> tuple[int, int]:
    """A header's sequence id (peek_seq: a u64, or -1 for a datagram too short) as the path keeps
    it: (its int64 bits, short)."""
    if seq < 0:
        return -1, 1
    return (seq - U64 if seq >= 1 << 63 else seq), 0


def _python_process(model):
    """The process of a model that draws in Python (tc-netem's), or None."""
    return model.start() if model.code == IN_PYTHON else None


class Link:
    """One direction: its config, seed and generator, its record, and the queued datagrams."""

    def __init__(self, direction: str, config: LinkConfig, seed: int):
        self.direction = direction
        self.config = config
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.record = link_record(config, MAX_IN_FLIGHT, MAX_IN_FLIGHT + 2 + DRAIN_AT)
        self._data: list[bytes | None] = [None] * MAX_IN_FLIGHT
        """The datagram each slot's copy carries."""
        self._fates: list[Fate] = []
        self._loss = _python_process(config.loss)
        self._delay = _python_process(config.delay)
        """tc-netem's models, which draw in Python (netem/tc_models.py); None for telemu's own."""
        self._tc = TcPath(self) if config.semantics == "tc" else None
        """The tc-netem packet path (netem/tc_link.py), when the config asks for its semantics."""
        self._held = HeldGenerator(self.rng)
        """The generator as the compiled packet path takes it from Python (common/jit.py)."""
        self._make_calls()

    def _make_calls(self) -> None:
        """The packet path's calls, past numba's dispatcher, which typed the generator and the
        record on every packet (docs/performance-log.md); tc's path's likewise. Made again when
        the record's params are replaced: a FastCall serves arguments of the types it first saw."""
        self._submit, self._release_due = FastCall(submit_held), FastCall(release_due)
        self._enqueue, self._release_one, self._lost, self._delay_s, self._corrupt_bit = (
            FastCall(f) for f in (enqueue, release_one, draw_lost_held, draw_delay_s_held, corrupt_bit_held))

    _scalars = RecordView("record.scalars")

    @property
    def stats(self) -> LinkStats:
        return link_stats(self.record)

    @property
    def fates(self) -> list[Fate]:
        """Every packet's fate, in decision order; the owner drains it (the list is the link's)."""
        self._drain()
        return self._fates

    @property
    def queued(self) -> int:
        return int(self._scalars["queued"])

    @property
    def last_scheduled(self) -> int:
        return int(self._scalars["last_scheduled"])

    def count(self, name: str) -> None:
        """One more of the count `name` (a LinkStats field): for tc's path."""
        self._scalars[name] += 1

    def submit(self, datagram: bytes, now_ns: int) -> None:
        """A packet arrives at netem at now_ns."""
        seq, short = as_int64(peek_seq(datagram))
        s = self.record.scalars[0]
        if self._tc is not None:
            n = int(s["count"])
            s["count"] += 1
            s["received"] += 1
            self._tc.submit(self, datagram, now_ns, n, seq, short)
            return
        first, second = self._submit(self._held, self.record, seq, short, len(datagram), now_ns, MAX_IN_FLIGHT)
        if first >= 0:
            self._data[first] = datagram
        if second >= 0:
            self._data[second] = datagram
        if s["fates"] >= DRAIN_AT:
            self._drain()

    def enqueue(self, release: int, n: int, seq: int, short: int, now_ns: int, data: bytes, outcome: int,
                bit: int) -> None:
        """tc's path: queue `data` for release at `release` (with `bit` flipped then, unless -1)."""
        self._data[self._enqueue(self.record, release, n, seq, short, now_ns, outcome, bit)] = data

    def fate(self, n: int, seq: int, short: int, now_ns: int, outcome: Outcome) -> None:
        """tc's path: a packet not queued (after the fates the record holds: in decision order)."""
        self.fates.append(Fate(self.direction, n, -1 if short else seq % U64, now_ns, -1, -1, outcome))

    def lost(self) -> bool:
        """tc's path: the loss model's decision for one copy."""
        if self._loss is not None:
            return self._loss.lost(self.rng)
        return bool(self._lost(self._held, self.record))

    def delay_ns(self) -> int:
        """tc's path: one delay drawn from the model alone, ns (tc's models draw in whole ns)."""
        if self._delay is not None:
            return self._delay.sample_ns(self.rng)
        return py_round(self._delay_s(self._held, self.record) * 1e9)

    def corrupt_bit(self, size: int) -> int:
        """tc's path: the bit a corrupted copy of `size` bytes has flipped."""
        return int(self._corrupt_bit(self._held, size))

    def next_release_ns(self) -> int | None:
        if not self._scalars["queued"]:
            return None
        head = int(self.record.heap[0, 0])
        slots = self._tc.slots if self._tc is not None else None
        if slots is not None and slots.next_ns is not None:
            return max(head, slots.next_ns)
        return head

    def min_delay_ns(self) -> int:
        """No packet submitted now is released sooner after its arrival than this: the delay
        model's floor (a correlated delay mixes draws, each above it; the bottleneck only adds)."""
        if self._tc is not None and self._tc.reorder:
            return 0  # tc's reordering sends a packet at once
        return int(self.config.delay.floor_ms() * 1e6)

    def release_due(self, now_ns: int) -> list[bytes]:
        """Every packet due by now_ns, in release order."""
        if self._tc is not None and self._tc.slots is not None:
            return self._release_slotted(now_ns, self._tc.slots)
        out = [self._send(slot) for slot in self.record.due[:self._release_due(self.record, now_ns)].tolist()]
        if self.record.scalars[0]["fates"] >= DRAIN_AT:
            self._drain()
        return out

    def _release_slotted(self, now_ns: int, slots) -> list[bytes]:
        """tc's slots: a due packet waits for an open one."""
        out = []
        heap = self.record.heap
        while self._scalars["queued"] and heap[0, 0] <= now_ns:
            release = slots.gate(int(heap[0, 0]), self.rng)
            if release > now_ns:
                break
            data = self._send(int(self._release_one(self.record, now_ns, release)))
            slots.sent(len(data), now_ns, self.rng)
            out.append(data)
        self._drain()
        return out

    def _send(self, slot: int) -> bytes:
        data = self._data[slot]
        self._data[slot] = None
        assert data is not None
        bit = int(self.record.copies[slot, COPY_BIT])
        if bit >= 0:
            flipped = bytearray(data)
            flipped[bit // 8] ^= 1 << (bit % 8)
            data = bytes(flipped)
        return data

    def _drain(self, since: int = 0) -> None:
        """The record's fates from `since` on, onto the link's list."""
        s = self._scalars
        if s["fates"] > since:
            self._fates.extend(fates_of(self.direction, self.record.fates[since:s["fates"]]))
        s["fates"] = 0

    def abandon_queued(self) -> None:
        """Record every packet still queued as undelivered, and forget it (netem is stopping)."""
        record, s = self.record, self._scalars
        queued = record.heap[:s["queued"]]
        for release, _, slot in sorted(map(tuple, queued.tolist())):
            n, seq, arrival, _, _, short = record.copies[slot].tolist()
            self.fates.append(Fate(self.direction, n, -1 if short else seq % U64, arrival, release, -1,
                                   Outcome.UNDELIVERED))
            record.free[s["free"]] = slot
            s["free"] += 1
            self._data[slot] = None
        s["queued"] = 0

    def lend(self, capacity: int, fate_capacity: int) -> LinkRecord:
        """This link's record, remade to hold `capacity` copies and `fate_capacity` fates, for
        netem's compiled loop, before the first packet (netem/compiled_loop.py): the loop runs
        it with this link's generator, and the link's counts are the loop's as it goes."""
        self.record = link_record(self.config, capacity, fate_capacity)
        return self.record

    def take_over(self, datagram_of, taken: int) -> None:
        """Carry on from where netem's compiled loop left the lent record: each queued slot's
        datagram is `datagram_of(slot)`; the record's fates from `taken` on are this link's not
        yet taken. The record grows back to MAX_IN_FLIGHT copies."""
        queued = self.record.heap[:self._scalars["queued"], 2].tolist()
        for slot in queued:
            self._data[slot] = datagram_of(slot)
        if len(self.record.copies) < MAX_IN_FLIGHT:
            self.record = grown(self.record, MAX_IN_FLIGHT, MAX_IN_FLIGHT + 2 + DRAIN_AT)
            self._drain(taken)

    def reconfigure(self, config: LinkConfig) -> None:
        """Apply a new, already validated config to packets arriving from now on.

        Packets already queued keep their scheduled times; the generator and
        its seed carry on. A model whose config did not change keeps its
        state (a trace's position, Gilbert-Elliott's state).
        """
        s = self._scalars
        if config.loss != self.config.loss:
            s["bad"] = False
            self._loss = _python_process(config.loss)
        if config.delay != self.config.delay:
            s["trace_at"], s["has_last"] = 0, False
            self._delay = _python_process(config.delay)
        changed = config != self.config
        self.config = config
        self.record = self.record._replace(params=link_params(config))
        self._make_calls()
        if config.semantics != "tc":
            self._tc = None
        elif changed or self._tc is None:  # its probabilities, sources, rate and slots, anew
            self._tc = TcPath(self)

