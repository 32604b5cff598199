"""Metrics of a run (docs/recording.md), from its per-tick columns.

All errors are taken after the regulated delay L_c plus `settle_s` (with the
adaptive regulator, L_c at each tick as the slave's switches made it):
- transparency: theta_act(k) - theta_ideal(k - L_c), theta_ideal the
  delay-free nominal closed loop under the same reference;
- tracking: theta_act(k) - r(k - L_c);
- MTC: theta_act(k) - theta_model(k).

A run too short to have a measured window has no error figures (None, and
`null` in summary.json), never a perfect 0.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from telemu.config import Config
from telemu.master.ideal import ideal_trajectory

ERRORS = ("transparency", "tracking", "mtc")
MASTER_COLUMNS = ("r", "state")
SLAVE_COLUMNS = ("theta_act", "theta_model", "state")
"""The columns the metrics read: all that `report` and `summary` need from the CSVs."""
CONTACT_COLUMNS = ("t", "omega_act", "contact_Nm", "penetration_rad", "in_contact")
"""What the contact metrics read besides, when the slave has a wall."""


def slave_columns(config: Config) -> tuple[str, ...]:
    """The slave's columns the metrics of `config`'s run read."""
    return SLAVE_COLUMNS + (CONTACT_COLUMNS if config.slave.wall is not None else ())


def control_delays(config: Config, adaptive: Mapping[str, Any] | None, n: int) -> np.ndarray | None:
    """L_c at each of n ticks as the slave's switches made it (summary.json's "adaptive"), or None
    when it is fixed."""
    if not isinstance(adaptive, Mapping) or not isinstance(adaptive.get("slave"), Mapping):
        return None
    return scheduled_delays(config.control_ticks, adaptive["slave"].get("switches", []), n)


def scheduled_delays(base: int, switches: list[Mapping[str, int]], n: int) -> np.ndarray:
    """A receiver's delay at each of n ticks, from `base` and its switches. A raise by d holds the
    last value for d ticks, so over them the delay grows by one a tick (common/adaptive.py)."""
    delays = np.full(n, base, dtype=np.int64)
    for switch in switches if isinstance(switches, list) else []:
        try:  # a run directory is a file like any other: a damaged record is skipped, not trusted
            at, delay = int(switch["applied"]), int(switch["delay"])
        except (KeyError, TypeError, ValueError):
            continue
        if not (0 <= at < n and 0 <= delay <= n):
            continue
        before = int(delays[at - 1]) if at else base
        delays[at:] = delay
        if delay > before:
            ramp = np.arange(before + 1, delay)
            delays[at:at + len(ramp)] = ramp[:n - at]
    return delays


def measured_from(config: Config) -> int:
    """The first measured tick: L_c + settle_s / T."""
    return config.control_ticks + round(config.run.settle_s / config.T)


def delayed(x: np.ndarray, start: int, n: int, L: int, delays: np.ndarray | None = None) -> np.ndarray:
    """x(k - L_c) for k in [start, n), x(j < 0) = x(0): L_c = L, or as it was at each tick when
    `delays` says (control_delays; a record shorter than the rows holds its last L)."""
    if delays is None and start >= L:
        return x[start - L:n - L]
    k = np.arange(start, n)
    if delays is None:
        return x[np.maximum(k - L, 0)]
    own = delays[start:n]
    if len(own) < n - start:
        own = np.concatenate([own, np.full(n - start - len(own), delays[-1] if len(delays) else L)])
    return x[np.maximum(k - own, 0)]


def error_series(config: Config, master: Mapping[str, np.ndarray],
                 slave: Mapping[str, np.ndarray], delays: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The three error series over the measured window, and its tick indices; `delays` is L_c at
    each tick when the regulator is adaptive (control_delays)."""
    n = min(len(master["r"]), len(slave["theta_act"]))
    L = config.control_ticks
    start = min(n, measured_from(config))
    r = master["r"][:n]
    theta_act = slave["theta_act"][:n]
    ideal = ideal_trajectory(config.master_setup, r)
    return {
        "k": np.arange(start, n),
        "transparency": theta_act[start:] - delayed(ideal, start, n, L, delays),
        "tracking": theta_act[start:] - delayed(r, start, n, L, delays),
        "mtc": theta_act[start:] - slave["theta_model"][start:n],
        "ideal": ideal,
    }


def rms(x: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(x * x))) if len(x) else None


def max_abs(x: np.ndarray) -> float | None:
    return float(np.max(np.abs(x))) if len(x) else None


def trajectory_metrics(config: Config, master: Mapping[str, np.ndarray],
                       slave: Mapping[str, np.ndarray], ideal: np.ndarray | None = None,
                       delays: np.ndarray | None = None) -> dict[str, Any]:
    # The same figures as error_series gives, one error at a time: an hour of them is 29 MB each.
    n = min(len(master["r"]), len(slave["theta_act"]))
    L = config.control_ticks
    start = min(n, measured_from(config))
    theta_act = slave["theta_act"][start:n]
    out: dict[str, Any] = {"measured_ticks": n - start, "measured_from_s": measured_from(config) * config.T}
    full_ideal = (lambda: ideal[:n]) if ideal is not None else lambda: ideal_trajectory(config.master_setup,
                                                                                          master["r"][:n])
    against = {"transparency": lambda: delayed(full_ideal(), start, n, L, delays),
               "tracking": lambda: delayed(master["r"], start, n, L, delays),
               "mtc": lambda: slave["theta_model"][start:n]}
    for name in ERRORS:
        e = theta_act - against[name]()
        out[f"{name}_rms_rad"] = rms(e)
        out[f"{name}_max_rad"] = max_abs(e)
        del e
    out["slave_safe_hold_ticks"] = int(np.sum(slave["state"] == "SAFE_HOLD"))
    out["master_degraded_ticks"] = int(np.sum(master["state"] == "DEGRADED"))
    if config.slave.wall is not None:
        out["contact"] = contact_metrics(config, slave, n)
    return out


def contact_metrics(config: Config, slave: Mapping[str, np.ndarray], n: int) -> dict[str, Any]:
    """What the arm did to its wall (docs/contact.md), over the whole run, from the tick-start
    values of slave.csv: peak and RMS torque (RMS over the ticks in contact), deepest
    penetration, contacts and bounces (a bounce: the arm leaves the wall and touches it again),
    when it first touched and from when it stayed on the wall to the end (null if it did not end
    on it), and the work it did on the wall, sum of T_w omega T (J, from tick-start values: the
    rectangle rule at the tick)."""
    torque = slave["contact_Nm"][:n]
    touching = slave["in_contact"][:n] > 0
    onsets = np.flatnonzero(touching & ~np.concatenate(([False], touching[:-1])))
    contacts = len(onsets)
    t = slave["t"][:n]
    pressed = torque[touching]
    return {
        "peak_Nm": max_abs(torque) if contacts else 0.0,
        "rms_in_contact_Nm": rms(pressed) if contacts else None,
        "max_penetration_rad": float(np.max(slave["penetration_rad"][:n])) if n else 0.0,
        "contacts": contacts,
        "bounces": max(0, contacts - 1),
        "ticks_in_contact": int(np.sum(touching)),
        "first_contact_s": float(t[onsets[0]]) if contacts else None,
        "on_wall_from_s": float(t[onsets[-1]]) if contacts and touching[-1] else None,
        "energy_J": float(np.sum(torque * slave["omega_act"][:n]) * config.T),
    }
