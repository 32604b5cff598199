"""Is a run stable? A verdict from its arm angle and tracking error, so that sweeps count an
unstable run apart instead of averaging it in (docs/experiments.md).

A run is unstable when any of these holds:

- an angle is not finite;
- |theta_act| exceeds THETA_BOUND_RAD: the paper's references move the
  joint within 1 rad, so an arm 50 rad away is not under control;
- the tracking error theta_act(k) - r(k - L_c) grows the way an unstable
  loop's does: over the last three fifths of the run, its RMS rises by at
  least GROWTH from each fifth to the next, and ends above MIN_GROWTH_RAD.
  A stable loop's error rises and falls with the reference; it does not
  keep doubling;
- the arm no longer tracks at all: the tracking error's RMS over the last
  fifth exceeds NOT_TRACKING times the reference's peak (at least 1 rad).
  This is how an unstable loop shows once the current limit has turned its
  growth into a limit cycle;
- the master's command sits at the current limit for more than SATURATED
  of the last fifth: a loop held only by that limit, chattering (a stable
  preset's command is at its limit 0 % of that time, an unstable one's
  75-99 %).

A run with fewer than GROWTH_MIN_TICKS measured ticks is judged only by the
first two rules.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from telemu.metrics import delayed

THETA_BOUND_RAD = 50.0
GROWTH = 2.0
MIN_GROWTH_RAD = 0.05
GROWTH_MIN_TICKS = 500
NOT_TRACKING = 5.0
SATURATED = 0.5


def verdict(theta_act: np.ndarray, r: np.ndarray, control_ticks: int, u: np.ndarray | None = None,
            limit: float = 0.0, delays: np.ndarray | None = None) -> str:
    """"" if the run is stable, else why not (one short phrase). `u` is the master's command and
    `limit` its current limit, A; `delays` is L_c at each tick when the adaptive regulator moved
    it (telemu/metrics.py: control_delays), so that the error is against r as delayed then."""
    theta = np.asarray(theta_act, dtype=float)
    if not np.all(np.isfinite(theta)):
        return "non-finite angle"
    if len(theta) and np.max(np.abs(theta)) > THETA_BOUND_RAD:
        return f"|theta_act| reached {np.max(np.abs(theta)):.3g} rad"
    n = min(len(theta), len(r))
    if n - control_ticks < GROWTH_MIN_TICKS:
        return ""
    error = theta[control_ticks:n] - delayed(np.asarray(r, dtype=float), control_ticks, n, control_ticks, delays)
    fifth = len(error) // 5
    rms = [float(np.sqrt(np.mean(error[len(error) - (i + 1) * fifth:len(error) - i * fifth] ** 2)))
           for i in (2, 1, 0)]
    if rms[2] > MIN_GROWTH_RAD and rms[1] >= GROWTH * rms[0] and rms[2] >= GROWTH * rms[1]:
        return f"tracking error growing (RMS {rms[0]:.3g} -> {rms[1]:.3g} -> {rms[2]:.3g} rad)"
    scale = max(1.0, float(np.max(np.abs(r[:n]))))
    if rms[2] > NOT_TRACKING * scale:
        return f"not tracking (error RMS {rms[2]:.3g} rad over the last fifth)"
    if u is not None and limit > 0:
        held = float(np.mean(np.abs(np.asarray(u)[-fifth:]) >= limit * (1 - 1e-9)))
        if held > SATURATED:
            return f"held at the current limit ({100 * held:.0f} % of the last fifth)"
    return ""


def trace_digest(fates: dict[str, Any]) -> str:
    """A digest of the network trace a run saw: per direction, every packet's index, arrival,
    scheduled and release times and outcome, in netem's order. Runs with equal digests met the
    same network, packet for packet."""
    h = hashlib.sha256()
    for direction in sorted(fates):
        rows = fates[direction]
        h.update(direction.encode())
        h.update(np.asarray(rows, dtype=np.int64).tobytes())
    return h.hexdigest()
