"""The run directory's files (docs/recording.md): per-tick and per-packet CSVs, and JSON.

Rows are named records (NamedTuples: `MasterRow`, `SlaveRow`, `Arrival`,
`Fate`); a file's columns are its record's fields, derived here in one
place. Files are written incrementally: `CsvLog.write` buffers rows and
flushes at least every `flush_s` seconds of the caller's clock, so a run
killed by a signal leaves complete files up to the last flush, and `close`
completes them.

Reading back streams the file and keeps only the columns asked for, so a
long run can be summarised, plotted and replayed in bounded memory.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
from array import array
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

MASTER_CSV = "master.csv"
SLAVE_CSV = "slave.csv"
NETEM_CSV = "netem.csv"
ARRIVALS_CSV = {"master": "master_arrivals.csv", "slave": "slave_arrivals.csv"}
"""Per receiver: every datagram handed to its core (the replay record)."""
CONFIG_TOML = "config.toml"
META_JSON = "meta.json"
SUMMARY_JSON = "summary.json"
LATENESS_COLUMN = "lateness_us"
"""Added to master.csv and slave.csv in real time: how late each tick started."""


FILE_FORMATS = {"csv": ".csv", "parquet": ".parquet"}
"""The formats run files can be written in (docs/recording.md), and their suffixes."""
MASTER, SLAVE, NETEM = "master", "slave", "netem"
ARRIVALS = {"master": "master_arrivals", "slave": "slave_arrivals"}
"""The run files' names without their suffix."""


def run_file(run_dir: Path, stem: str) -> Path:
    """The file `stem` of a run directory, in whichever format it was written (the CSV if none is)."""
    for suffix in FILE_FORMATS.values():
        path = run_dir / f"{stem}{suffix}"
        if path.is_file():
            return path
    return run_dir / f"{stem}.csv"


def open_log(run_dir: Path, stem: str, record: type, file_format: str = "csv",
             extra: Sequence[tuple[str, type]] = ()):
    """A log of `record`s (and the `extra` columns a driver appends) as run file `stem`:
    a CsvLog, or a ParquetLog with the same interface."""
    if file_format == "parquet":
        from telemu.common.parquet_log import ParquetLog, column_types

        return ParquetLog(run_dir / f"{stem}.parquet", column_types(record, extra))
    return CsvLog(run_dir / f"{stem}.csv", columns_of(record, [name for name, _ in extra]))


def columns_of(record: type, extra: Sequence[str] = ()) -> tuple[str, ...]:
    """A record's CSV columns: its fields, then any the driver adds."""
    return tuple(record._fields) + tuple(extra)  # type: ignore[attr-defined]


class CsvLog:
    """One CSV file with a header, written row by row and flushed on a schedule.

    `write` keeps rows in a batch of up to `batch` and formats a whole batch
    at once: at 1 kHz that costs a third of formatting each row as it comes
    (docs/performance-log.md), and each batch is small enough not to delay the
    next tick. A full disk shows as an OSError from `write`, `maybe_flush`
    or `close`; the caller decides what that ends.
    """

    def __init__(self, path: Path, columns: Sequence[str], flush_s: float = 0.5, batch: int = 32):
        self.path = path
        self._file = create_new(path)
        csv.writer(self._file).writerow(columns)
        self._file.flush()
        self.rows = 0
        self._format: str | None = None
        self._flush_s = flush_s
        self._next_flush = flush_s
        self._batch = batch
        self._pending: list[Sequence[Any]] = []

    def write(self, row: Sequence[Any]) -> None:
        pending = self._pending
        pending.append(row)
        self.rows += 1
        if len(pending) >= self._batch:
            self._write_pending()

    def write_many(self, rows: Iterable[Sequence[Any]]) -> None:
        """Many rows at once (after any pending ones)."""
        rows = rows if isinstance(rows, list) else list(rows)
        self._write_pending()
        self._format_into_file(rows)
        self.rows += len(rows)

    def _write_pending(self) -> None:
        if self._pending:
            rows, self._pending = self._pending, []
            self._format_into_file(rows)

    def _format_into_file(self, rows: list[Sequence[Any]]) -> None:
        """Rows formatted as csv.writer would (the same bytes, 1.5x faster): numbers by repr,
        text as it is (ours never needs quoting)."""
        if not rows:
            return
        if self._format is None:
            self._format = row_format(rows[0])
        fmt = self._format
        self._file.write("".join([fmt % tuple(row) for row in rows]))

    def write_columns(self, columns: Sequence[Sequence[Any]], chunk: int = 1 << 16) -> None:
        """Rows given as columns (lists of equal length), in chunks of `chunk` rows."""
        n = len(columns[0]) if columns else 0
        for start in range(0, n, chunk):
            self.write_many(list(zip(*(c[start:start + chunk] for c in columns), strict=True)))

    def maybe_flush(self, now_s: float) -> None:
        """Flush if `flush_s` of the caller's clock has passed since the last flush."""
        if now_s >= self._next_flush:
            self._write_pending()
            self._file.flush()
            self._next_flush = now_s + self._flush_s

    def close(self) -> None:
        if not self._file.closed:
            try:
                self._write_pending()
                self._file.flush()
            finally:
                self._file.close()


