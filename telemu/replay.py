"""`telemu sim --replay`: re-run a recorded run from its arrival logs, and say how close it came.

The arrival logs (docs/recording.md) record, per receiver, every datagram
handed to its core and the tick before which it was. Replay hands the same
datagrams in at the same ticks (telemu/virtual_driver.py). Only the columns
it needs are read, streamed, so long runs replay in bounded memory.

What cannot be replayed is said, never papered over with a difference: a
sender that restarted mid-run (its new session's rows are not in this
directory), or a replayed datagram whose fate differs from the recorded one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common import recording as rec
from common.endpoint import DELIVERED
from master.references import RecordedReference
from telemu.config import Config
from telemu.virtual_driver import Deliveries, NotReplayable, VirtualRun, replay

ARRIVAL_COLUMNS = ("tick", "seq", "session", "status")


@dataclass
class Replayed:
    run: VirtualRun
    gap_rad: float
    """The largest |theta_act| difference from the recording over the common ticks."""
    ticks: dict[str, int]
    """Ticks replayed per side: those recorded."""
    mismatches: list[str] = field(default_factory=list)
    """Arrivals whose replayed fate differs from the recorded one (the first few)."""
    mismatch_count: int = 0


def _sessions(run_dir: Path) -> dict[str, int]:
    try:
        meta = json.loads((run_dir / rec.META_JSON).read_text())
        sessions = meta["sessions"]
        return {n: int(sessions[n]) for n in ("master", "slave")}
    except (OSError, ValueError, KeyError, TypeError):
        raise NotReplayable(f"{run_dir / rec.META_JSON} has no master and slave sessions") from None


def replay_run(run_dir: Path, config: Config) -> Replayed:
    """Replay `run_dir` under `config` (its own config.toml)."""
    sessions = _sessions(run_dir)
    master = rec.read_columns(run_dir / rec.MASTER_CSV, ("r",))
    slave = rec.read_columns(run_dir / rec.SLAVE_CSV, ("theta_act",))
    ticks = {"master": len(master["r"]), "slave": len(slave["theta_act"])}
    recorded: dict[str, dict[str, np.ndarray]] = {}
    deliveries = {}
    for receiver, sender in (("slave", "master"), ("master", "slave")):
        log = rec.read_columns(run_dir / rec.ARRIVALS_CSV[receiver], ARRIVAL_COLUMNS)
        recorded[receiver] = log
        delivered = np.isin(log["status"], list(DELIVERED))
        foreign = set(log["session"][delivered].astype(np.int64).tolist()) - {sessions[sender]}
        if foreign:
            raise NotReplayable(
                f"the {sender} restarted during the run (its datagrams came from sessions "
                f"{sorted({sessions[sender], *foreign})}); the new {sender}'s rows are not in "
                f"this run directory, so the run cannot be replayed exactly")
        deliveries[receiver] = Deliveries(log["tick"][delivered].astype(np.int64).tolist(),
                                          log["seq"][delivered].astype(np.int64).tolist())
    result = replay(config, deliveries, ticks, sessions, RecordedReference(master["r"], config.T))
    mine = np.array([row.theta_act for row in result.slave_rows])
    n = min(len(mine), ticks["slave"])
    gap = float(np.max(np.abs(mine[:n] - slave["theta_act"][:n]))) if n else 0.0
    out = Replayed(result, gap, ticks)
    for receiver, log in recorded.items():
        statuses = log["status"][np.isin(log["status"], list(DELIVERED))]
        for arrival, status in zip(result.arrivals[receiver], statuses):
            if arrival.status != status:
                out.mismatch_count += 1
                if len(out.mismatches) < 5:
                    out.mismatches.append(f"{receiver} tick {arrival.tick}, seq {arrival.seq}: "
                                          f"recorded {status}, replayed {arrival.status}")
    return out
