"""tc-netem's random arithmetic (Linux net/sched/sch_netem.c), on 32-bit draws (docs/netem.md).

The kernel decides every impairment from a uniform u32: a probability P is
the u32 `rint(P * UINT32_MAX)` (tc's `get_percent`), and an event happens
when `P >= draw`. Correlation is tc's `get_crandom`: with rho the correlation
as a u32, the next draw is

    answer = (value * (2^32 - (rho + 1)) + last * (rho + 1)) >> 32

a weighted mean of a fresh draw and the last answer. That correlates the
*uniform draws*, not the values they pick through a table, and it narrows
their spread (tc-netem's documentation says as much); the numbers are in
docs/netem.md.

The draws here come from the direction's seeded numpy Generator, so a run
repeats exactly; the kernel's own generator (prandom) is a different
stream of the same uniform u32s.
"""

from __future__ import annotations

import numpy as np

UINT32_MAX = (1 << 32) - 1
NETEM_DIST_SCALE = 8192
"""A table entry t stands for t / NETEM_DIST_SCALE standard deviations."""
INT32_MAX = (1 << 31) - 1


def draw_u32(rng: np.random.Generator) -> int:
    """One uniform u32 (the kernel's prandom_u32_state)."""
    return int(rng.integers(0, 1 << 32))


def percent_u32(percent: float) -> int:
    """tc's get_percent: a percentage as the u32 the kernel compares draws with."""
    return int(np.rint(percent / 100.0 * UINT32_MAX))


class CRandom:
    """tc's correlated uniform source (`struct crndstate` and `get_crandom`)."""

    def __init__(self, correlation_pct: float, rng: np.random.Generator):
        self.rho = percent_u32(correlation_pct)
        # init_crandom starts from one random draw; only a correlated source uses it.
        self.last = draw_u32(rng) if self.rho else 0

    def next(self, rng: np.random.Generator) -> int:
        value = draw_u32(rng)
        if self.rho == 0:
            return value
        rho = self.rho + 1
        self.last = (value * ((1 << 32) - rho) + self.last * rho) >> 32
        return self.last


def happens(p_u32: int, source: CRandom, rng: np.random.Generator) -> bool:
    """An event of probability p_u32 (0: never), as `q->x && q->x >= get_crandom(...)`."""
    return p_u32 != 0 and p_u32 >= source.next(rng)


def _c_div(a: int, b: int) -> int:
    """C's integer division: truncated toward zero."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


def _c_mod(a: int, b: int) -> int:
    return a - b * _c_div(a, b)


def tabledist(mu_ns: int, sigma_ns: int, rnd: int, table: np.ndarray | None) -> int:
    """One delay in ns from a u32 draw, as the kernel's tabledist: uniform in [mu - sigma,
    mu + sigma) without a table, else mu + sigma * t / NETEM_DIST_SCALE, rounded its way."""
    if sigma_ns == 0:
        return mu_ns
    if table is None:
        return ((rnd % (2 * sigma_ns)) + mu_ns) - sigma_ns
    t = int(table[rnd % len(table)])
    x = _c_mod(sigma_ns, NETEM_DIST_SCALE) * t
    x += NETEM_DIST_SCALE // 2 if x >= 0 else -(NETEM_DIST_SCALE // 2)
    return _c_div(x, NETEM_DIST_SCALE) + _c_div(sigma_ns, NETEM_DIST_SCALE) * t + mu_ns