def row_format(row: Sequence[Any]) -> str:
    """The %-format of a CSV line like `row`: %s for text, %r for numbers (repr, as csv does)."""
    for value in row:
        if isinstance(value, str) and any(c in value for c in ',"\r\n'):
            raise ValueError(f"{value!r} would need CSV quoting")
    return ",".join("%s" if isinstance(v, str) else "%r" for v in row) + "\r\n"


def create_new(path: Path, binary: bool = False) -> IO[Any]:
    """`path` opened for writing as a new file (docs/security.md): never over a file already there,
    and never through a symbolic link planted at its name: O_CREAT | O_EXCL refuses both, so a
    FileExistsError says which."""
    return open(path, "xb") if binary else open(path, "x", newline="")


def write_atomic(path: Path, data: bytes) -> None:
    """`data` at `path`, written to a new temporary file beside it and renamed into place, so that
    a reader sees the old file or the new one, never half of one; a link planted at `path` is
    replaced, not followed."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        f = create_new(temporary, binary=True)
    except FileExistsError:  # left by a process of the same pid that died: ours to remove
        temporary.unlink()
        f = create_new(temporary, binary=True)
    try:
        with f:
            f.write(data)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def figure_png(fig: Any, dpi: int = 110) -> bytes:
    """A matplotlib figure as PNG bytes; the figure is closed."""
    import io

    import matplotlib.pyplot as plt

    image = io.BytesIO()
    fig.savefig(image, format="png", dpi=dpi)
    plt.close(fig)
    return image.getvalue()


def write_figure(fig: Any, path: Path, dpi: int = 110) -> Path:
    """A matplotlib figure as a PNG at `path`, atomically (`write_atomic`); the figure is closed."""
    write_atomic(path, figure_png(fig, dpi))
    return path


def write_json(path: Path, data: dict[str, Any]) -> None:
    """`data` as JSON at `path`, atomically (`write_atomic`)."""
    write_atomic(path, (json.dumps(data, indent=2, sort_keys=True, default=jsonable) + "\n").encode())


def jsonable(value: Any) -> Any:
    """numpy's numbers as Python's, for json.dumps."""
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


class BadRunFile(ValueError):
    """A run directory's file is missing, or not what telemu writes; the message says where."""


class NotARunDirectory(BadRunFile):
    """A path given as a run directory is not one."""


MAX_JSON_BYTES = 16 << 20
"""The largest JSON run file read back: a summary is a few kB, an adaptive run's switches a few MB."""


def read_json(path: Path, limit: int = MAX_JSON_BYTES) -> dict[str, Any]:
    """A JSON run file of at most `limit` bytes, as the object it must be; whatever way it fails
    (missing, too large, not text, not JSON, nested too deep, not an object) is one BadRunFile
    naming it."""
    try:
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except OSError as e:
        raise BadRunFile(f"cannot read {path}: {e.strerror or e}") from None
    if len(data) > limit:
        raise BadRunFile(f"{path} is larger than the {limit} bytes it can be")
    try:
        table = json.loads(data)
    except RecursionError:
        raise BadRunFile(f"{path} is nested too deeply to be telemu's") from None
    except ValueError as e:  # not UTF-8, or not JSON
        raise BadRunFile(f"{path} is not JSON: {e}") from None
    if not isinstance(table, dict):
        raise BadRunFile(f"{path} is not a JSON object")
    return table


