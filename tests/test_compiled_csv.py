"""The compiled CSV writer against Python's repr and csv.writer (telemu/compiled_csv.py)."""

from __future__ import annotations

import csv
import io
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("numba")

from telemu import compiled_csv
from telemu.compiled_csv import FLOAT, INT, TEXT, UINT, Table, float_repr, write_csv

EDGES = [0.0, -0.0, 0.5, 1.0, 0.1, 0.2, 0.1 + 0.2, 1e-4, 1e-5, 9.999999999999999e-5, 1e15, 1e16, 1e17,
         9999999999999998.0, 2.0 ** 53, 2.0 ** 53 + 2, 2.0 ** 60, 5e-324, 2.2250738585072014e-308,
         2.225073858507201e-308, 1.7976931348623157e308, 1e22, 1e23, 123456789012345678.0, -1.5e-300,
         math.pi, -math.e, math.nan, math.inf, -math.inf]


def test_the_edges_of_repr():
    assert float_repr(np.array(EDGES)) == [repr(x) for x in EDGES]


def test_every_power_of_two_and_many_decimals():
    values = np.concatenate([np.ldexp(1.0, np.arange(-1074, 1024)), np.arange(-4000, 4000) / 8.0,
                             np.arange(1, 20000) * 1e-3, np.arange(1, 20000) / 1024.0])
    assert float_repr(values) == [repr(float(x)) for x in values]


@pytest.mark.slow
def test_a_million_random_bit_patterns():
    """Every exponent and mantissa, subnormals included: the shortest round-trip digits, as repr."""
    rng = np.random.default_rng(20261215)
    values = rng.integers(0, 2 ** 64, size=1_000_000, dtype=np.uint64).view(np.float64)
    values = values[np.isfinite(values)]
    got = float_repr(values)
    want = [repr(x) for x in values.tolist()]
    bad = [(w, g) for w, g in zip(want, got, strict=True) if w != g]
    assert not bad, bad[:5]


@settings(max_examples=3000, deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False))
def test_any_double_round_trips_as_repr(x):
    [text] = float_repr(np.array([x]))
    assert text == repr(x)
    assert struct.pack("<d", float(text)) == struct.pack("<d", x)


def test_a_table_is_what_csv_writer_writes(tmp_path):
    rng = np.random.default_rng(3)
    n = 70_000  # more than one chunk
    floats = rng.normal(size=(n, 2)) * 10.0 ** rng.integers(-8, 8, size=(n, 2))
    ints = np.column_stack([np.arange(n), rng.integers(-2 ** 63, 2 ** 63, size=n, dtype=np.int64),
                            rng.integers(0, 2, size=n)])
    layout = [(INT, 0), (FLOAT, 1), (TEXT, 2), (UINT, 1), (FLOAT, 0), (INT, 1)]
    names = ("RUNNING", "SAFE_HOLD")
    write_csv(tmp_path / "t.csv", ["k", "a", "state", "u", "b", "i"], [Table(layout, floats, ints, names)])
    expected = io.StringIO(newline="")
    writer = csv.writer(expected)
    writer.writerow(["k", "a", "state", "u", "b", "i"])
    for r in range(n):
        writer.writerow([int(ints[r, 0]), float(floats[r, 1]), names[ints[r, 2]],
                         int(ints[r, 1]) % 2 ** 64, float(floats[r, 0]), int(ints[r, 1])])
    assert (tmp_path / "t.csv").read_bytes() == expected.getvalue().encode()


def test_the_multiplier_tables_begin_as_ryu_s():
    """Golden entries of Ryu's DOUBLE_POW5_SPLIT and DOUBLE_POW5_INV_SPLIT (d2s_full_table.h)."""
    assert compiled_csv.POW5_SPLIT[0].tolist() == [0, 1152921504606846976]
    assert compiled_csv.POW5_SPLIT[1].tolist() == [0, 1441151880758558720]
    assert compiled_csv.POW5_INV_SPLIT[0].tolist() == [1, 2305843009213693952]
    assert compiled_csv.POW5_INV_SPLIT[1].tolist() == [11068046444225730970, 1844674407370955161]
