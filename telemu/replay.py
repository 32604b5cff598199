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

from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from telemu.common import recording as rec
from telemu.common.endpoint import DELIVERED
from telemu.config import Config
from telemu.master.references import RecordedReference
from telemu.virtual_driver import Deliveries, NotReplayable, VirtualRun, replay

ARRIVAL_COLUMNS = ("tick", "seq", "session", "status")


@dataclass
class Replayed:
    run: VirtualRun
    gap_rad: float
    """The largest |theta_act| difference from the recording over the common ticks."""
    ticks: dict[str, int]
    """Ticks replayed per side: those recorded."""

    @property
    def mismatch_count(self) -> int:
        """Arrivals whose replayed fate differs from the recorded one."""
        return self.run.mismatch_count

    @property
    def mismatches(self) -> list[str]:
        return self.run.mismatches


def _recorded_sessions(run_dir: Path) -> dict[str, int | None]:
    """The master's and slave's sessions as meta.json has them (None where a process left no stats)."""
    try:
        sessions = rec.read_json(run_dir / rec.META_JSON)["sessions"]
        return {n: int(sessions[n]) if isinstance(sessions.get(n), int) else None
                for n in ("master", "slave")}
    except (rec.BadRunFile, KeyError, TypeError, AttributeError):
        return {"master": None, "slave": None}


def read_deliveries(path: Path) -> tuple[Deliveries, set[int]]:
    """The arrivals that reached the regulator, streamed from one arrival log straight into
    compact arrays (an hour's take 60 MB), and the sender sessions they came from."""
    ticks, seqs, codes = array("i"), array("i"), array("b")  # a day of 0.25 ms ticks fits in 32 bits
    names = sorted(DELIVERED)
    code_of = {name: i for i, name in enumerate(names)}
    sessions: set[int] = set()
    if path.suffix == rec.FILE_FORMATS["parquet"]:
        return _read_parquet_deliveries(path, names)
    with rec.csv_rows(path) as (header, rows):
        try:
            at = [header.index(c) for c in ARRIVAL_COLUMNS]
        except ValueError:
            raise rec.BadRunFile(f"{path} has not the columns {', '.join(ARRIVAL_COLUMNS)}") from None
        for line, row in rows:
            if len(row) != len(header):
                continue  # a torn last row (checked whole by read_columns elsewhere)
            code = code_of.get(row[at[3]])
            if code is None:
                continue
            try:
                ticks.append(int(row[at[0]]))
                seqs.append(int(row[at[1]]))
                sessions.add(int(row[at[2]]))
            except ValueError:
                raise rec.BadRunFile(f"{path}, line {line}: not a number where one belongs") from None
            except OverflowError:  # beyond the 32 bits of a day's ticks
                raise rec.BadRunFile(f"{path}, line {line}: a tick or seq out of range") from None
            codes.append(code)
    return Deliveries(ticks, seqs, codes, tuple(names)), sessions


def _read_parquet_deliveries(path: Path, names: list[str]) -> tuple[Deliveries, set[int]]:
    from telemu.common.parquet_log import row_groups

    ticks, seqs, codes = array("i"), array("i"), array("b")
    sessions: set[int] = set()
    for group in row_groups(path, ARRIVAL_COLUMNS, rec.BadRunFile):
        status = group[ARRIVAL_COLUMNS[3]]
        delivered = np.isin(status, names)
        ticks.extend(group["tick"][delivered].tolist())
        seqs.extend(group["seq"][delivered].tolist())
        sessions.update(np.unique(group["session"][delivered]).tolist())
        codes.extend(np.searchsorted(np.array(names, dtype=object), status[delivered]).tolist())
    return Deliveries(ticks, seqs, codes, tuple(names)), sessions


def load_deliveries(run_dir: Path) -> tuple[dict[str, Deliveries], dict[str, int]]:
    """Per receiver, the datagrams that reached its regulator, from the arrival logs; and each
    sender's session (from meta.json, else from what the other side accepted)."""
    recorded = _recorded_sessions(run_dir)
    sessions: dict[str, int] = {}
    out = {}
    for receiver, sender in (("slave", "master"), ("master", "slave")):
        out[receiver], seen = read_deliveries(rec.run_file(run_dir, rec.ARRIVALS[receiver]))
        session = recorded[sender]
        if session is None:
            session = min(seen) if seen else 0
        sessions[sender] = session
        foreign = seen - {session}
        if foreign:
            raise NotReplayable(
                f"the {sender} restarted during the run (its datagrams came from sessions "
                f"{sorted({session, *foreign})}); the new {sender}'s rows are not in "
                f"this run directory, so the run cannot be replayed exactly")
    return out, sessions


def replay_run(run_dir: Path, config: Config, out: Path | None = None) -> Replayed:
    """Replay `run_dir` under `config` (its own config.toml), into run directory `out` if given."""
    from telemu.rundir import simulate_into

    deliveries, sessions = load_deliveries(run_dir)
    master = rec.read_columns(rec.run_file(run_dir, rec.MASTER), ("r",))
    ticks = {"master": len(master["r"]), "slave": len(rec.read_columns(rec.run_file(run_dir, rec.SLAVE), ("k",))["k"])}
    reference = RecordedReference(master["r"], config.T)
    del master
    if out is None:
        result = replay(config, deliveries, ticks, sessions, reference)
    else:
        result, _ = simulate_into(out, config, mode="replay", run=replay, deliveries=deliveries, ticks=ticks,
                                  sessions=sessions, reference=reference)
    mine = result.columns("slave")["theta_act"]
    recorded = rec.read_columns(rec.run_file(run_dir, rec.SLAVE), ("theta_act",))["theta_act"]
    n = min(len(mine), len(recorded))
    gap = float(np.max(np.abs(mine[:n] - recorded[:n]))) if n else 0.0
    return Replayed(result, gap, ticks)
