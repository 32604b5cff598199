"""Run files in Parquet (docs/recording.md): the CSVs' columns, typed and compressed, written in
row groups. Needs pyarrow, the `parquet` extra: `pip install -e '.[parquet]'`.

`ParquetLog` has CsvLog's interface, so the shells and the virtual-time sink
choose a format and nothing else changes. Rows are transposed into typed
column buffers a batch at a time (`array.extend`, in C), and every
`row_group` rows the buffers become one compressed row group, encoded and
written by a background thread: pyarrow releases the GIL while it
compresses and writes, so a tick never waits for it.

Unlike a CSV, a Parquet file is readable only once it is closed (its footer
holds the index): a run stopped by SIGKILL or a power cut loses its Parquet
files, where a CSV keeps everything up to its last flush. Runs that end
normally, by their duration, a signal to the launcher or Ctrl-C, close them.
"""

from __future__ import annotations

import typing
from array import array
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from telemu.common.recording import create_new

COMPRESSION = "zstd"
ROW_GROUP = 16_384
"""Rows per row group: 16 s of a 1 kHz run; each group is a few hundred kB before compression."""
_TYPECODES = {float: "d", int: "q"}


def available() -> str | None:
    """None if Parquet files can be written here, else why not."""
    try:
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return "needs pyarrow: pip install -e '.[parquet]'"
    return None


def column_types(record: type, extra: Sequence[tuple[str, type]] = ()) -> list[tuple[str, type]]:
    """A record's columns with their Python types (int, float or str), then any the driver adds."""
    hints = typing.get_type_hints(record)
    return [(name, hints[name]) for name in record._fields] + list(extra)  # type: ignore[attr-defined]


INT64_MIN, INT64_MAX = -(1 << 63), (1 << 63) - 1


def saturated(values: Iterable[int]) -> list[int]:
    """Integers held to int64. Every integer telemu makes fits; only the sequence id or timestamp
    that a rejected datagram's header claims can be a u64 beyond it, and it is a label only
    (docs/recording.md): it is stored at the nearest bound."""
    return [min(max(v, INT64_MIN), INT64_MAX) for v in values]


class ParquetLog:
    def __init__(self, path: Path, columns: Sequence[tuple[str, type]], row_group: int = ROW_GROUP,
                 batch: int = 32):
        import pyarrow as pa
        import pyarrow.parquet as pq

        self._pa = pa
        self.path = path
        self.columns = [name for name, _ in columns]
        self._types = [t for _, t in columns]
        self._schema = pa.schema([(name, {float: pa.float64(), int: pa.int64()}.get(t, pa.string()))
                                  for name, t in columns])
        self._file = create_new(path, binary=True)
        self._writer = pq.ParquetWriter(self._file, self._schema, compression=COMPRESSION)
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="parquet")
        self._written: Future | None = None
        self._row_group = row_group
        self._batch = batch
        self._pending: list[Sequence[Any]] = []
        self._buffers = self._empty_buffers()
        self._buffered = 0
        self.rows = 0

    def _empty_buffers(self) -> list[Any]:
        return [array(_TYPECODES[t]) if t in _TYPECODES else [] for t in self._types]

    def write(self, row: Sequence[Any]) -> None:
        pending = self._pending
        pending.append(row)
        self.rows += 1
        if len(pending) >= self._batch:
            self._take_pending()

    def write_many(self, rows: Iterable[Sequence[Any]]) -> None:
        rows = rows if isinstance(rows, list) else list(rows)
        self._take_pending()
        for start in range(0, len(rows), self._row_group):
            self._transpose(rows[start:start + self._row_group])
        self.rows += len(rows)

    def write_columns(self, columns: Sequence[Sequence[Any]]) -> None:
        """Rows given as columns of equal length: written as they are, in row groups."""
        self._take_pending()
        self._finish_group()
        n = len(columns[0]) if columns else 0
        for start in range(0, n, self._row_group):
            parts = [self._array(c[start:start + self._row_group], t)
                     for c, t in zip(columns, self._types, strict=True)]
            self._submit(parts)
        self.rows += n

    def _take_pending(self) -> None:
        if self._pending:
            rows, self._pending = self._pending, []
            self._transpose(rows)

    def _transpose(self, rows: list[Sequence[Any]]) -> None:
        if not rows:
            return
        for buffer, values in zip(self._buffers, zip(*rows, strict=True), strict=True):
            try:
                buffer.extend(values)
            except OverflowError:  # a label peeked from a forged header: see `saturated`
                buffer.extend(saturated(values))
        self._buffered += len(rows)
        if self._buffered >= self._row_group:
            self._finish_group()

    def _array(self, values: Any, kind: type) -> Any:
        if kind is float:
            return self._pa.array(np.asarray(values, dtype=np.float64))
        if kind is int:
            if isinstance(values, np.ndarray) and values.dtype == np.uint64:  # held to int64, not wrapped
                return self._pa.array(np.minimum(values, np.uint64(INT64_MAX)).astype(np.int64))
            try:
                return self._pa.array(np.asarray(values, dtype=np.int64))
            except OverflowError:
                return self._pa.array(np.asarray(saturated(values), dtype=np.int64))
        return self._pa.array(list(values), type=self._pa.string())

    def _finish_group(self) -> None:
        if self._buffered:
            parts = [self._array(np.frombuffer(b, dtype=np.float64 if b.typecode == "d" else np.int64).copy()
                                 if isinstance(b, array) else b, t)
                     for b, t in zip(self._buffers, self._types, strict=True)]
            self._buffers, self._buffered = self._empty_buffers(), 0
            self._submit(parts)

    def _submit(self, parts: list[Any]) -> None:
        table = self._pa.Table.from_arrays(parts, schema=self._schema)
        self._wait()  # one group in flight: memory stays bounded if the disk is slow
        self._written = self._thread.submit(self._writer.write_table, table)

    def _wait(self) -> None:
        if self._written is not None:
            written, self._written = self._written, None
            written.result()  # an OSError of the writer (a full disk) surfaces here

    def maybe_flush(self, now_s: float) -> None:
        """Rows are written a row group at a time, not on the clock (see the module's doc)."""
        self._take_pending()
        if self._written is not None and self._written.done():
            self._wait()

    def close(self) -> None:
        if self._writer is None:
            return
        try:
            self._take_pending()
            self._finish_group()
            self._wait()
        finally:
            writer, self._writer = self._writer, None
            self._thread.shutdown(wait=True)
            try:
                writer.close()
            finally:
                self._file.close()


