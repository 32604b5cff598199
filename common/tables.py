"""Small numeric tables from configs and files: piecewise-linear points and CSV columns.

Files named in a config (a CSV reference, a delay trace) are untrusted: only
a regular file of at most MAX_FILE_BYTES is read, once, and an error names
the line but never echoes what is on it.
"""

from __future__ import annotations

import csv
import io
import math
import os
import stat
from collections.abc import Iterator
from itertools import pairwise
from pathlib import Path
from typing import NamedTuple

import numpy as np

from telemu.common.jit import jit
from telemu.common.schema import FieldError, require

MAX_POINTS = 1_000_000
MAX_FILE_BYTES = 64 << 20


class KindNumbers(NamedTuple):
    """A function of time of several kinds, as a compiled function takes it: the kind's code, four
    numbers whose meaning the kind gives, and a table of (n, 2) [t_s, value] rows for the kinds
    that have one (a load's torque, common/loads.py; a reference's angle, master/references.py)."""

    kind: int
    a: float
    b: float
    c: float
    d: float
    table: np.ndarray


NO_TABLE = np.zeros((1, 2))
"""The table of a kind that has none."""


def check_points(points: tuple[tuple[float, float], ...], field: str, max_t: float,
                 max_value: float) -> None:
    """A piecewise-linear table: 1 to MAX_POINTS [t, value] points, times increasing, each bounded."""
    require(1 <= len(points) <= MAX_POINTS, field, f"needs 1 to {MAX_POINTS} [t, value] points")
    times = [p[0] for p in points]
    require(all(a < b for a, b in pairwise(times)), field, "times must increase")
    require(all(abs(t) <= max_t for t in times), field, f"times must be within +-{max_t:g} s")
    require(all(abs(p[1]) <= max_value for p in points), field, f"values must be within +-{max_value:g}")


def table_of(points: tuple[tuple[float, float], ...]) -> np.ndarray:
    """Points as the (n, 2) array `interpolate` takes."""
    return np.array(points, dtype=float).reshape(-1, 2)


@jit
def interpolate(table, t):
    """Piecewise-linear through the rows (x, y) of `table`, held constant outside them."""
    if t <= table[0, 0]:
        return table[0, 1]
    if t >= table[-1, 0]:
        return table[-1, 1]
    i = np.searchsorted(table[:, 0], t, side="right")
    t0, y0, t1, y1 = table[i - 1, 0], table[i - 1, 1], table[i, 0], table[i, 1]
    return y0 + (y1 - y0) * (t - t0) / (t1 - t0)


def read_regular_file(path: str | Path, limit: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of a regular file of at most `limit` bytes; anything else is an OSError or a
    ValueError. Opened non-blocking, so a FIFO put in its place cannot stall the reader."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise ValueError("not a regular file")
        if info.st_size > limit:
            raise ValueError(f"over {limit} bytes")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(limit + 1)
    finally:
        os.close(fd)
    if len(data) > limit:
        raise ValueError(f"over {limit} bytes")
    return data


def read_numbers(path: str | Path, columns: int) -> list[tuple[float, ...]]:
    """The first `columns` numbers of each row of a CSV file.

    Blank lines and lines starting with # are skipped, and so is one header
    line before the first row of numbers; any other row that is not numeric
    is a ValueError naming its line (and not its content), as is a number that is not finite.
    """
    try:
        text = read_regular_file(path).decode()
    except UnicodeDecodeError:
        raise ValueError("not a text file") from None
    try:
        return _numbers(csv.reader(io.StringIO(text, newline="")), columns)
    except csv.Error as e:  # a field beyond csv's limit, a stray NUL
        raise ValueError(f"not a CSV file: {e}") from None


def _numbers(reader: Iterator[list[str]], columns: int) -> list[tuple[float, ...]]:
    rows: list[tuple[float, ...]] = []
    header_allowed = True
    for i, row in enumerate(reader):
        if not row or not row[0].strip() or row[0].strip().startswith("#"):
            continue
        try:
            numbers = tuple(float(row[c]) for c in range(columns))
        except (ValueError, IndexError):
            if not header_allowed:
                raise ValueError(f"line {i + 1} is not {columns} number(s)") from None
        else:
            if not all(map(math.isfinite, numbers)):
                raise ValueError(f"line {i + 1} holds a number that is not finite")
            rows.append(numbers)
        header_allowed = False
        if len(rows) > MAX_POINTS:
            raise ValueError(f"more than {MAX_POINTS} rows")
    return rows


def read_numbers_for(field: str, path: str | Path, columns: int) -> list[tuple[float, ...]]:
    """`read_numbers` for a config value: an unreadable file is a FieldError on `field`."""
    try:
        return read_numbers(path, columns)
    except OSError as e:
        raise FieldError(field, f"cannot read {str(path)!r}: {e.strerror or e}") from None
    except ValueError as e:
        raise FieldError(field, f"cannot read {str(path)!r}: {e}") from None
