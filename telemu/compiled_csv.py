"""CSV text for the compiled engine's columns, as csv.writer would write them, compiled by numba.

Writing floats is most of a virtual run's cost: Python's repr of a double
(David Gay's shortest round-trip digits) takes about 0.5 µs. Here the
digits come from Ryu (U. Adams, "Ryū: fast float-to-string conversion",
PLDI 2018), which finds the same shortest, correctly rounded digits with
64-bit arithmetic and two tables of 128-bit multipliers, and they are laid
out as repr lays them out: exponent notation below 1e-4 and from 1e16 on,
"e-05"-style exponents, ".0" after an integral value. tests/test_compiled.py
holds the result to repr on millions of doubles, and to csv.writer's bytes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import IO, NamedTuple

import numpy as np

from telemu.common.jit import jit
from telemu.common.recording import create_new

POW5_INV_BITCOUNT = 125
POW5_BITCOUNT = 125


def _pow5_tables() -> tuple[np.ndarray, np.ndarray]:
    """Ryu's DOUBLE_POW5_INV_SPLIT and DOUBLE_POW5_SPLIT, from exact integers: for each q, 5^q
    scaled to 125 bits, and 2^(bits(5^q) - 1 + 125) / 5^q rounded up, as (low, high) 64-bit limbs."""
    mask = (1 << 64) - 1
    inverse = np.zeros((342, 2), dtype=np.uint64)
    for q in range(342):
        p = 5 ** q
        v = (1 << (p.bit_length() - 1 + POW5_INV_BITCOUNT)) // p + 1
        inverse[q] = (v & mask, v >> 64)
    power = np.zeros((326, 2), dtype=np.uint64)
    for i in range(326):
        p = 5 ** i
        shift = p.bit_length() - POW5_BITCOUNT
        v = p >> shift if shift >= 0 else p << -shift
        power[i] = (v & mask, v >> 64)
    return inverse, power


POW5_INV_SPLIT, POW5_SPLIT = _pow5_tables()


@jit
def _umul128_high(a, b):
    """The high 64 bits of the 128-bit product of two uint64s, from 32-bit halves."""
    mask = np.uint64(0xFFFFFFFF)
    a_lo, a_hi = a & mask, a >> np.uint64(32)
    b_lo, b_hi = b & mask, b >> np.uint64(32)
    lo_lo = a_lo * b_lo
    hi_lo = a_hi * b_lo
    lo_hi = a_lo * b_hi
    hi_hi = a_hi * b_hi
    cross = (lo_lo >> np.uint64(32)) + (hi_lo & mask) + lo_hi
    return hi_hi + (hi_lo >> np.uint64(32)) + (cross >> np.uint64(32))


@jit
def _mul_shift(m, low, high, j):
    """(m * (high:low)) >> j, for m below 2^55 and 64 < j < 128 (Ryu's mulShift64)."""
    high1 = _umul128_high(m, high)
    low1 = m * high
    high0 = _umul128_high(m, low)
    total = high0 + low1
    if total < high0:
        high1 += np.uint64(1)
    dist = np.uint64(j - 64)
    return (high1 << (np.uint64(64) - dist)) | (total >> dist)


@jit
def _pow5bits(e):
    return ((e * 1217359) >> 19) + 1


@jit
def _log10_pow2(e):
    return (e * 78913) >> 18


@jit
def _log10_pow5(e):
    return (e * 732923) >> 20


@jit
def _pow5_factor(value):
    count = 0
    while value % np.uint64(5) == np.uint64(0):
        value //= np.uint64(5)
        count += 1
    return count


@jit
def shortest(bits, inverse, power):
    """Ryu's d2d for a finite, non-zero double's bits: (digits, exponent), digits * 10^exponent."""
    mantissa = bits & np.uint64((1 << 52) - 1)
    exponent = np.int64((bits >> np.uint64(52)) & np.uint64(0x7FF))
    if exponent == 0:
        e2 = 1 - 1023 - 52 - 2
        m2 = mantissa
    else:
        e2 = exponent - 1023 - 52 - 2
        m2 = (np.uint64(1) << np.uint64(52)) | mantissa
    even = (m2 & np.uint64(1)) == np.uint64(0)
    mv = np.uint64(4) * m2
    mm_shift = np.uint64(1) if (mantissa != np.uint64(0) or exponent <= 1) else np.uint64(0)
    vm_trailing_zeros = False
    vr_trailing_zeros = False
    if e2 >= 0:
        q = _log10_pow2(e2) - (1 if e2 > 3 else 0)
        e10 = q
        k = POW5_INV_BITCOUNT + _pow5bits(q) - 1
        i = -e2 + q + k
        low, high = inverse[q, 0], inverse[q, 1]
        vr = _mul_shift(mv, low, high, i)
        vp = _mul_shift(mv + np.uint64(2), low, high, i)
        vm = _mul_shift(mv - np.uint64(1) - mm_shift, low, high, i)
        if q <= 21:
            if mv % np.uint64(5) == np.uint64(0):
                vr_trailing_zeros = _pow5_factor(mv) >= q
            elif even:
                vm_trailing_zeros = _pow5_factor(mv - np.uint64(1) - mm_shift) >= q
            elif _pow5_factor(mv + np.uint64(2)) >= q:
                vp -= np.uint64(1)
    else:
        q = _log10_pow5(-e2) - (1 if -e2 > 1 else 0)
        e10 = q + e2
        i = -e2 - q
        k = _pow5bits(i) - POW5_BITCOUNT
        j = q - k
        low, high = power[i, 0], power[i, 1]
        vr = _mul_shift(mv, low, high, j)
        vp = _mul_shift(mv + np.uint64(2), low, high, j)
        vm = _mul_shift(mv - np.uint64(1) - mm_shift, low, high, j)
        if q <= 1:
            vr_trailing_zeros = True
            if even:
                vm_trailing_zeros = mm_shift == np.uint64(1)
            else:
                vp -= np.uint64(1)
        elif q < 63:
            vr_trailing_zeros = (mv & ((np.uint64(1) << np.uint64(q)) - np.uint64(1))) == np.uint64(0)
    removed = 0
    last_removed = np.uint64(0)
    ten = np.uint64(10)
    if vm_trailing_zeros or vr_trailing_zeros:
        while vp // ten > vm // ten:
            vm_trailing_zeros = vm_trailing_zeros and vm % ten == np.uint64(0)
            vr_trailing_zeros = vr_trailing_zeros and last_removed == np.uint64(0)
            last_removed = vr % ten
            vr //= ten
            vp //= ten
            vm //= ten
            removed += 1
        if vm_trailing_zeros:
            while vm % ten == np.uint64(0):
                vr_trailing_zeros = vr_trailing_zeros and last_removed == np.uint64(0)
                last_removed = vr % ten
                vr //= ten
                vp //= ten
                vm //= ten
                removed += 1
        if vr_trailing_zeros and last_removed == np.uint64(5) and vr % np.uint64(2) == np.uint64(0):
            last_removed = np.uint64(4)  # exactly half-way: round to even
        up = (vr == vm and (not even or not vm_trailing_zeros)) or last_removed >= np.uint64(5)
        output = vr + (np.uint64(1) if up else np.uint64(0))
    else:
        round_up = False
        hundred = np.uint64(100)
        if vp // hundred > vm // hundred:
            round_up = vr % hundred >= np.uint64(50)
            vr //= hundred
            vp //= hundred
            vm //= hundred
            removed += 2
        while vp // ten > vm // ten:
            round_up = vr % ten >= np.uint64(5)
            vr //= ten
            vp //= ten
            vm //= ten
            removed += 1
        output = vr + (np.uint64(1) if (vr == vm or round_up) else np.uint64(0))
    return output, e10 + removed


@jit
def _put(buf, at, text):
    for c in text:
        buf[at] = c
        at += 1
    return at


@jit
def _digit_count(v):
    n = 1
    while v >= np.uint64(10):
        v //= np.uint64(10)
        n += 1
    return n


@jit
def _put_digits(buf, at, v, n):
    """The n decimal digits of v into buf[at:at + n], written from the right (no scratch array)."""
    for i in range(at + n - 1, at - 1, -1):
        buf[i] = 48 + np.uint8(v % np.uint64(10))
        v //= np.uint64(10)
    return at + n


@jit
def put_float(buf, at, x, bits, inverse, power):
    """repr(x) into buf at `at`, given x's bits (its uint64 view); returns the end."""
    if x != x:
        return _put(buf, at, b"nan")
    if x == np.inf:
        return _put(buf, at, b"inf")
    if x == -np.inf:
        return _put(buf, at, b"-inf")
    if bits >> np.uint64(63):
        buf[at] = 45  # -
        at += 1
    if x == 0.0:
        return _put(buf, at, b"0.0")
    digits, exp10 = shortest(bits, inverse, power)
    n = _digit_count(digits)
    decpt = exp10 + n  # the decimal point after this many digits
    if decpt <= -4 or decpt > 16:  # repr's exponent notation: d.ddde+XX
        _put_digits(buf, at + 1, digits, n)  # then move the first digit before the point
        buf[at] = buf[at + 1]
        if n > 1:
            buf[at + 1] = 46  # .
            at += n + 1
        else:
            at += 1
        e = decpt - 1
        buf[at] = 101  # e
        buf[at + 1] = 45 if e < 0 else 43
        at += 2
        e = -e if e < 0 else e
        if e < 10:
            buf[at] = 48
            at += 1
        return _put_digits(buf, at, np.uint64(e), _digit_count(np.uint64(e)))
    if decpt <= 0:  # 0.000ddd
        buf[at], buf[at + 1] = 48, 46
        at += 2
        for _ in range(-decpt):
            buf[at] = 48
            at += 1
        return _put_digits(buf, at, digits, n)
    if decpt >= n:  # ddd000.0
        at = _put_digits(buf, at, digits, n)
        for _ in range(decpt - n):
            buf[at] = 48
            at += 1
        buf[at], buf[at + 1] = 46, 48
        return at + 2
    # ddd.ddd: all the digits one place on, then the integer part back over the gap
    _put_digits(buf, at + 1, digits, n)
    for i in range(decpt):
        buf[at + i] = buf[at + 1 + i]
    buf[at + decpt] = 46
    return at + n + 1


@jit
def put_int(buf, at, v):
    """str(v) of an int64 into buf; returns the end."""
    if v < 0:
        buf[at] = 45
        at += 1
        if v == np.iinfo(np.int64).min:
            return _put(buf, at, b"9223372036854775808")
        v = -v
    return put_uint(buf, at, np.uint64(v))


@jit
def put_uint(buf, at, v):
    return _put_digits(buf, at, v, _digit_count(v))


FLOAT, INT, UINT, TEXT = 0, 1, 2, 3
"""Column kinds for csv_rows: a double (repr), an int64 (str), a uint64 stored in an int64, a name."""


@jit
def csv_rows(layout, floats, bits, ints, names, name_lengths, inverse, power):
    """The CSV lines of a table's rows, as csv.writer writes them (numbers by repr, "\\r\\n").

    layout[c] = (kind, index): column c is floats[:, index] (FLOAT; bits is floats' uint64 view),
    ints[:, index] (INT, or UINT read as unsigned), or names[ints[:, index]] (TEXT: that name's
    first name_lengths bytes)."""
    n = len(ints)
    width = 2
    for c in range(len(layout)):
        width += 26 if layout[c, 0] <= UINT else name_lengths.max() + 1
    buf = np.empty(n * width, np.uint8)
    at = 0
    for r in range(n):
        for c in range(len(layout)):
            if c > 0:
                buf[at] = 44  # ,
                at += 1
            kind, index = layout[c, 0], layout[c, 1]
            if kind == FLOAT:
                at = put_float(buf, at, floats[r, index], bits[r, index], inverse, power)
            elif kind == INT:
                at = put_int(buf, at, ints[r, index])
            elif kind == UINT:
                at = put_uint(buf, at, np.uint64(ints[r, index]))
            else:
                code = ints[r, index]
                for i in range(name_lengths[code]):
                    buf[at] = names[code, i]
                    at += 1
        buf[at], buf[at + 1] = 13, 10
        at += 2
    return buf[:at]


class Table(NamedTuple):
    """One CSV file's part: its rows as a float and an int matrix, and how columns map to them."""

    layout: list[tuple[int, int]]
    floats: np.ndarray
    ints: np.ndarray
    names: tuple[str, ...] = ("",)


def write_csv(path: Path, columns: Sequence[str], tables: Sequence[Table]) -> None:
    """A new CSV file with a header and `tables`' rows, the bytes csv.writer would write."""
    with create_new(path, binary=True) as f:
        write_rows(f, columns, tables)


def write_rows(f: IO[bytes], columns: Sequence[str], tables: Sequence[Table], chunk: int = 1 << 15) -> None:
    """`write_csv` into the open binary file `f`."""
    f.write((",".join(columns) + "\r\n").encode())
    for table in tables:
        layout = np.array(table.layout, np.int64).reshape(-1, 2)
        names, lengths = names_table(table.names)
        floats = np.ascontiguousarray(table.floats if table.floats.shape[1]
                                      else np.zeros((len(table.ints), 1)))
        bits = floats.view(np.uint64)
        for start in range(0, len(table.ints), chunk):
            stop = start + chunk
            f.write(csv_rows(layout, floats[start:stop], bits[start:stop], table.ints[start:stop],
                             names, lengths, POW5_INV_SPLIT, POW5_SPLIT).data)


def names_table(names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Text values as a byte table for csv_rows."""
    encoded = [n.encode() for n in names]
    table = np.zeros((len(encoded), max(1, *(len(e) for e in encoded))), np.uint8)
    for i, e in enumerate(encoded):
        table[i, :len(e)] = np.frombuffer(e, np.uint8)
    return table, np.array([len(e) for e in encoded], np.int64)


def float_repr(values: np.ndarray) -> list[str]:
    """repr of each double, through the compiled formatter (for tests)."""
    values = np.ascontiguousarray(values, dtype=float)
    bits = values.view(np.uint64)
    out = []
    buf = np.empty(32, np.uint8)
    for i in range(len(values)):
        end = put_float(buf, 0, values[i], bits[i], POW5_INV_SPLIT, POW5_SPLIT)
        out.append(buf[:end].tobytes().decode())
    return out
