"""Metrics of a run (docs/recording.md), from its per-tick columns.

All errors are taken after the regulated delay L_c plus `settle_s`:
- transparency: theta_act(k) - theta_ideal(k - L_c), theta_ideal the
  delay-free nominal closed loop under the same reference;
- tracking: theta_act(k) - r(k - L_c);
- MTC: theta_act(k) - theta_model(k).

A run too short to have a measured window has no error figures (None, and
`null` in summary.json), never a perfect 0.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from master.ideal import ideal_trajectory
from telemu.config import Config

ERRORS = ("transparency", "tracking", "mtc")
MASTER_COLUMNS = ("r", "state")
SLAVE_COLUMNS = ("theta_act", "theta_model", "state")
"""The columns the metrics read: all that `report` and `summary` need from the CSVs."""


def measured_from(config: Config) -> int:
    """The first measured tick: L_c + settle_s / T."""
    return config.control_ticks + round(config.run.settle_s / config.T)


def error_series(config: Config, master: Mapping[str, np.ndarray],
                 slave: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The three error series over the measured window, and its tick indices."""
    n = min(len(master["r"]), len(slave["theta_act"]))
    L = config.control_ticks
    start = min(n, measured_from(config))
    r = master["r"][:n]
    theta_act = slave["theta_act"][:n]
    ideal = ideal_trajectory(config.master_setup, r)
    return {
        "k": np.arange(start, n),
        "transparency": theta_act[start:] - ideal[start - L:n - L],
        "tracking": theta_act[start:] - r[start - L:n - L],
        "mtc": theta_act[start:] - slave["theta_model"][start:n],
        "ideal": ideal,
    }


def rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x * x))) if len(x) else None


def max_abs(x: np.ndarray) -> float | None:
    return float(np.max(np.abs(x))) if len(x) else None


def trajectory_metrics(config: Config, master: Mapping[str, np.ndarray],
                       slave: Mapping[str, np.ndarray], ideal: np.ndarray | None = None) -> dict[str, Any]:
    # The same figures as error_series gives, one error at a time: an hour of them is 29 MB each.
    n = min(len(master["r"]), len(slave["theta_act"]))
    L = config.control_ticks
    start = min(n, measured_from(config))
    theta_act = slave["theta_act"][start:n]
    out: dict[str, Any] = {"measured_ticks": n - start, "measured_from_s": measured_from(config) * config.T}
    full_ideal = (lambda: ideal[:n]) if ideal is not None else lambda: ideal_trajectory(config.master_setup,
                                                                                          master["r"][:n])
    against = {"transparency": lambda: full_ideal()[start - L:n - L],
               "tracking": lambda: master["r"][start - L:n - L],
               "mtc": lambda: slave["theta_model"][start:n]}
    for name in ERRORS:
        e = theta_act - against[name]()
        out[f"{name}_rms_rad"] = rms(e)
        out[f"{name}_max_rad"] = max_abs(e)
        del e
    out["slave_safe_hold_ticks"] = int(np.sum(slave["state"] == "SAFE_HOLD"))
    out["master_degraded_ticks"] = int(np.sum(master["state"] == "DEGRADED"))
    return out
