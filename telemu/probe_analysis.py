"""What `telemu probe` measured, sans-I/O: one-way delays both ways corrected by the clock offset,
loss, loss bursts, reordering and duplicates (docs/netem.md, "Measure a link, then emulate it").

The prober sends probe k at t1[k] on its clock; the listener answers each probe it receives with a
reply numbered in the order it sends them, carrying the probe's number, when it received it (t2)
and sent the reply (t3) on its clock, and which of the 64 probes up to it it has received; the
prober stamps the reply's arrival (t4). So the forward delay of a probe is t2 - t1 and the
reverse delay of a reply t4 - t3, each off by the clocks' offset in opposite directions, which the
two directions' floors measure (common/clock_offset.py) and which is taken out.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telemu.common import clock_offset
from telemu.common.endpoint import FLOOR_LIMIT_NS

WINDOW_BITS = 64
"""A reply says which of the 64 probes up to the one it answers the listener has received."""


@dataclass(frozen=True)
class Reply:
    reply_seq: int
    echo: int
    """The probe it answers."""
    t2: int
    t3: int
    t4: int
    window: int
    """Bit i set: probe echo - i was received."""


@dataclass
class Direction:
    """One direction's measurement: delays (ms, offset-corrected) in send order, and the counts."""

    delays_ms: np.ndarray
    sent: int
    lost: int
    unknown: int = 0
    """Sent, but no reply says whether it arrived (the last few, when their replies were lost)."""
    reordered: int = 0
    duplicates: int = 0
    bursts: list[int] = field(default_factory=list)
    """The length of each run of consecutive losses."""

    def loss_interval(self, z: float = 3.29) -> tuple[float, float]:
        """Wilson's interval for the loss rate (z = 3.29: 99.9 %)."""
        n = self.sent - self.unknown
        if n <= 0:
            return (math.nan, math.nan)
        p = self.lost / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        return (max(0.0, centre - half), min(1.0, centre + half))

    def table(self) -> dict[str, Any]:
        d = self.delays_ms
        measured = self.sent - self.unknown
        percentiles = {f"p{q:g}": float(np.percentile(d, q)) for q in (1, 10, 50, 90, 99)} if len(d) else {}
        return {"sent": self.sent, "delivered": len(d), "lost": self.lost, "unknown": self.unknown,
                "loss_rate": self.lost / measured if measured > 0 else None,
                "loss_interval_999": list(self.loss_interval()), "reordered": self.reordered,
                "duplicates": self.duplicates, "loss_bursts": _burst_counts(self.bursts),
                "delay_ms": {"min": float(d.min()), "mean": float(d.mean()), "max": float(d.max()),
                             "std": float(d.std()), **percentiles} if len(d) else None}


def _burst_counts(bursts: list[int]) -> dict[str, int]:
    """How many bursts of each length: {"1": n1, "2": n2, ...}."""
    lengths, counts = np.unique(np.asarray(bursts, dtype=int), return_counts=True)
    return {str(int(k)): int(n) for k, n in zip(lengths, counts, strict=True)}


def bursts_of(lost: np.ndarray) -> list[int]:
    """The lengths of the runs of True in `lost`."""
    padded = np.r_[False, np.asarray(lost, bool), False].astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [int(b - a) for a, b in zip(edges[::2], edges[1::2], strict=True)]


@dataclass
class Measurement:
    forward: Direction
    reverse: Direction
    offset: clock_offset.Estimate | None
    """The listener's clock minus the prober's (the offset of common/clock_offset.py, with the
    prober as the master)."""
    tick_s: float
    """The probes' interval (0: not known, as with ping's output)."""
    source: str = "telemu probe"
    caveat: str = ""
    """What the source could not measure, said with the numbers."""

    def table(self) -> dict[str, Any]:
        o = self.offset
        return {"source": self.source, "caveat": self.caveat or None, "interval_s": self.tick_s or None,
                "clock_offset": None if o is None else {
                    "offset_ms": o.offset_ms, "uncertainty_ms": o.uncertainty_ms, "bound_ms": o.bound_ms},
                "forward": self.forward.table(), "reverse": self.reverse.table()}


