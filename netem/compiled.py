"""netem's packet path, compiled by numba: one direction of netem/link.py and its models.

Shared by the virtual-time kernel (telemu/compiled_kernel.py) and netem's
compiled real-time loop (netem/compiled_loop.py). Every draw comes from the
link's own numpy Generator in the order Link.submit makes it, and every
float operation is written in the link's order, so the schedule is the
link's bit for bit (tests/test_compiled.py, tests/test_compiled_loop.py).

State is in arrays: `li` the link's int counters (L_*), `lf` its floats
(F_*), a heap of (release, order, copy), `copies` a ring of what each
queued copy is [n, seq, arrival, outcome, flipped bit or -1], and `fates`
the rows of netem.csv decided so far.
"""

from __future__ import annotations

import heapq
import math
from typing import NamedTuple

import numpy as np

from telemu.common.jit import jit
from telemu.netem.config import LinkConfig
from telemu.netem.link import OUTCOMES  # noqa: F401  (their numbering, read through this module)
from telemu.netem.models import (
    MAX_DELAY_MS,
    BernoulliLoss,
    ConstantDelay,
    GilbertElliottLoss,
    NormalDelay,
    ParetoDelay,
    TraceDelay,
    UniformDelay,
)

# Fate outcomes (netem/link.py's Outcome), as the compiled engines number them.
DELIVERED, EXTRA_COPY, CORRUPTED, LOST, DROPPED = 0, 1, 2, 3, 4
# Link counters.
L_COUNT, L_ORDER, L_LAST_SCHED, L_NEWEST_REL, L_FREE_NS, L_RECEIVED, L_DELIVERED, L_LOST = 0, 1, 2, 3, 4, 5, 6, 7
L_DUPLICATED, L_CORRUPTED, L_DROPPED, L_REORDERED, L_BAD, L_TRACE_AT, L_HAS_LAST, L_BN_HEAD, L_BN_LEN, L_NFATES = \
    8, 9, 10, 11, 12, 13, 14, 15, 16, 17
L_NCOPIES, L_SIZE = 18, 19
# Link floats.
F_LAST_DELAY_S, F_LAST_MS, F_MIN_MS, F_MAX_MS, F_SUM_MS, F_SIZE = 0, 1, 2, 3, 4, 5



class LinkParams(NamedTuple):
    delay_kind: int
    d0: float
    d1: float
    d2: float
    max_delay_ms: float
    trace: np.ndarray
    loss_kind: int
    p: float
    r: float
    h: float
    k: float
    duplicate: float
    corrupt: float
    rate_kbps: float
    queue_limit: int
    fifo: bool
    rho: float


def not_compiled(direction: str, cfg: LinkConfig) -> str | None:
    """What of a direction's config has no compiled path ("netem.<direction> has tc semantics", ...),
    or None: the compiled engines run it exactly as netem/link.py does."""
    if cfg.semantics != "telemu":
        return f"netem.{direction} has tc semantics"
    if cfg.delay_drift:
        return f"netem.{direction}.delay_drift"
    try:
        link_params(cfg)
    except ValueError as e:
        return f"netem.{direction}: {e}"
    return None


def link_params(cfg: LinkConfig) -> LinkParams:
    """A link's config as the compiled path takes it; ValueError for a model it has no kernel for."""
    d, loss = cfg.delay, cfg.loss
    trace = np.zeros(1)
    if isinstance(d, ConstantDelay):
        kind, d0, d1, d2 = 0, d.delay_ms, 0.0, 0.0
    elif isinstance(d, UniformDelay):
        kind, d0, d1, d2 = 1, d.min_ms, d.max_ms, 0.0
    elif isinstance(d, NormalDelay):
        kind, d0, d1, d2 = 2, d.mean_ms, d.std_ms, 0.0
    elif isinstance(d, ParetoDelay):
        kind, d0, d1, d2 = 3, d.scale_ms, d.shape, d.max_ms
    elif isinstance(d, TraceDelay):
        kind, d0, d1, d2 = 4, 0.0, 0.0, 0.0
        trace = np.array(d.values_ms, dtype=float)
    else:
        raise ValueError(f"no kernel for the delay model {d.kind!r}")
    if isinstance(loss, BernoulliLoss):
        loss_kind, p, r, h, k = 0, loss.p, 0.0, 0.0, 1.0
    elif isinstance(loss, GilbertElliottLoss):
        loss_kind, p, r, h, k = 1, loss.p, loss.r, loss.h, loss.k
    else:
        raise ValueError(f"no kernel for the loss model {loss.kind!r}")
    return LinkParams(kind, d0, d1, d2, MAX_DELAY_MS, trace, loss_kind, p, r, h, k, cfg.duplicate,
                      cfg.corrupt, cfg.rate_kbps, cfg.queue_limit, cfg.reorder == "fifo",
                      cfg.delay_correlation)


@jit
def py_round(x):
    """Python's round(x) for a float: half to even."""
    r = math.floor(x)
    diff = x - r
    if diff > 0.5 or (diff == 0.5 and r % 2.0 == 1.0):
        r += 1.0
    return np.int64(r)


@jit
def lost(rng, lp, li):
    """LossModel.lost; li[L_BAD] is Gilbert-Elliott's state."""
    if lp.loss_kind == 0:
        return rng.random() < lp.p
    if li[L_BAD]:
        li[L_BAD] = 1 if rng.random() >= lp.r else 0
    else:
        li[L_BAD] = 1 if rng.random() < lp.p else 0
    return rng.random() >= (lp.h if li[L_BAD] else lp.k)


