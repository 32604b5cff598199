"""Metrics of a run (SPEC §9), from its per-tick columns and its counts.

All errors are taken after the regulated delay L_c plus `settle_s`:
- transparency: theta_act(k) - theta_ideal(k - L_c), theta_ideal the
  delay-free nominal closed loop under the same reference;
- tracking: theta_act(k) - r(k - L_c);
- MTC: theta_act(k) - theta_model(k).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from common.config import Config
from master.ideal import ideal_trajectory


def error_series(config: Config, master: Mapping[str, np.ndarray],
                 slave: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The three error series over the measured window, and its tick indices."""
    n = min(len(master["r"]), len(slave["theta_act"]))
    L = config.control_ticks
    start = min(n, L + round(config.run.settle_s / config.T))
    r = master["r"][:n]
    theta_act = slave["theta_act"][:n]
    ideal = ideal_trajectory(config, r)
    return {
        "k": np.arange(start, n),
        "transparency": theta_act[start:] - ideal[start - L:n - L],
        "tracking": theta_act[start:] - r[start - L:n - L],
        "mtc": theta_act[start:] - slave["theta_model"][start:n],
        "ideal": ideal,
    }


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if len(x) else 0.0


def _max_abs(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if len(x) else 0.0


def trajectory_metrics(config: Config, master: Mapping[str, np.ndarray],
                       slave: Mapping[str, np.ndarray]) -> dict[str, Any]:
    e = error_series(config, master, slave)
    out: dict[str, Any] = {"measured_ticks": int(len(e["k"]))}
    for name in ("transparency", "tracking", "mtc"):
        out[f"{name}_rms_rad"] = _rms(e[name])
        out[f"{name}_max_rad"] = _max_abs(e[name])
    slave_state, master_state = slave["state"], master["state"]
    out["slave_safe_hold_ticks"] = int(np.sum(slave_state == "SAFE_HOLD"))
    out["master_degraded_ticks"] = int(np.sum(master_state == "DEGRADED"))
    return out


def direction_counts(sent: int, link_stats: Any | None, regulator_stats: Any,
                     rejected: Mapping[str, int]) -> dict[str, Any]:
    """One direction's network and regulator counts, as summary.json has them."""
    reg = regulator_stats
    out: dict[str, Any] = {
        "sent": sent,
        "received": reg.packets + reg.duplicate_packets + sum(rejected.values()),
        "duplicates": reg.duplicate_packets,
        "underruns": reg.underruns,
        "late": reg.late,
        "rescued": reg.rescued,
        "stale": reg.stale,
        "played": reg.played,
        "max_occupancy": reg.max_occupancy,
        "rejected": dict(rejected),
    }
    if link_stats is not None:
        ls = link_stats
        out.update(lost=ls.lost, reordered=ls.reordered, delivered=ls.delivered,
                   duplicated=ls.duplicated, corrupted=ls.corrupted, dropped=ls.dropped,
                   delay_ms={"min": ls.min_delay_ms, "mean": ls.mean_delay_ms,
                             "max": ls.max_delay_ms})
    else:
        out["lost"] = sent - out["received"]
    return out