def _first_of(replies: list[Reply], number: Callable[[Reply], int]) -> tuple[dict[int, Reply], int, int]:
    """Each number's first reply, and, in the order given, how many came after a higher number
    (reordered) and how many repeated one (duplicates)."""
    first: dict[int, Reply] = {}
    reordered = duplicates = 0
    highest = -1
    for r in replies:
        n = number(r)
        if n in first:
            duplicates += 1
            continue
        first[n] = r
        reordered += n < highest
        highest = max(highest, n)
    return first, reordered, duplicates


def analyse(t1: np.ndarray, replies: list[Reply], tick_s: float) -> Measurement:
    """The measurement from the probes' send times t1 (ns, by number) and the replies as they came.
    A reply whose delays either way lie beyond +-60 s (no clock or network telemu runs on gives
    them) is left out, so no timestamp can move the estimates without bound."""
    sent = len(t1)
    replies = [r for r in replies if not 0 <= r.echo < sent or (abs(r.t2 - int(t1[r.echo])) <= FLOOR_LIMIT_NS
                                                                 and abs(r.t4 - r.t3) <= FLOOR_LIMIT_NS)]
    # The reverse direction: every reply once, by number; arrival order for reordering.
    first, reverse_reordered, reverse_duplicates = _first_of(replies, lambda r: r.reply_seq)
    by_number = [first[n] for n in sorted(first)]
    replies_sent = (by_number[-1].reply_seq + 1) if by_number else 0
    reverse_lost = np.ones(replies_sent, bool)
    reverse_lost[[r.reply_seq for r in by_number]] = False
    # The forward direction: which probes arrived (the replies' windows), the listener's order.
    received = np.zeros(sent, bool)
    known = np.zeros(sent, bool)
    in_range = [r for r in by_number if 0 <= r.echo < sent]
    for r in in_range:
        for i in range(min(WINDOW_BITS, r.echo + 1)):
            known[r.echo - i] = True
            if r.window >> i & 1:
                received[r.echo - i] = True
    answered, forward_reordered, forward_duplicates = _first_of(in_range, lambda r: r.echo)
    echoes = np.array(sorted(answered), dtype=np.int64)
    forward_raw = np.array([answered[k].t2 - t1[k] for k in echoes], dtype=np.int64)
    reverse_raw = np.array([r.t4 - r.t3 for r in by_number], dtype=np.int64)
    # Each second's floor, by the probe's time (a reply's time is its probe's, to within its delay).
    seconds_of = np.array([r.echo for r in by_number], dtype=np.int64)
    offset = clock_offset.over_all(clock_offset.floors(echoes, forward_raw, np.ones(len(echoes), bool), tick_s),
                                   clock_offset.floors(seconds_of, reverse_raw, np.ones(len(by_number), bool), tick_s))
    theta = offset.offset_ms if offset is not None else 0.0
    forward_lost = known & ~received
    forward = Direction(forward_raw / 1e6 - theta, sent, int(forward_lost.sum()), int((~known).sum()),
                        forward_reordered, forward_duplicates, bursts_of(forward_lost[known]))
    reverse = Direction(reverse_raw / 1e6 + theta, replies_sent, int(reverse_lost.sum()), 0, reverse_reordered,
                        reverse_duplicates, bursts_of(reverse_lost))
    return Measurement(forward, reverse, offset, tick_s)


