"""A fixed-size histogram of non-negative integers, for lateness over runs of any length.

Buckets are log-linear, as in HdrHistogram: values below 2^SUB_BITS are
counted exactly; above, each power of two is split into 2^(SUB_BITS-1)
equal buckets, so a bucket is at most 1/128 (0.8 %) of its value wide.
Percentiles report the upper edge of their bucket, capped at the largest
value seen: they never understate lateness. Memory is a few thousand
counters, whatever is added.
"""

from __future__ import annotations

SUB_BITS = 8
_HALF = 1 << (SUB_BITS - 1)
_EXACT = 1 << SUB_BITS
MAX_BITS = 46
"""Values from 2^46 ns (19.5 h) up share the top bucket."""
BUCKETS = _EXACT + (MAX_BITS - SUB_BITS) * _HALF


def bucket_of(value: int) -> int:
    if value < _EXACT:
        return value
    shift = value.bit_length() - SUB_BITS
    if shift > MAX_BITS - SUB_BITS:
        return BUCKETS - 1
    return _EXACT + (shift - 1) * _HALF + (value >> shift) - _HALF


def upper_edge(bucket: int) -> int:
    """The largest value that falls in `bucket`."""
    if bucket < _EXACT:
        return bucket
    shift, offset = divmod(bucket - _EXACT, _HALF)
    shift += 1
    return ((_HALF + offset + 1) << shift) - 1


class LogHistogram:
    __slots__ = ("count", "counts", "max", "negative", "total")

    def __init__(self) -> None:
        self.counts = [0] * BUCKETS
        self.count = 0
        self.total = 0
        """The exact sum of the values added (for the mean)."""
        self.max = 0
        self.negative = 0
        """Values below 0, counted as 0."""

    def add(self, value: int) -> None:
        if value < 0:
            self.negative += 1
            value = 0
        self.counts[bucket_of(value)] += 1
        self.count += 1
        self.total += value
        if value > self.max:
            self.max = value

    def percentile(self, q: float) -> int:
        """The q-th percentile (0..100), as the upper edge of its bucket; 0 when empty."""
        if not self.count:
            return 0
        rank = max(1, -(-self.count * q // 100))  # the ceil(count q / 100)-th smallest value
        seen = 0
        for bucket, n in enumerate(self.counts):
            seen += n
            if seen >= rank:
                return min(upper_edge(bucket), self.max)
        return self.max

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else 0.0
