"""tc-netem's delay distribution tables (.dist files): reading, generating, and making them from
measured delays (docs/netem.md).

A table is up to 65 536 signed 16-bit entries, an inverse CDF in units of
1/NETEM_DIST_SCALE standard deviations: the kernel picks entry
`draw % size` and delays by mu + sigma * t / 8192. iproute2 ships
`normal`, `pareto`, `paretonormal` and `experimental`. A name is looked up
as tc looks it up; where iproute2 is not installed the first three are
generated from their definitions, exactly as iproute2's netem/normal.c,
pareto.c and paretonormal.c build them (a test holds them to the system's
files). `make_table` is iproute2's netem/maketable.c.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from telemu.common.tables import read_regular_file
from telemu.netem.tc_random import NETEM_DIST_SCALE

MAX_ENTRIES = 65_536
"""The kernel refuses a larger table."""
SHRT_MIN, SHRT_MAX = -32768, 32767
GENERATED = ("normal", "pareto", "paretonormal")
SYSTEM_DIRS = ("/usr/lib/tc", "/usr/lib64/tc", "/usr/lib/x86_64-linux-gnu/tc", "/usr/lib/aarch64-linux-gnu/tc",
               "/usr/share/tc", "/usr/local/lib/tc")
"""Where iproute2 installs its tables (tc looks in its configured LIBDIR/tc)."""


def parse(text: str) -> np.ndarray:
    """A .dist file's entries: whitespace-separated integers; `#` starts a comment line.
    Raises ValueError naming the line of a bad entry, never echoing it."""
    values: list[int] = []
    for number, line in enumerate(text.splitlines(), start=1):
        if line.lstrip().startswith("#"):
            continue
        for token in line.split():
            try:
                value = int(token)
            except ValueError:
                raise ValueError(f"line {number} holds something that is not an integer") from None
            if not SHRT_MIN <= value <= SHRT_MAX:
                raise ValueError(f"line {number} holds an entry outside [{SHRT_MIN}, {SHRT_MAX}]")
            values.append(value)
            if len(values) > MAX_ENTRIES:
                raise ValueError(f"more than {MAX_ENTRIES} entries")
    if not values:
        raise ValueError("no entries")
    return np.array(values, dtype=np.int64)


def format_table(table: np.ndarray, name: str) -> str:
    """A table as iproute2 writes one: a comment line, then eight entries a line."""
    lines = [f"# This is the distribution table for the {name} distribution."]
    lines += [" ".join(str(int(v)) for v in table[start:start + 8]) for start in range(0, len(table), 8)]
    return "\n".join(lines) + "\n"


def _normal_inverse() -> np.ndarray:
    """normal.c's table[]: for each of 16 385 CDF steps, the last x in [-10, 10.05) on the
    0.00005 grid that rounds to it. x is accumulated by repeated addition, as the C loop does."""
    steps = np.full(int(20.05 / 0.00005) + 2, 0.00005)
    steps[0] = -10.0
    x = np.add.accumulate(steps)
    x = x[x < 10.05]
    cdf = np.array([0.5 + 0.5 * math.erf(v / math.sqrt(2.0)) for v in x.tolist()])
    index = np.rint(16384 * cdf).astype(np.int64)
    table = np.zeros(16385)
    table[index] = x  # later x overwrite earlier ones, as in C
    return table


def _pareto_value(i: int) -> int:
    d = 1.0 / math.pow(i / 65536, 1.0 / 3.0)
    d = (d - 1.5) * (4.0 / 3.0) * NETEM_DIST_SCALE
    return int(np.rint(min(d, 32767.0)))


@functools.cache
def generate(name: str) -> np.ndarray:
    """One of iproute2's standard tables, built as iproute2 builds it (once: read-only)."""
    table = _generate(name)
    table.flags.writeable = False
    return table


def _generate(name: str) -> np.ndarray:
    if name == "normal":
        inverse = _normal_inverse()
        values = np.rint(inverse[0:16384:4] * NETEM_DIST_SCALE)
        return np.clip(values, SHRT_MIN, SHRT_MAX).astype(np.int64)
    if name == "pareto":
        return np.array([_pareto_value(i) for i in range(65536, 0, -16)], dtype=np.int64)
    if name == "paretonormal":
        inverse = _normal_inverse()
        out = []
        for i in range(0, 16384, 4):
            normal = int(np.rint(inverse[i] * NETEM_DIST_SCALE))
            value = int((normal + 3 * _pareto_value(65536 - 4 * i)) / 4)  # C's int division
            out.append(min(max(value, SHRT_MIN), SHRT_MAX))
        return np.array(out, dtype=np.int64)
    raise ValueError(f"no definition for {name!r}; generated tables: {', '.join(GENERATED)}")


