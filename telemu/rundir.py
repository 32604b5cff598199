"""Run directories (docs/recording.md): making one safely, and writing a virtual-time run into it."""

from __future__ import annotations

import contextlib
import datetime
import os
import platform
import shutil
import sys
from array import array
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from telemu import __version__, manifest, version
from telemu.common import recording as rec
from telemu.common.config_files import to_toml
from telemu.common.directions import DIRECTIONS
from telemu.common.endpoint import Arrival
from telemu.common.parquet_log import row_groups
from telemu.common.process import StartupError, check_writable, say
from telemu.common.states import State
from telemu.config import Config
from telemu.master.core import MasterRow
from telemu.metrics import MASTER_COLUMNS, slave_columns
from telemu.netem.link import Fate
from telemu.slave.core import SlaveRow
from telemu.virtual_driver import simulate

SYSTEM_DIRECTORIES = ("/bin", "/boot", "/dev", "/etc", "/lib", "/lib32", "/lib64", "/libx32", "/proc",
                      "/run", "/sbin", "/sys", "/usr", "/var")
"""Where root's runs never go (docs/security.md): an --out resolving into one is refused. /var/tmp
is the exception."""


def default_out(config_name: str, mode: str) -> Path:
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{Path(config_name).stem}-{mode}-{stamp}"


def prepare(out: Path, force: bool = False) -> None:
    """Make `out` a run directory to write into (docs/recording.md): a new or empty directory, or,
    with `force`, one holding a run whose files are removed first. Nothing that telemu did not
    write is ever removed: a directory holding other files is refused, naming them. Leaves `out`
    with an open manifest. Raises StartupError (one line, naming --out)."""
    if out.exists() and not out.is_dir():
        raise StartupError("--out", f"{out} exists and is not a directory")
    _refuse_system_directory(out)
    if out.is_dir():
        _clear(out, force)
    check_writable(out)
    try:
        manifest.open_run(out)
    except OSError as e:
        raise StartupError("--out", f"cannot write to {out}: {e.strerror or e}") from None


def _clear(out: Path, force: bool) -> None:
    """Empty `out` of the run it holds, if `force`; refuse anything else it holds."""
    try:
        names = sorted(os.listdir(out))
    except OSError as e:
        raise StartupError("--out", f"cannot read {out}: {e.strerror or e}") from None
    if not names:
        return
    held = manifest.read(out)
    if held is None:
        raise StartupError("--out", f"{out} is not empty and is not a telemu run (it holds {_some(names)}); "
                                    "choose a new or empty directory")
    foreign = [n for n in names if not manifest.ours(held, n) or _is_directory(out / n)]
    if foreign:
        raise StartupError("--out", f"{out} holds a telemu run and files telemu did not write "
                                    f"({_some(foreign)}); move them, or choose another directory")
    if not force:
        raise StartupError("--out", f"{out} already holds a telemu run; choose another directory "
                                    "or add --force to replace it")
    for name in names:
        try:
            (out / name).unlink(missing_ok=True)  # a link planted at a name of ours: the link goes
        except OSError as e:
            raise StartupError("--out", f"cannot remove {out / name}: {e.strerror}") from None


def _is_directory(path: Path) -> bool:
    return path.is_dir() and not path.is_symlink()


def _some(names: list[str], shown: int = 4) -> str:
    more = len(names) - shown
    return ", ".join(names[:shown]) + (f" and {more} more" if more > 0 else "")


def _refuse_system_directory(out: Path) -> None:
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return
    where = out.resolve()
    for system in SYSTEM_DIRECTORIES:
        if where.is_relative_to(system) and not where.is_relative_to("/var/tmp"):
            raise StartupError("--out", f"{out} is {where}, in the system directory {system}; "
                                        "as root, telemu writes runs only outside it")


@contextlib.contextmanager
def new_run(out: Path, force: bool = False) -> Iterator[Path]:
    """`out` prepared for a run written in this process (`telemu sim`, a replay); if the run
    fails or is interrupted, what it wrote is removed again: nothing is left half written."""
    made = not out.exists()
    prepare(out, force)
    before = set(os.listdir(out))
    try:
        yield out
    except BaseException:
        remove_new(out, before, made)
        raise


def remove_new(out: Path, before: set[str], made: bool) -> None:
    """Undo a run that never started: remove the files of ours that appeared in `out` since
    `before` (its listing once prepared), its manifest, and `out` itself if it was `made` for the
    run and is now empty."""
    held = manifest.read(out)
    for name in set(os.listdir(out)) - before | {manifest.MANIFEST_JSON}:
        path = out / name
        try:
            if held is not None and manifest.ours(held, name) and not _is_directory(path):
                path.unlink()
        except OSError:
            pass
    if made:
        try:
            out.rmdir()
        except OSError:
            pass


def write_config(run_dir: Path, config: Config) -> None:
    rec.write_atomic(run_dir / rec.CONFIG_TOML, to_toml(config.table()).encode())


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

    def __init__(self, run_dir: Path, config: Config):
        self.run_dir = run_dir
        file_format = config.run.file_format
        self._file_format = file_format
        self._logs = {name: rec.open_log(run_dir, name, record, file_format)
                      for name, record in (("master", MasterRow), ("slave", SlaveRow))}
        self._arrivals = {r: rec.open_log(run_dir, rec.ARRIVALS[r], Arrival, file_format)
                          for r in ("master", "slave")}
        self._fates = {DIRECTIONS[0]: rec.open_log(run_dir, rec.NETEM, Fate, file_format),
                       DIRECTIONS[1]: rec.open_log(run_dir, f"{rec.NETEM}.part", Fate, file_format)}
        self._kept: dict[str, dict[str, Any]] = {
            name: {c: array("b" if c == "state" else "d") for c in columns}
            for name, columns in (("master", MASTER_COLUMNS), ("slave", slave_columns(config)))}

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
            with os.fdopen(os.open(whole.path, os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW), "ab") as into, \
                    open(rest.path, "rb") as part:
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
        sink = RunDirSink(run_dir, config)
        try:
            result = (run or simulate)(config, sink=sink, **kwargs)
        finally:
            sink.close()
    write_config(run_dir, config)
    rec.write_json(run_dir / rec.META_JSON,
                   meta(config, mode, result.seeds, result.sessions, {"kind": "virtual", "t0_ns": 0}))
    summary = result.summary()
    rec.write_json(run_dir / rec.SUMMARY_JSON, summary)
    manifest.close_run(run_dir)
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