def row_groups(path: Path, names: Sequence[str] | None, bad: type[Exception]) -> Iterator[dict[str, np.ndarray]]:
    """A Parquet run file's columns `names` (all when None), one row group at a time: numbers in
    their own dtype (int64 or float64), text as object arrays. Any failure is a `bad`."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise bad(f"{path} is a Parquet file, and reading it {available()}") from None
    # The system allocator gives decoded pages back; pyarrow's default (mimalloc) keeps them,
    # which nearly doubled the peak memory of `telemu report` on a long run.
    pa.set_memory_pool(pa.system_memory_pool())
    try:
        parquet = pq.ParquetFile(path)
        header = parquet.schema_arrow.names
        wanted = list(header) if names is None else list(names)
        missing = [n for n in wanted if n not in header]
        if missing:
            raise bad(f"{path} has no column {', '.join(missing)}")
        if parquet.num_row_groups == 0:  # an empty file: its columns, empty
            yield {n: np.zeros(0, dtype=object if pa.types.is_string(parquet.schema_arrow.field(n).type)
                               else np.float64) for n in wanted}
        for group in range(parquet.num_row_groups):
            table = parquet.read_row_group(group, columns=wanted)
            out = {}
            for name in wanted:
                column = table.column(name).combine_chunks()
                if pa.types.is_string(column.type):
                    encoded = column.dictionary_encode()
                    strings = np.empty(len(encoded.dictionary), dtype=object)
                    strings[:] = encoded.dictionary.to_pylist()
                    out[name] = strings[encoded.indices.to_numpy(zero_copy_only=False)]
                else:
                    out[name] = column.to_numpy()
            del table
            yield out
    except OSError as e:
        raise bad(f"cannot read {path}: {e.strerror or e}") from None
    except bad:
        raise
    except Exception as e:  # pyarrow's own errors for a file that is not Parquet, or was torn
        raise bad(f"{path} is not a Parquet file telemu wrote (or it was not closed): {e}") from None


def read_columns(path: Path, names: Sequence[str] | None, bad: type[Exception]) -> dict[str, np.ndarray]:
    """Columns of a Parquet run file, as common/recording.read_columns gives a CSV's: numbers as
    float64 (exact: every int telemu writes is below 2^53), text as object arrays of a few
    distinct strings. Streamed a row group at a time: memory follows the rows really decoded,
    never the count a (possibly edited) footer claims."""
    parts: dict[str, list[np.ndarray]] = {}
    for group in row_groups(path, names, bad):
        for name, values in group.items():
            parts.setdefault(name, []).append(values if values.dtype == object else values.astype(np.float64))
    return {name: np.concatenate(chunks) if len(chunks) > 1 else chunks[0] for name, chunks in parts.items()}
