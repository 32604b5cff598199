"""Run directories (docs/recording.md): making one safely, and writing a virtual-time run into it."""

from __future__ import annotations

import datetime
import platform
import sys
from pathlib import Path
from typing import Any

import numpy as np

from common import recording as rec
from common.config_files import to_toml
from common.directions import DIRECTIONS
from common.endpoint import Arrival
from common.process import StartupError
from common.realtime_driver import check_writable
from master.core import MasterRow
from netem.link import Fate
from slave.core import SlaveRow
from telemu import __version__
from telemu.config import Config
from telemu.virtual_driver import VirtualRun

WRITTEN = ("*.csv", "*.json", "*.log", "*.png", "config.toml", "dashboard.txt")
"""What telemu writes into a run directory: what --force clears first."""


def default_out(config_name: str, mode: str) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{Path(config_name).stem}-{mode}-{stamp}"


def prepare(out: Path, force: bool = False) -> None:
    """Make `out` ready for a run: writable, and not holding another run unless `force`.

    With `force`, the files of the run it holds are removed first, so old and
    new never mix. Raises StartupError (one line, naming --out).
    """
    if out.exists() and not out.is_dir():
        raise StartupError("--out", f"{out} exists and is not a directory")
    if out.is_dir():
        old = [p for pattern in WRITTEN for p in out.glob(pattern)]
        if old and not force:
            raise StartupError("--out", f"{out} already holds a run; choose another directory "
                                        "or add --force to replace it")
        for p in old:
            try:
                p.unlink()
            except OSError as e:
                raise StartupError("--out", f"cannot clear {p}: {e.strerror}") from None
    check_writable(out)


def write_config(run_dir: Path, config: Config) -> None:
    (run_dir / rec.CONFIG_TOML).write_text(to_toml(config.table()))


def meta(config: Config, mode: str, seeds: dict[str, int], sessions: dict[str, Any],
         epoch: dict[str, Any], argv: list[str] | None = None) -> dict[str, Any]:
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


def write_virtual_run(run: VirtualRun, run_dir: Path, mode: str = "sim") -> dict[str, Any]:
    """Write the whole run directory of a finished virtual-time run; returns the summary."""
    config = run.config
    write_config(run_dir, config)
    seeds = {d: run.netem.links[d].seed for d in DIRECTIONS} if run.netem is not None else {}
    rec.write_json(run_dir / rec.META_JSON,
                   meta(config, mode, seeds, run.sessions, {"kind": "virtual", "t0_ns": 0}))
    for name, record, rows in ((rec.MASTER_CSV, MasterRow, run.master_rows),
                               (rec.SLAVE_CSV, SlaveRow, run.slave_rows)):
        _write(run_dir / name, rec.columns_of(record), rows)
    log = rec.CsvLog(run_dir / rec.NETEM_CSV, rec.columns_of(Fate))
    for d in DIRECTIONS:
        log.write_many(run.fates.get(d, ()))
    log.close()
    for receiver, arrivals in run.arrivals.items():
        _write(run_dir / rec.ARRIVALS_CSV[receiver], rec.columns_of(Arrival), arrivals)
    summary = run.summary()
    rec.write_json(run_dir / rec.SUMMARY_JSON, summary)
    return summary


def _write(path: Path, columns: tuple[str, ...], rows: Any) -> None:
    log = rec.CsvLog(path, columns)
    log.write_many(rows)
    log.close()
