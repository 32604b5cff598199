"""Run directories (docs/recording.md): making one safely, and writing a virtual-time run into it."""

from __future__ import annotations

import datetime
import os
import platform
import shutil
import sys
from array import array
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from telemu import __version__, version
from telemu.common import recording as rec
from telemu.common.config_files import to_toml
from telemu.common.directions import DIRECTIONS
from telemu.common.endpoint import Arrival
from telemu.common.parquet_log import row_groups
from telemu.common.process import StartupError, check_writable, say
from telemu.common.states import State
from telemu.config import Config
from telemu.master.core import MasterRow
from telemu.netem.link import Fate
from telemu.slave.core import SlaveRow
from telemu.virtual_driver import simulate

WRITTEN = ("*.csv", "*.parquet", "*.json", "*.log", "*.png", "config.toml", "dashboard.txt")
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


def remove_new(out: Path, before: set[str], made: bool) -> None:
    """Undo a run that never started: remove the files that appeared in `out` since `before`
    (its listing once prepared), and `out` itself if it was `made` for the run and is now empty."""
    for name in set(os.listdir(out)) - before:
        path = out / name
        try:
            if path.is_file() or path.is_symlink():
                path.unlink()
        except OSError:
            pass
    if made:
        try:
            out.rmdir()
        except OSError:
            pass


def write_config(run_dir: Path, config: Config) -> None:
    (run_dir / rec.CONFIG_TOML).write_text(to_toml(config.table()))


