"""The virtual-time engine (SPEC §10): the same cores and codec, one process, a virtual clock.

Master, slave and the two netem directions are the objects the real-time
processes run. Here the clock is k * T and datagrams pass in memory. Each
tick k: netem releases what is due by t_k into the receivers, then the
slave ticks, then the master ticks, and what they send enters netem at t_k.
A datagram released at t is therefore stored before the playout of the
first tick at or after t, as in real time.

`replay` swaps netem for the per-packet delivery ticks recorded in a
real-time run, so the cores see exactly what they saw then.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from common.config import Config
from common.endpoint import Arrival
from master.core import MasterCore
from master.operator import Reference
from netem.core import Fate, Link
from slave.core import SlaveCore

DIRECTIONS = ("master_to_slave", "slave_to_master")


@dataclass
class SimResult:
    config: Config
    master_rows: list[tuple]
    slave_rows: list[tuple]
    master: MasterCore
    slave: SlaveCore
    links: dict[str, Link] | None
    """None in a replay."""
    fates: dict[str, list[Fate]] = field(default_factory=dict)
    arrivals: dict[str, list[Arrival]] = field(default_factory=dict)
    """By receiver: 'slave' (control datagrams) and 'master' (feedback)."""
    sessions: dict[str, int] = field(default_factory=dict)


def sessions_for(seed: int) -> dict[str, int]:
    """Session ids in virtual time: random-looking, but fixed by the seed."""
    a, b = np.random.SeedSequence([seed, 99]).generate_state(2)
    return {"master": int(a), "slave": int(b)}


def simulate(config: Config, replay: dict[str, list[tuple[int, int]]] | None = None,
             sessions: dict[str, int] | None = None, ticks: int | None = None,
             reference: Reference | None = None) -> SimResult:
    """Run `config` for its duration in virtual time.

    `replay` maps a receiver ('slave', 'master') to its recorded (tick, seq)
    deliveries; when given, netem is not used and each recorded packet is
    delivered before that tick's playout. `ticks` overrides the duration and
    `reference` the config's reference (replay passes the recorded r).
    """
    sessions = sessions or sessions_for(config.run.seed)
    master = MasterCore(config, sessions["master"])
    if reference is not None:
        master.reference = reference
    slave = SlaveCore(config, sessions["slave"])
    T_ns = config.T_ns
    n_ticks = config.ticks if ticks is None else ticks
    master_rows: list[tuple] = []
    slave_rows: list[tuple] = []
    arrivals: dict[str, list[Arrival]] = {"slave": [], "master": []}
    to_slave, to_master = arrivals["slave"], arrivals["master"]

    if replay is None:
        links = {d: Link(getattr(config.netem, d), config.link_seed(d)) for d in DIRECTIONS}
        m2s, s2m = links["master_to_slave"], links["slave_to_master"]
        for k in range(n_ticks):
            now = k * T_ns
            for d in m2s.release_due(now):
                to_slave.append(slave.receive(d, now))
            for d in s2m.release_due(now):
                to_master.append(master.receive(d, now))
            fb, row = slave.tick(k, now)
            slave_rows.append(row)
            s2m.submit(fb, now)
            ctl, row = master.tick(k, now)
            master_rows.append(row)
            m2s.submit(ctl, now)
        fates = {d: link.fates for d, link in links.items()}
        return SimResult(config, master_rows, slave_rows, master, slave, links, fates,
                         arrivals, sessions)

    # Replay: keep every datagram sent, deliver the recorded ones at their recorded ticks.
    due: dict[str, dict[int, list[int]]] = {}
    for receiver, deliveries in replay.items():
        by_tick: dict[int, list[int]] = defaultdict(list)
        for tick, seq in deliveries:
            by_tick[tick].append(seq)
        due[receiver] = by_tick
    sent_control: dict[int, bytes] = {}
    sent_feedback: dict[int, bytes] = {}
    for k in range(n_ticks):
        now = k * T_ns
        for seq in due["slave"].get(k, ()):
            if seq in sent_control:
                to_slave.append(slave.receive(sent_control[seq], now))
        for seq in due["master"].get(k, ()):
            if seq in sent_feedback:
                to_master.append(master.receive(sent_feedback[seq], now))
        fb, row = slave.tick(k, now)
        slave_rows.append(row)
        sent_feedback[k] = fb
        ctl, row = master.tick(k, now)
        master_rows.append(row)
        sent_control[k] = ctl
    return SimResult(config, master_rows, slave_rows, master, slave, None, {}, arrivals, sessions)
