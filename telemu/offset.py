"""The clock offset of a recorded run, from its arrival logs (common/clock_offset.py): clock_offset.csv,
summary.json's `clock_offset`, and `telemu offset` for runs whose processes wrote apart (several hosts).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from telemu.common import clock_offset
from telemu.common import recording as rec
from telemu.common.endpoint import DELIVERED

CLOCK_OFFSET_CSV = "clock_offset.csv"
COLUMNS = clock_offset.COLUMNS
ARRIVAL_COLUMNS = ("tick", "status", "delay_ns")


def floors_of(run_dir: Path, side: str, tick_s: float) -> tuple[dict[int, float], float]:
    """The per-second floors (ms) of what `side` ("master" or "slave") received, and its largest
    delay (ms; nan if none), from its arrival log in run_dir. Raises BadRunFile."""
    log = rec.read_columns(rec.run_file(run_dir, rec.ARRIVALS[side]), ARRIVAL_COLUMNS)
    delivered = np.isin(log["status"].astype(str), list(DELIVERED))
    delays = log["delay_ns"][delivered]
    largest = float(delays.max()) / 1e6 if len(delays) else float("nan")
    return clock_offset.floors(log["tick"], log["delay_ns"], delivered, tick_s), largest


def analyse(master_dir: Path, slave_dir: Path, tick_s: float, control_budget_ms: float,
            feedback_budget_ms: float) -> tuple[list[clock_offset.Estimate], dict[str, Any] | None]:
    """Each second's estimate (over the WINDOW_S before it), and the record for summary.json: the
    whole run's estimate, each direction's margin and what the offset takes of it, and the warning
    if there is one; None where the logs hold too little. Raises BadRunFile."""
    control, control_max = floors_of(slave_dir, "slave", tick_s)
    feedback, feedback_max = floors_of(master_dir, "master", tick_s)
    rows = clock_offset.per_second(control, feedback)
    whole = clock_offset.over_all(control, feedback)
    if whole is None:
        return rows, None
    found = clock_offset.margins(whole, control_max, feedback_max, control_budget_ms, feedback_budget_ms)
    netem = netem_offset(master_dir, slave_dir, tick_s, whole.offset_ms)
    return rows, {
        "offset_ms": whole.offset_ms, "uncertainty_ms": whole.uncertainty_ms, "bound_ms": whole.bound_ms,
        "control_floor_ms": whole.control_floor_ms, "feedback_floor_ms": whole.feedback_floor_ms,
        "seconds": len(set(control) & set(feedback)), "window_s": clock_offset.WINDOW_S,
        "margins_ms": {m.direction: {"margin": m.margin_ms, "taken": m.taken_ms} for m in found},
        "warning": clock_offset.warning(whole, found, tick_s * 1e3),
        "netem": netem,
    }


def netem_offset(master_dir: Path, slave_dir: Path, tick_s: float, slave_ms: float) -> dict[str, float] | None:
    """netem's clock minus the master's, bracketed by the control direction's two hops, when netem's
    fates (netem.csv) lie beside the master's files: a packet's arrival at netem minus its send
    (the master's tick plus its lateness) is the first hop's delay plus netem's offset, and its
    arrival at the slave minus its release by netem is the second hop's plus the slave's offset
    minus netem's; neither delay is negative, so netem's offset lies in [slave's - the second's
    floor, the first's floor]. The midpoint, and half the bracket as its uncertainty; None
    without netem.csv."""
    path = rec.run_file(master_dir, rec.NETEM)
    if not path.is_file():
        return None
    fates = rec.read_columns(path, ("direction", "seq", "arrival_ns", "released_ns", "outcome"))
    master = rec.read_columns(rec.run_file(master_dir, rec.MASTER), ("k", rec.LATENESS_COLUMN))
    slave = rec.read_columns(rec.run_file(slave_dir, rec.ARRIVALS["slave"]), ("seq", "status", "delay_ns"))
    sent_ns = master["k"] * round(tick_s * 1e9) + master[rec.LATENESS_COLUMN] * 1e3
    out = (fates["direction"].astype(str) == "master_to_slave") & (fates["outcome"].astype(str) == "delivered")
    seq, arrival, released = fates["seq"][out].astype(np.int64), fates["arrival_ns"][out], fates["released_ns"][out]
    known = (seq >= 0) & (seq < len(sent_ns))
    if not np.any(known):
        return None
    first_hop = float(np.min(arrival[known] - sent_ns[seq[known]])) / 1e6
    release_of = dict(zip(seq[known].tolist(), released[known].tolist(), strict=True))
    ok = slave["status"].astype(str) == "ok"
    pairs = [(int(k), d) for k, d in zip(slave["seq"][ok], slave["delay_ns"][ok], strict=True) if int(k) in release_of]
    if not pairs:
        return None
    second_hop = min(sent_ns[k] + d - release_of[k] for k, d in pairs) / 1e6
    low, high = slave_ms - second_hop, first_hop
    return {"offset_ms": (low + high) / 2, "uncertainty_ms": abs(high - low) / 2, "low_ms": low, "high_ms": high}


def write_csv(run_dir: Path, rows: list[clock_offset.Estimate]) -> None:
    """clock_offset.csv: one estimate per second."""
    lines = [",".join(clock_offset.COLUMNS) + "\r\n"] + [rec.row_format(e.row()) % e.row() for e in rows]
    rec.write_atomic(run_dir / CLOCK_OFFSET_CSV, "".join(lines).encode())
