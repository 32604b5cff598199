"""`telemu sim`: run the virtual-time engine and write a run directory."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from common import recording as rec
from common.config import Config
from master.core import COLUMNS as MASTER_COLUMNS
from master.operator import RecordedReference
from slave.core import COLUMNS as SLAVE_COLUMNS
from telemu.engine import DIRECTIONS, SimResult, simulate
from telemu.metrics import direction_counts, trajectory_metrics


def columns(rows: list[tuple], names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Per-tick rows as named numpy columns (text columns stay text)."""
    out = {}
    for i, name in enumerate(names):
        values = [r[i] for r in rows]
        out[name] = np.array(values, dtype=str if isinstance(values[0], str) else float)
    return out


def summarize(result: SimResult) -> dict[str, Any]:
    config = result.config
    summary = trajectory_metrics(config, columns(result.master_rows, MASTER_COLUMNS),
                                 columns(result.slave_rows, SLAVE_COLUMNS))
    links = result.links or {}
    receivers = {"master_to_slave": result.slave, "slave_to_master": result.master}
    senders = {"master_to_slave": result.master, "slave_to_master": result.slave}
    summary["directions"] = {
        d: direction_counts(senders[d].outbox.sent,
                            links[d].stats if d in links else None,
                            receivers[d].regulator.stats, receivers[d].inbox.rejected)
        for d in DIRECTIONS
    }
    summary["configuration"] = config.master.configuration
    summary["ticks"] = len(result.slave_rows)
    summary["duration_s"] = len(result.slave_rows) * config.T
    summary["settle_s"] = config.run.settle_s
    return summary


def write_run(result: SimResult, run_dir: Path, mode: str = "sim") -> dict[str, Any]:
    """Write the whole run directory of a finished simulation; returns the summary."""
    config = result.config
    run_dir.mkdir(parents=True, exist_ok=True)
    rec.write_config(run_dir, config)
    seeds = {d: result.links[d].seed for d in DIRECTIONS} if result.links else {}
    rec.write_json(run_dir / rec.META_JSON,
                   rec.meta(config, mode, seeds, result.sessions, {"kind": "virtual", "t0_ns": 0}))
    for name, cols, rows in ((rec.MASTER_CSV, MASTER_COLUMNS, result.master_rows),
                             (rec.SLAVE_CSV, SLAVE_COLUMNS, result.slave_rows)):
        log = rec.CsvLog(run_dir / name, cols)
        log.write_many(rows)
        log.close()
    log = rec.CsvLog(run_dir / rec.NETEM_CSV, rec.NETEM_COLUMNS)
    for d, fates in result.fates.items():
        log.write_many((d,) + f for f in fates)
    log.close()
    for receiver, arrivals in result.arrivals.items():
        log = rec.CsvLog(run_dir / rec.ARRIVALS_CSV[receiver], rec.ARRIVAL_COLUMNS)
        log.write_many(rec.arrival_row(a) for a in arrivals)
        log.close()
    summary = summarize(result)
    rec.write_json(run_dir / rec.SUMMARY_JSON, summary)
    return summary


def recorded_deliveries(run_dir: Path) -> dict[str, list[tuple[int, int]]]:
    """The (tick, seq) of every datagram each receiver stored in a recorded run."""
    out: dict[str, list[tuple[int, int]]] = {}
    for receiver, name in rec.ARRIVALS_CSV.items():
        cols = rec.read_csv_columns(run_dir / name)
        out[receiver] = [(int(tick), int(seq)) for tick, seq, status in
                         zip(cols["tick"], cols["seq"], cols["status"]) if status in ("ok", "dup")]
    return out


def replay(run_dir: Path, config: Config) -> tuple[SimResult, float]:
    """Re-run a recorded run from its delivery ticks; returns it and the largest
    |theta_act| difference from the recording (rad) over the common ticks."""
    recorded = rec.read_csv_columns(run_dir / rec.SLAVE_CSV)
    reference = RecordedReference(rec.read_csv_columns(run_dir / rec.MASTER_CSV)["r"], config.T)
    n = len(recorded["k"])
    result = simulate(config, replay=recorded_deliveries(run_dir), ticks=n, reference=reference)
    mine = np.array([r[5] for r in result.slave_rows])
    m = min(n, len(mine))
    gap = float(np.max(np.abs(mine[:m] - recorded["theta_act"][:m]))) if m else 0.0
    return result, gap


def timed(fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start
