"""The virtual-time driver (docs/design.md): the same cores and codec, one process, a virtual clock.

Master, slave and the netem pair are the objects the real-time processes
run, and this driver calls the same methods on them as the real-time driver
(common/realtime_driver.py). Here the clock is k * T and datagrams pass in
memory. Each tick k: netem releases what is due by t_k into the receivers,
then the slave ticks, then the master ticks, and what they send enters
netem at t_k. A datagram released at t is therefore stored before the
playout of the first tick at or after t, as in real time.

`replay` swaps netem for the deliveries recorded in a run: each receiver
gets each recorded datagram before the tick it was handed in at. Master and
slave tick as two streams, each waiting only until what it must receive has
been sent, so a run in which one side stalled and caught up replays exactly.
"""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from telemu.common.directions import DIRECTIONS
from telemu.common.endpoint import Arrival, Endpoint
from telemu.config import Config
from telemu.master.core import MasterCore, MasterRow
from telemu.master.references import Reference
from telemu.netem.link import Fate
from telemu.netem.pair import NetemPair
from telemu.slave.core import SlaveCore, SlaveRow
from telemu.summary import summarize

CHUNK_TICKS = 4096
"""Rows go to the sink this many ticks at a time: memory stays bounded however long the run."""


class Sink(Protocol):
    """Where a virtual run's records go: memory (`MemorySink`), or a run directory (telemu/rundir.py)."""

    def rows(self, name: str, rows: list) -> None:
        """More rows of "master" or "slave", in tick order."""

    def fates(self, direction: str, fates: list[Fate]) -> None:
        """More of one direction's packet fates, in decision order."""

    def arrivals(self, receiver: str, arrivals: list[Arrival]) -> None:
        """More of one receiver's arrivals, in order."""

    def columns(self, name: str) -> dict[str, np.ndarray]:
        """An endpoint's columns, at least those the metrics read (telemu/metrics.py)."""


class MemorySink:
    """Every record kept in memory, as lists of named records: for tests and sweeps."""

    def __init__(self) -> None:
        self.master_rows: list[MasterRow] = []
        self.slave_rows: list[SlaveRow] = []
        self.fate_rows: dict[str, list[Fate]] = {d: [] for d in DIRECTIONS}
        self.arrival_rows: dict[str, list[Arrival]] = {"slave": [], "master": []}

    def rows(self, name: str, rows: list) -> None:
        (self.master_rows if name == "master" else self.slave_rows).extend(rows)

    def fates(self, direction: str, fates: list[Fate]) -> None:
        self.fate_rows[direction].extend(fates)

    def arrivals(self, receiver: str, arrivals: list[Arrival]) -> None:
        self.arrival_rows[receiver].extend(arrivals)

    def columns(self, name: str) -> dict[str, np.ndarray]:
        """One endpoint's rows as named numpy columns (text columns as object arrays)."""
        rows = self.master_rows if name == "master" else self.slave_rows
        record = MasterRow if name == "master" else SlaveRow
        out = {}
        for i, f in enumerate(record._fields):
            values = [r[i] for r in rows]
            kind = object if values and isinstance(values[0], str) else float
            out[f] = np.array(values, dtype=kind)
        return out


class RecordsByName:
    """Every record of a run whose `sink` is a MemorySink, by name."""

    sink: Any

    @property
    def master_rows(self) -> list[MasterRow]:
        return self.sink.master_rows

    @property
    def slave_rows(self) -> list[SlaveRow]:
        return self.sink.slave_rows

    @property
    def fates(self) -> dict[str, list[Fate]]:
        return self.sink.fate_rows

    @property
    def arrivals(self) -> dict[str, list[Arrival]]:
        return self.sink.arrival_rows


@dataclass
class VirtualRun(RecordsByName):
    config: Config
    master: MasterCore
    slave: SlaveCore
    netem: NetemPair | None
    """None in a replay."""
    sink: Any
    sessions: dict[str, int] = field(default_factory=dict)
    ticks: int = 0
    """Slave ticks run."""
    mismatches: list[str] = field(default_factory=list)
    """Replay only: the first few arrivals whose fate differs from the recorded one."""
    mismatch_count: int = 0

    def columns(self, name: str) -> dict[str, np.ndarray]:
        return self.sink.columns(name)

    @property
    def seeds(self) -> dict[str, int]:
        """netem's generator seed per direction (none in a replay)."""
        return {d: link.seed for d, link in self.netem.links.items()} if self.netem is not None else {}

    def summary(self) -> dict[str, Any]:
        stats = {"master": self.master.stats(), "slave": self.slave.stats()}
        links = self.netem.stats() if self.netem is not None else None
        return summarize(self.config, self.columns("master"), self.columns("slave"), stats, links,
                         self.ticks)


def sessions_for(seed: int) -> dict[str, int]:
    """Session ids in virtual time: random-looking, but fixed by the seed."""
    a, b = np.random.SeedSequence([seed, 99]).generate_state(2)
    return {"master": int(a), "slave": int(b)}


def _cores(config: Config, sessions: dict[str, int], reference: Reference | None):
    master = MasterCore(config.master_setup, sessions["master"])
    if reference is not None:
        master.reference = reference
    return master, SlaveCore(config.slave_setup, sessions["slave"])


