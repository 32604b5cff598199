"""Small numeric tables from configs and files: piecewise-linear points and CSV columns."""

from __future__ import annotations

import bisect
import csv
from operator import itemgetter
from pathlib import Path

from common.schema import FieldError, require


def check_points(points: tuple[tuple[float, float], ...], field: str) -> None:
    """A piecewise-linear table: at least one [t, value] point, times increasing."""
    require(len(points) >= 1, field, "needs at least one [t, value] point")
    times = [p[0] for p in points]
    require(all(a < b for a, b in zip(times, times[1:])), field, "times must increase")


def interpolate(points: tuple[tuple[float, float], ...], t: float) -> float:
    """Piecewise-linear through (x, y) points, held constant outside them."""
    if t <= points[0][0]:
        return points[0][1]
    if t >= points[-1][0]:
        return points[-1][1]
    i = bisect.bisect_right(points, t, key=itemgetter(0))
    (t0, y0), (t1, y1) = points[i - 1], points[i]
    return y0 + (y1 - y0) * (t - t0) / (t1 - t0)


def read_numbers(path: str | Path, columns: int) -> list[tuple[float, ...]]:
    """The first `columns` numbers of each row of a CSV file.

    Blank lines and lines starting with # are skipped, and so is one header
    line before the first row of numbers; any other row that is not numeric
    is a ValueError naming its line.
    """
    rows: list[tuple[float, ...]] = []
    header_allowed = True
    with open(path, newline="") as f:
        for i, row in enumerate(csv.reader(f)):
            if not row or not row[0].strip() or row[0].strip().startswith("#"):
                continue
            try:
                rows.append(tuple(float(row[c]) for c in range(columns)))
            except (ValueError, IndexError):
                if not header_allowed:
                    raise ValueError(f"line {i + 1} is not {columns} number(s): {row!r}") from None
            header_allowed = False
    return rows


def read_numbers_for(field: str, path: str | Path, columns: int) -> list[tuple[float, ...]]:
    """`read_numbers` for a config value: an unreadable file is a FieldError on `field`."""
    try:
        return read_numbers(path, columns)
    except (OSError, ValueError) as e:
        raise FieldError(field, f"cannot read {str(path)!r}: {e}") from None