def find(name: str, directory: str = "") -> Path | None:
    """The file of table `name`: a path as given, else NAME.dist in `directory` or iproute2's."""
    if "/" in name or name.endswith(".dist"):
        return Path(name)
    for d in ([directory] if directory else []) + list(SYSTEM_DIRS):
        path = Path(d) / f"{name}.dist"
        if path.is_file():
            return path
    return None


_FILES = contextvars.ContextVar("dist_tables_files", default=True)


@contextlib.contextmanager
def without_files():
    """Within: no table is read from a file (a running netem reads none); the standard names
    are generated, and any other name is an error."""
    token = _FILES.set(False)
    try:
        yield
    finally:
        _FILES.reset(token)


def load(name: str, directory: str = "") -> np.ndarray:
    """Table `name`, as tc finds it: NAME.dist in `directory` or iproute2's directories (read
    once, from a regular file); failing that, a standard table generated as iproute2 builds it."""
    if not _FILES.get():
        if name in GENERATED:
            return generate(name)
        raise ValueError(f"a running netem reads no file: use {', '.join(GENERATED)}, or name {name} at start-up")
    path = find(name, directory)
    if path is None and name in GENERATED:
        return generate(name)
    if path is None:
        where = ", ".join(([directory] if directory else []) + list(SYSTEM_DIRS))
        raise ValueError(f"no table {name}.dist in {where}")
    try:
        text = read_regular_file(path).decode()
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a text file") from None
    except OSError as e:
        raise ValueError(f"cannot read {path}: {e.strerror or e}") from None
    try:
        return parse(text)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


# maketable: iproute2's netem/maketable.c (from NIST Net), step for step.
TABLESIZE = 16384 // 4
DOMAIN = SHRT_MAX // NETEM_DIST_SCALE + 1
GRANULARITY = 50_000
DISTSIZE = DOMAIN * GRANULARITY * 2
MAX_VALUE = 1e150
"""make_table squares the values: larger ones would overflow (a delay trace is far below)."""


def make_table(values: Sequence[float] | np.ndarray) -> np.ndarray:
    """The 4096-entry table of measured `values` (any unit): normalised by their mean and
    standard deviation, binned, accumulated and inverted, then gaps filled linearly."""
    x = np.asarray(values, dtype=float)
    if len(x) < 2:
        raise ValueError("needs at least two values")
    n = len(x)
    if not (np.all(np.isfinite(x)) and np.max(np.abs(x)) < MAX_VALUE):
        raise ValueError(f"needs finite values under {MAX_VALUE:g} in size")
    mu = float(np.sum(x)) / n
    sigma = math.sqrt(max(float(np.sum(x * x)) - n * mu * mu, 0.0) / (n - 1))
    if not sigma > 0:
        raise ValueError("the values do not vary")
    index = np.rint(((x - mu) / sigma + DOMAIN) * GRANULARITY).astype(np.int64)
    counts = np.bincount(np.clip(index, 0, DISTSIZE - 1), minlength=DISTSIZE)
    cumulative = np.cumsum(counts)
    total = int(cumulative[-1])
    inverse = np.full(TABLESIZE, SHRT_MIN, dtype=np.int64)
    findex = np.arange(DISTSIZE) / GRANULARITY - DOMAIN
    at = np.minimum(np.rint(cumulative / total * TABLESIZE).astype(np.int64), TABLESIZE - 1)
    value = np.clip(np.rint(findex * NETEM_DIST_SCALE).astype(np.int64), SHRT_MIN + 1, SHRT_MAX)
    inverse[at] = value  # in C the last i writing an index wins; numpy's assignment keeps the last too
    return _interpolate(inverse)


def _interpolate(table: np.ndarray) -> np.ndarray:
    out = table.copy()
    last, lasti = SHRT_MIN, -1
    limit = len(out)
    for i in range(limit):
        if out[i] == SHRT_MIN:
            j = i
            while j < limit and out[j] == SHRT_MIN:
                j += 1
            end, span = (out[j], j - lasti) if j < limit else (SHRT_MAX, limit - lasti)
            out[i] = last + int((i - lasti) * (end - last) / span)  # C's int division
        else:
            last, lasti = int(out[i]), i
    return out