def simulate(config: Config, sessions: dict[str, int] | None = None, ticks: int | None = None,
             reference: Reference | None = None, sink: Any = None) -> VirtualRun:
    """Run `config` for its duration (or `ticks`) in virtual time, through netem.

    `reference` replaces the config's reference (replay passes the recorded r);
    records go to `sink` (a MemorySink when None).
    """
    sessions = sessions or sessions_for(config.run.seed)
    master, slave = _cores(config, sessions, reference)
    netem = NetemPair(config.netem_setup)
    run = VirtualRun(config, master, slave, netem, sink if sink is not None else MemorySink(), sessions)
    sink = run.sink
    receivers: dict[str, Endpoint] = {"slave": slave, "master": master}
    arrivals: dict[str, list[Arrival]] = {"slave": [], "master": []}
    master_rows: list[MasterRow] = []
    slave_rows: list[SlaveRow] = []

    def flush() -> None:
        sink.rows("master", master_rows)
        sink.rows("slave", slave_rows)
        master_rows.clear()
        slave_rows.clear()
        for receiver, got in arrivals.items():
            sink.arrivals(receiver, got)
            got.clear()
        for d, link in netem.links.items():
            sink.fates(d, link.fates)
            link.fates.clear()

    T_ns = config.T_ns
    n = config.ticks if ticks is None else ticks
    for k in range(n):
        now = k * T_ns
        for receiver, datagram in netem.release_due(now):
            arrivals[receiver].append(receivers[receiver].receive(datagram, now))
        fb, row = slave.tick(k, now)
        slave_rows.append(row)
        netem.submit("slave", fb, now)
        ctl, row = master.tick(k, now)
        master_rows.append(row)
        netem.submit("master", ctl, now)
        if k % CHUNK_TICKS == CHUNK_TICKS - 1:
            flush()
    flush()
    run.ticks = n
    return run


class NotReplayable(Exception):
    """The recording cannot be re-run exactly; the message says why."""


@dataclass
class Deliveries:
    """What one receiver was handed, in order: the tick before which, the sender's seq, and the
    status the receiver gave it then. Compact arrays: an hour's deliveries take 30 MB."""

    ticks: array
    """array('i') of receiver ticks."""
    seqs: array
    statuses: array
    """array('b') of indices into `names`."""
    names: tuple[str, ...]



def replay(config: Config, deliveries: dict[str, Deliveries], ticks: dict[str, int],
           sessions: dict[str, int], reference: Reference | None = None, sink: Any = None) -> VirtualRun:
    """Re-run a recording: `deliveries` by receiver ('slave', 'master'), `ticks` each side ran.

    Each side ticks as soon as every datagram it was handed before that tick has
    been sent by the other; at equal ticks the slave goes first, as in `simulate`.
    A replayed arrival whose status differs from the recorded one is counted.
    `deliveries` is emptied on the way out.
    """
    master, slave = _cores(config, sessions, reference)
    run = VirtualRun(config, master, slave, None, sink if sink is not None else MemorySink(), sessions)
    sink = run.sink
    T_ns = config.T_ns
    sides = {"slave": (slave, "master"), "master": (master, "slave")}
    """Each side's core, and the side it receives from."""
    at = {"slave": 0, "master": 0}
    """Each receiver's next entry in its deliveries."""
    last_use = {}
    """By receiver: for each sender seq, the index of its last delivery (-1: never delivered)."""
    for name, d in deliveries.items():
        uses = array("i", [-1]) * (ticks[sides[name][1]] + 1)
        for i, seq in enumerate(d.seqs):
            if 0 <= seq < len(uses):
                uses[seq] = i  # later entries win: the last use
        last_use[name] = uses
    sent: dict[str, dict[int, bytes]] = {"slave": {}, "master": {}}
    """Datagrams a side has sent that the other is still to be handed, by seq."""
    done = {"slave": 0, "master": 0}
    rows: dict[str, list] = {"slave": [], "master": []}
    arrivals: dict[str, list[Arrival]] = {"slave": [], "master": []}

    def ready(name: str) -> bool:
        """Whether `name` may run its next tick: all it is handed before it has been sent."""
        k, d, i = done[name], deliveries[name], at[name]
        other = sides[name][1]
        while i < len(d.ticks) and d.ticks[i] == k:
            if d.seqs[i] >= done[other]:
                return False
            i += 1
        return True

    def flush() -> None:
        for name in ("master", "slave"):
            sink.rows(name, rows[name])
            rows[name].clear()
            sink.arrivals(name, arrivals[name])
            arrivals[name].clear()

    while done["slave"] < ticks["slave"] or done["master"] < ticks["master"]:
        can = [n for n in ("slave", "master") if done[n] < ticks[n] and ready(n)]
        if not can:
            raise NotReplayable(f"the recorded deliveries are not causal at slave tick {done['slave']}, "
                                f"master tick {done['master']}")
        name = min(can, key=lambda n: (done[n], n != "slave"))
        core, other = sides[name]
        k, d = done[name], deliveries[name]
        now = k * T_ns
        while at[name] < len(d.ticks) and d.ticks[at[name]] == k:
            i = at[name]
            at[name] += 1
            seq = d.seqs[i]
            datagram = sent[other][seq]
            if last_use[name][seq] == i:
                del sent[other][seq]
            arrival = core.receive(datagram, now)
            arrivals[name].append(arrival)
            recorded = d.names[d.statuses[i]]
            if arrival.status != recorded:
                run.mismatch_count += 1
                if len(run.mismatches) < 5:
                    run.mismatches.append(f"{name} tick {k}, seq {seq}: recorded {recorded}, "
                                          f"replayed {arrival.status}")
        datagram, row = core.tick(k, now)
        rows[name].append(row)
        if last_use[other][k] >= 0:  # the other side will be handed this one: keep it until then
            sent[name][k] = datagram
        done[name] = k + 1
        if k % CHUNK_TICKS == CHUNK_TICKS - 1 and name == "master":
            flush()
    flush()
    deliveries.clear()  # the caller's: an hour's worth is tens of MB, not needed for the summary
    run.ticks = ticks["slave"]
    return run