@jit
def delay_s(rng, lp, li, lf):
    """DelayModel.sample, then the correlation of Link._next_delay_s."""
    kind = lp.delay_kind
    if kind == 0:
        d = lp.d0 / 1000.0
    elif kind == 1:
        d = (lp.d0 + (lp.d1 - lp.d0) * rng.random()) / 1000.0
    elif kind == 2:
        while True:
            x = rng.normal(lp.d0, lp.d1)
            if x >= 0:
                d = min(x, lp.max_delay_ms) / 1000.0
                break
    elif kind == 3:
        x = lp.d0 * min((1.0 - rng.random()) ** (-1.0 / lp.d1), lp.max_delay_ms / lp.d0)
        cap = lp.d2 if lp.d2 != 0.0 else lp.max_delay_ms
        d = min(x, cap) / 1000.0
    else:
        d = lp.trace[li[L_TRACE_AT]] / 1000.0
        li[L_TRACE_AT] = (li[L_TRACE_AT] + 1) % len(lp.trace)
    rho = lp.rho
    if rho != 0.0 and li[L_HAS_LAST]:
        d = rho * lf[F_LAST_DELAY_S] + (1.0 - rho) * d
    lf[F_LAST_DELAY_S] = d
    li[L_HAS_LAST] = 1
    return d


@jit
def through_bottleneck(lp, li, bottleneck, size, now):
    """Link._through_bottleneck: when the packet leaves, or -1 if the queue is full."""
    while li[L_BN_LEN] > 0 and bottleneck[li[L_BN_HEAD]] <= now:
        li[L_BN_HEAD] = (li[L_BN_HEAD] + 1) % len(bottleneck)
        li[L_BN_LEN] -= 1
    if li[L_BN_LEN] >= lp.queue_limit:
        return -1
    start = max(now, li[L_FREE_NS])
    li[L_FREE_NS] = start + py_round(size * 8 / (lp.rate_kbps * 1e3) * 1e9)
    bottleneck[(li[L_BN_HEAD] + li[L_BN_LEN]) % len(bottleneck)] = li[L_FREE_NS]
    li[L_BN_LEN] += 1
    return li[L_FREE_NS]


@jit
def fate(fates, li, n, seq, arrival, scheduled, released, outcome):
    i = li[L_NFATES]
    fates[i, 0], fates[i, 1], fates[i, 2], fates[i, 3], fates[i, 4], fates[i, 5] = \
        n, seq, arrival, scheduled, released, outcome
    li[L_NFATES] = i + 1


@jit
def submit(rng, lp, li, lf, heap, copies, bottleneck, fates, seq, size, now, max_in_flight):
    """Link.submit of the datagram of `seq` (`size` bytes) at `now`."""
    n = li[L_COUNT]
    li[L_COUNT] += 1
    li[L_RECEIVED] += 1
    if lost(rng, lp, li):
        li[L_LOST] += 1
        fate(fates, li, n, seq, now, -1, -1, LOST)
        return
    extra = lp.duplicate != 0.0 and rng.random() < lp.duplicate
    for c in range(2 if extra else 1):
        outcome = EXTRA_COPY if c == 1 else DELIVERED
        if c == 1:
            li[L_DUPLICATED] += 1
        bit = -1
        if lp.corrupt != 0.0 and rng.random() < lp.corrupt:
            bit = rng.integers(0, size * 8)
            outcome = CORRUPTED
            li[L_CORRUPTED] += 1
        if len(heap) >= max_in_flight:
            departs = -1
        elif lp.rate_kbps != 0.0:
            departs = through_bottleneck(lp, li, bottleneck, size, now)
        else:
            departs = now
        if departs == -1:
            li[L_DROPPED] += 1
            fate(fates, li, n, seq, now, -1, -1, DROPPED)
            continue
        release = departs + py_round(delay_s(rng, lp, li, lf) * 1e9)
        if lp.fifo and release < li[L_LAST_SCHED]:
            release = li[L_LAST_SCHED]
        li[L_LAST_SCHED] = max(li[L_LAST_SCHED], release)
        li[L_ORDER] += 1
        i = li[L_NCOPIES] % len(copies)  # a ring: the caller keeps what is queued from wrapping
        li[L_NCOPIES] += 1
        copies[i, 0], copies[i, 1], copies[i, 2], copies[i, 3], copies[i, 4] = n, seq, now, outcome, bit
        heapq.heappush(heap, (release, li[L_ORDER], i))


@jit
def release_due(li, lf, heap, copies, fates, now, out):
    """Link.release_due: the copies due by `now`, into `out`; returns how many."""
    m = 0
    while len(heap) > 0 and heap[0][0] <= now:
        release, _, i = heapq.heappop(heap)
        n, seq, arrival, outcome = copies[i, 0], copies[i, 1], copies[i, 2], copies[i, 3]
        out[m] = i
        m += 1
        if n < li[L_NEWEST_REL]:
            li[L_REORDERED] += 1
        else:
            li[L_NEWEST_REL] = n
        delay_ms = (now - arrival) / 1e6
        li[L_DELIVERED] += 1
        lf[F_LAST_MS] = delay_ms
        lf[F_SUM_MS] += delay_ms
        if li[L_DELIVERED] == 1 or delay_ms < lf[F_MIN_MS]:
            lf[F_MIN_MS] = delay_ms
        if delay_ms > lf[F_MAX_MS]:
            lf[F_MAX_MS] = delay_ms
        fate(fates, li, n, seq, arrival, release, now, outcome)
    return m
