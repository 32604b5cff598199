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

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from common.directions import DIRECTIONS
from common.endpoint import Arrival, Endpoint
from master.core import MasterCore, MasterRow
from master.references import Reference
from netem.link import Fate
from netem.pair import NetemPair
from slave.core import SlaveCore, SlaveRow
from telemu.config import Config
from telemu.summary import summarize


@dataclass
class VirtualRun:
    config: Config
    master: MasterCore
    slave: SlaveCore
    netem: NetemPair | None
    """None in a replay."""
    master_rows: list[MasterRow] = field(default_factory=list)
    slave_rows: list[SlaveRow] = field(default_factory=list)
    fates: dict[str, list[Fate]] = field(default_factory=dict)
    """By direction, in decision order."""
    arrivals: dict[str, list[Arrival]] = field(default_factory=dict)
    """By receiver: 'slave' (control datagrams) and 'master' (feedback)."""
    sessions: dict[str, int] = field(default_factory=dict)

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

    def summary(self) -> dict[str, Any]:
        stats = {"master": self.master.stats(), "slave": self.slave.stats()}
        links = self.netem.stats() if self.netem is not None else None
        return summarize(self.config, self.columns("master"), self.columns("slave"), stats, links,
                         len(self.slave_rows))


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
             reference: Reference | None = None) -> VirtualRun:
    """Run `config` for its duration (or `ticks`) in virtual time, through netem.

    `reference` replaces the config's reference (replay passes the recorded r).
    """
    sessions = sessions or sessions_for(config.run.seed)
    master, slave = _cores(config, sessions, reference)
    netem = NetemPair(config.netem_setup)
    run = VirtualRun(config, master, slave, netem, sessions=sessions,
                     arrivals={"slave": [], "master": []})
    receivers: dict[str, Endpoint] = {"slave": slave, "master": master}
    arrivals = run.arrivals
    master_rows, slave_rows = run.master_rows, run.slave_rows
    T_ns = config.T_ns
    for k in range(config.ticks if ticks is None else ticks):
        now = k * T_ns
        for receiver, datagram in netem.release_due(now):
            arrivals[receiver].append(receivers[receiver].receive(datagram, now))
        fb, row = slave.tick(k, now)
        slave_rows.append(row)
        netem.submit("slave", fb, now)
        ctl, row = master.tick(k, now)
        master_rows.append(row)
        netem.submit("master", ctl, now)
    run.fates = {d: netem.links[d].fates for d in DIRECTIONS}
    return run


class NotReplayable(Exception):
    """The recording cannot be re-run exactly; the message says why."""


@dataclass
class Deliveries:
    """What one receiver was handed, in order: the tick before which, and the sender's seq."""

    ticks: Sequence[int]
    seqs: Sequence[int]


def replay(config: Config, deliveries: dict[str, Deliveries], ticks: dict[str, int],
           sessions: dict[str, int], reference: Reference | None = None) -> VirtualRun:
    """Re-run a recording: `deliveries` by receiver ('slave', 'master'), `ticks` each side ran.

    Each side ticks as soon as every datagram it was handed before that tick has
    been sent by the other; at equal ticks the slave goes first, as in `simulate`.
    """
    master, slave = _cores(config, sessions, reference)
    run = VirtualRun(config, master, slave, None, sessions=sessions,
                     arrivals={"slave": [], "master": []})
    T_ns = config.T_ns
    sides = {"slave": (slave, run.slave_rows, "master"), "master": (master, run.master_rows, "slave")}
    """Each side's core, its rows, and the side it receives from."""
    at = {"slave": 0, "master": 0}
    """Each receiver's next entry in its deliveries."""
    sent: dict[str, dict[int, bytes]] = {"slave": {}, "master": {}}
    """Datagrams a side has sent that the other is still to be handed, by seq."""
    wanted = {name: Counter(d.seqs) for name, d in deliveries.items()}
    done = {"slave": 0, "master": 0}

    def ready(name: str) -> bool:
        """Whether `name` may run its next tick: all it is handed before it has been sent."""
        k, d, i = done[name], deliveries[name], at[name]
        other = sides[name][2]
        while i < len(d.ticks) and d.ticks[i] == k:
            if d.seqs[i] >= done[other]:
                return False
            i += 1
        return True

    while done["slave"] < ticks["slave"] or done["master"] < ticks["master"]:
        can = [n for n in ("slave", "master") if done[n] < ticks[n] and ready(n)]
        if not can:
            raise NotReplayable(f"the recorded deliveries are not causal at slave tick {done['slave']}, "
                                f"master tick {done['master']}")
        name = min(can, key=lambda n: (done[n], n != "slave"))
        core, rows, other = sides[name]
        k, d = done[name], deliveries[name]
        now = k * T_ns
        while at[name] < len(d.ticks) and d.ticks[at[name]] == k:
            seq = d.seqs[at[name]]
            at[name] += 1
            datagram = sent[other][seq]
            wanted[name][seq] -= 1
            if not wanted[name][seq]:
                del sent[other][seq], wanted[name][seq]
            run.arrivals[name].append(core.receive(datagram, now))
        datagram, row = core.tick(k, now)
        rows.append(row)
        if wanted[other].get(k):  # the other side will be handed this one: keep it until then
            sent[name][k] = datagram
        done[name] = k + 1
    return run