def meta(config: Config, mode: str, seeds: dict[str, int], sessions: dict[str, Any],
         epoch: dict[str, Any], argv: list[str] | None = None) -> dict[str, Any]:
    return {
        "mode": mode,
        "telemu_version": __version__,
        "telemu": version.describe(),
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


STATE_NAMES = np.array([s.value for s in State], dtype=object)
STATE_CODES = {s.value: i for i, s in enumerate(State)}


class RunDirSink:
    """A virtual run's records, written into its run directory as they come.

    Only the columns the metrics read are kept in memory (compactly), so a long
    run is written in bounded memory. netem.csv lists one direction, then the
    other, as a whole: the second goes to a side file until `close`.
    """

    METRICS: ClassVar[dict[str, tuple[str, ...]]] = {"master": ("r", "state"),
                                                     "slave": ("theta_act", "theta_model", "state")}

    def __init__(self, run_dir: Path, file_format: str = "csv"):
        self.run_dir = run_dir
        self._file_format = file_format
        self._logs = {name: rec.open_log(run_dir, name, record, file_format)
                      for name, record in (("master", MasterRow), ("slave", SlaveRow))}
        self._arrivals = {r: rec.open_log(run_dir, rec.ARRIVALS[r], Arrival, file_format)
                          for r in ("master", "slave")}
        self._fates = {DIRECTIONS[0]: rec.open_log(run_dir, rec.NETEM, Fate, file_format),
                       DIRECTIONS[1]: rec.open_log(run_dir, f"{rec.NETEM}.part", Fate, file_format)}
        self._kept: dict[str, dict[str, Any]] = {
            name: {c: array("b" if c == "state" else "d") for c in columns}
            for name, columns in self.METRICS.items()}

    def rows(self, name: str, rows: list) -> None:
        self._logs[name].write_many(rows)
        for column, values in self._kept[name].items():
            if column == "state":
                values.extend(STATE_CODES[row.state] for row in rows)
            else:
                values.extend(getattr(row, column) for row in rows)

    def fates(self, direction: str, fates: list[Fate]) -> None:
        self._fates[direction].write_many(fates)

    def arrivals(self, receiver: str, arrivals: list[Arrival]) -> None:
        self._arrivals[receiver].write_many(arrivals)

    def columns(self, name: str) -> dict[str, np.ndarray]:
        out = {}
        for column, values in self._kept[name].items():
            if column == "state":
                out[column] = STATE_NAMES[np.frombuffer(values, dtype=np.int8)] if len(values) \
                    else np.zeros(0, dtype=object)
            else:
                out[column] = np.frombuffer(values, dtype=float) if len(values) else np.zeros(0)
        return out

    def close(self) -> None:
        whole, rest = self._fates[DIRECTIONS[0]], self._fates[DIRECTIONS[1]]
        for log in (*self._logs.values(), *self._arrivals.values(), rest):
            log.close()
        if self._file_format == "csv":
            whole.close()
            with open(whole.path, "ab") as into, open(rest.path, "rb") as part:
                part.readline()  # its header line
                shutil.copyfileobj(part, into)
        else:
            # The second direction's row groups, in their own types (no float round trip).
            for group in row_groups(rest.path, Fate._fields, rec.BadRunFile):
                whole.write_columns([group[c] for c in Fate._fields])
            whole.close()
        rest.path.unlink()


ENGINES = ("auto", "compiled", "cores")


def engine_for(config: Config, engine: str = "auto") -> tuple[str, str]:
    """Which engine runs `config`, and a note when it is not the one asked for (or not the fast one)."""
    from telemu import compiled_driver

    why = compiled_driver.supports(config)
    if engine == "cores":
        return "cores", ""
    if why is None:
        return "compiled", ""
    if engine == "compiled":
        raise StartupError("--engine", f"the compiled kernel cannot run this config: {why}")
    return "cores", f"the cores engine ran this ({why})"


def simulate_into(run_dir: Path, config: Config, mode: str = "sim", run=None, engine: str = "cores",
                  **kwargs) -> tuple[Any, dict]:
    """Run `config` in virtual time straight into `run_dir`, on `engine` ("cores" or "compiled"),
    or `run(config, sink=...)` (a replay); returns the run and its summary."""
    result: Any
    if run is None and engine == "compiled":
        from telemu import compiled_driver

        with compiled_driver.compile_notice(lambda text: say("telemu", text)):
            result = compiled_driver.simulate(config, **kwargs)
            write_columns_into(run_dir, result, config.run.file_format)
    else:
        sink = RunDirSink(run_dir, config.run.file_format)
        try:
            result = (run or simulate)(config, sink=sink, **kwargs)
        finally:
            sink.close()
    write_config(run_dir, config)
    rec.write_json(run_dir / rec.META_JSON,
                   meta(config, mode, result.seeds, result.sessions, {"kind": "virtual", "t0_ns": 0}))
    summary = result.summary()
    rec.write_json(run_dir / rec.SUMMARY_JSON, summary)
    return result, summary


COMPILED_FILES = ((rec.SLAVE, SlaveRow, ("slave",)), (rec.MASTER, MasterRow, ("master",)),
                  (rec.NETEM, Fate, DIRECTIONS),
                  (rec.ARRIVALS["slave"], Arrival, ("arrivals:slave",)),
                  (rec.ARRIVALS["master"], Arrival, ("arrivals:master",)))
"""A compiled run's files: each file's stem, its record, and the parts of the run it holds in order."""


def write_columns_into(run_dir: Path, result: Any, file_format: str = "csv") -> None:
    """A compiled run's records, straight from its arrays, into the run directory's files.

    CSV text comes from telemu/compiled_csv.py, byte for byte what csv.writer makes of the
    cores' records; with two cores a forked child writes slave.csv, the widest file, meanwhile.
    Parquet is written from the same columns."""
    if file_format == "parquet":
        columns = result.record_columns(lists=False)
        for stem, record, parts in COMPILED_FILES:
            log = rec.open_log(run_dir, stem, record, "parquet")
            try:
                for part in parts:
                    log.write_columns(columns[part])
            finally:
                log.close()
        return
    from telemu.compiled_csv import write_csv

    tables = result.csv_tables()

    def write(stem: str, record: type, parts: tuple[str, ...]) -> None:
        write_csv(run_dir / f"{stem}.csv", rec.columns_of(record), [t for part in parts for t in tables[part]])

    def write_first() -> None:
        write(*COMPILED_FILES[0])

    child = _fork(write_first) if (os.cpu_count() or 1) > 1 else None
    here = COMPILED_FILES if child is None else COMPILED_FILES[1:]
    for f in here:
        write(*f)
    if child is not None:
        _join(child)


def _fork(job) -> tuple[int, int] | None:
    """Run `job` in a forked child; its pid and the read end of a pipe for its error, or None."""
    if not hasattr(os, "fork"):
        return None
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: do the job, say what went wrong, and leave without cleanup
        os.close(read)
        status = 0
        try:
            job()
        except BaseException as e:  # reported to the parent, which raises it as an OSError
            os.write(write, f"{type(e).__name__}: {e}".encode()[:4000])
            status = 1
        os._exit(status)
    os.close(write)
    return pid, read


def _join(child: tuple[int, int]) -> None:
    pid, read = child
    with os.fdopen(read, "rb") as f:
        error = f.read().decode(errors="replace")
    _, status = os.waitpid(pid, 0)
    if status != 0:
        raise OSError(error or f"the writer process failed (status {status})")