def from_ping(text: str) -> Measurement:
    """A `ping` output's round trips, halved, as both directions' delays (the caveat says what that
    assumes); its icmp_seq gaps as loss, which ping cannot place, so each direction is given
    1 - sqrt(1 - p) of it."""
    seqs, rtts = [], []
    for line in text.splitlines():
        words = dict(w.split("=", 1) for w in line.split() if "=" in w)
        if "icmp_seq" in words and "time" in words:
            try:
                seq, rtt = int(words["icmp_seq"]), float(words["time"])
            except ValueError:
                continue
            if math.isfinite(rtt) and rtt >= 0:
                seqs.append(seq)
                rtts.append(rtt)
    if len(seqs) < 2:
        raise ValueError("holds fewer than two replies (lines with icmp_seq=N and time=MS)")
    order = np.argsort(seqs, kind="stable")
    by_seq, rtt_by_seq = np.asarray(seqs)[order], np.asarray(rtts)[order]
    unique, where = np.unique(by_seq, return_index=True)
    span = int(unique[-1] - unique[0] + 1)
    lost = span - len(unique)
    one_way = rtt_by_seq[where] / 2
    per_direction = 1 - math.sqrt(1 - lost / span)
    d = lambda: Direction(one_way.copy(), span, round(per_direction * span), 0, 0,  # noqa: E731
                          len(by_seq) - len(unique), [])
    return Measurement(d(), d(), None, 0.0, "ping",
                       "ping measures round trips: each direction is given half of each, as if the path were "
                       "symmetric, and each half the loss")


def from_irtt(data: Any) -> Measurement:
    """irtt's JSON (`irtt client -o FILE.json`): its one-way delays (`delay.send`, client to server,
    and `delay.receive`, ns) and its losses by direction (`lost`: true_up, true_down; plain true
    is given to both halves, as ping's), offset-corrected as telemu's own probes are."""
    if not isinstance(data, dict) or not isinstance(data.get("round_trips"), list):
        raise ValueError("is not irtt's JSON: no round_trips list")
    send, receive, seconds = [], [], []
    lost_up = lost_down = lost_either = 0
    n = 0
    for i, rt in enumerate(data["round_trips"]):
        if not isinstance(rt, dict):
            raise ValueError(f"round_trips[{i}] is not an object")
        n += 1
        lost = rt.get("lost")
        if lost == "false":
            delay = rt.get("delay")
            s = delay.get("send") if isinstance(delay, dict) else None
            r = delay.get("receive") if isinstance(delay, dict) else None
            if not all(isinstance(v, int) and not isinstance(v, bool) and abs(v) < 10**13 for v in (s, r)):
                raise ValueError(f"round_trips[{i}].delay has no send and receive in ns")
            send.append(s)
            receive.append(r)
            seconds.append(i)
        elif lost == "true_up":
            lost_up += 1
        elif lost == "true_down":
            lost_down += 1
        elif lost == "true":
            lost_either += 1
        else:
            raise ValueError(f"round_trips[{i}].lost is {lost!r}, not one of irtt's")
    if len(send) < 2:
        raise ValueError("holds fewer than two round trips that were not lost")
    interval_ns = data.get("config", {}).get("interval") if isinstance(data.get("config"), dict) else None
    tick_s = interval_ns / 1e9 if isinstance(interval_ns, int) and interval_ns > 0 else 1.0
    index = np.asarray(seconds, dtype=np.int64)
    everyone = np.ones(len(index), bool)
    offset = clock_offset.over_all(clock_offset.floors(index, np.asarray(send), everyone, tick_s),
                                   clock_offset.floors(index, np.asarray(receive), everyone, tick_s))
    theta = offset.offset_ms if offset is not None else 0.0
    half = lost_either / 2
    forward = Direction(np.asarray(send) / 1e6 - theta, n, lost_up + round(half))
    reverse = Direction(np.asarray(receive) / 1e6 + theta, n - lost_up - lost_either + round(half),
                        lost_down + lost_either - round(half))
    caveat = ("irtt's plain `lost` (it could not tell which way) is split between the directions"
              if lost_either else "")
    return Measurement(forward, reverse, offset, tick_s, "irtt", caveat)
