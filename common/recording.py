"""The run directory (SPEC §9, docs/recording.md): config, meta, per-tick CSVs, fates, summary.

Files are written incrementally: `CsvLog.write` buffers rows and flushes
at least every `flush_s` seconds of the caller's clock, so a run killed
by a signal leaves complete files up to the last flush, and `close`
completes them.
"""

from __future__ import annotations

import csv
import json
import platform
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from common.config import Config, as_table, to_toml

MASTER_CSV = "master.csv"
SLAVE_CSV = "slave.csv"
NETEM_CSV = "netem.csv"
ARRIVALS_CSV = {"master": "master_arrivals.csv", "slave": "slave_arrivals.csv"}
"""Per receiver: every datagram handed to its core (the replay record)."""
CONFIG_TOML = "config.toml"
META_JSON = "meta.json"
SUMMARY_JSON = "summary.json"

NETEM_COLUMNS = ("direction", "index", "seq", "arrival_ns", "scheduled_ns", "released_ns", "outcome")
ARRIVAL_COLUMNS = ("tick", "seq", "session", "status", "delay_ns")


class CsvLog:
    """One CSV file with a header, written row by row and flushed on a schedule."""

    def __init__(self, path: Path, columns: Sequence[str], flush_s: float = 0.5):
        self.path = path
        self._file = open(path, "w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(columns)
        self._file.flush()
        self.rows = 0
        self._flush_s = flush_s
        self._next_flush = flush_s

    def write(self, row: Sequence[Any]) -> None:
        self._writer.writerow(row)
        self.rows += 1

    def maybe_flush(self, now_s: float) -> None:
        """Flush if `flush_s` of the caller's clock has passed since the last flush."""
        if now_s >= self._next_flush:
            self._file.flush()
            self._next_flush = now_s + self._flush_s

    def write_many(self, rows: Iterable[Sequence[Any]]) -> None:
        rows = list(rows)
        self._writer.writerows(rows)
        self.rows += len(rows)

    def close(self) -> None:
        if not self._file.closed:
            self._file.flush()
            self._file.close()


def arrival_row(a: Any) -> tuple:
    """An `Arrival` as a row of ARRIVAL_COLUMNS."""
    return (a.tick, a.seq, a.session, a.status, a.delay_ns)


def write_config(run_dir: Path, config: Config) -> None:
    (run_dir / CONFIG_TOML).write_text(to_toml(as_table(config)))


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True, default=_jsonable) + "\n")


def _jsonable(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


def meta(config: Config, mode: str, seeds: dict[str, int], sessions: dict[str, int],
         epoch: dict[str, Any], argv: list[str] | None = None) -> dict[str, Any]:
    from telemu import __version__

    return {
        "mode": mode,
        "telemu_version": __version__,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "platform": platform.platform(),
        "argv": argv if argv is not None else sys.argv,
        "run_seed": config.run.seed,
        "seeds": seeds,
        "sessions": sessions,
        "epoch": epoch,
        "tick_ms": config.run.tick_ms,
        "control_ticks": config.control_ticks,
        "feedback_ticks": config.feedback_ticks,
    }


def read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """A CSV as numpy columns: numbers as float64 (exact: written with repr), text as str."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = list(reader)
    out: dict[str, np.ndarray] = {}
    for i, name in enumerate(header):
        values = [r[i] for r in rows]
        try:
            out[name] = np.array(values, dtype=float)
        except ValueError:
            out[name] = np.array(values, dtype=str)
    return out