def column_names(path: Path) -> list[str]:
    """A run file's columns (its header), without reading its rows."""
    try:
        if path.suffix == FILE_FORMATS["parquet"]:
            import pyarrow.parquet as pq

            return list(pq.ParquetFile(path).schema_arrow.names)
        with open(path, newline="") as f:
            return next(csv.reader(f), [])
    except ImportError:
        raise BadRunFile(f"{path} is a Parquet file; reading it needs pyarrow") from None
    except Exception as e:  # OSError, csv.Error, a torn Parquet footer
        raise BadRunFile(f"cannot read the columns of {path}: {e}") from None


@contextlib.contextmanager
def csv_rows(path: Path) -> Iterator[tuple[list[str], Iterator[tuple[int, list[str]]]]]:
    """A run CSV's header, and its rows with their line numbers, streamed; whatever way the file
    fails to read (missing, empty, not text, not CSV, a field beyond csv's limit) is one
    BadRunFile naming it."""
    try:
        with open(path, newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if header is None:
                raise BadRunFile(f"{path} is empty")
            yield header, enumerate(reader, start=2)
    except OSError as e:
        raise BadRunFile(f"cannot read {path}: {e.strerror or e}") from None
    except (csv.Error, UnicodeDecodeError) as e:
        raise BadRunFile(f"{path} is not a CSV file telemu wrote: {e}") from None


def read_some(path: Path, wanted: Sequence[str], optional: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """The columns `wanted`, and those of `optional` the file has."""
    have = set(column_names(path))
    return read_columns(path, [*wanted, *(c for c in optional if c in have)])


def read_columns(path: Path, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Columns of a CSV written by telemu, streamed: numbers as float64 (exact, written with
    repr), text as object arrays of a few shared strings. Only `names` are kept (all when None).
    A torn last row, as a full disk leaves, is left out; a torn row anywhere else is an error.
    A .parquet file is read by common/parquet_log.py into the same arrays.
    """
    if path.suffix == FILE_FORMATS["parquet"]:
        from telemu.common.parquet_log import read_columns as read_parquet

        return read_parquet(path, names, BadRunFile)
    with csv_rows(path) as (header, rows):
        wanted = list(header) if names is None else list(names)
        missing = [n for n in wanted if n not in header]
        if missing:
            raise BadRunFile(f"{path} has no column {', '.join(missing)}")
        where = [header.index(n) for n in wanted]
        numeric: list[bool | None] = [None] * len(wanted)
        values: list[Any] = [None] * len(wanted)
        texts: list[dict[str, str]] = [{} for _ in wanted]
        torn = None
        for line, row in rows:
            if torn is not None:
                raise BadRunFile(f"{path}, line {torn}: {len(row)} fields, expected {len(header)}")
            if len(row) != len(header):
                torn = line  # fine only as the last line: a run stopped mid-row (a full disk)
                continue
            for i, at in enumerate(where):
                cell = row[at]
                if numeric[i] is None:
                    numeric[i] = _is_number(cell)
                    values[i] = array("d") if numeric[i] else []
                if numeric[i]:
                    try:
                        values[i].append(float(cell))
                    except ValueError:
                        raise BadRunFile(f"{path}, line {line}: {wanted[i]} is not a number") from None
                else:
                    values[i].append(texts[i].setdefault(cell, cell))
    out: dict[str, np.ndarray] = {}
    for i, name in enumerate(wanted):
        if values[i] is None:
            out[name] = np.zeros(0)
        elif numeric[i]:
            out[name] = np.frombuffer(values[i], dtype=float) if len(values[i]) else np.zeros(0)
        else:
            column = np.empty(len(values[i]), dtype=object)
            column[:] = values[i]
            out[name] = column
    return out


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True
