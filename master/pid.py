"""The main controller C of both paper configurations: a discrete PID with output limits and
anti-windup (paper §4, gains kPC, kIC, kDC of §6).

`pid_update` is the one implementation, compiled (common/jit.py), on a `PID_STATE` record that
holds the gains and the state; `PID` is the cores' object over it.
"""

from __future__ import annotations

import numpy as np

from telemu.common.jit import RecordView, jit
from telemu.common.plant import saturate

PID_STATE = np.dtype([
    ("kp", np.float64), ("ki", np.float64), ("kd", np.float64), ("T", np.float64), ("limit", np.float64),
    ("integral", np.float64), ("last_e", np.float64), ("has_last", np.bool_),
    ("p", np.float64), ("i", np.float64), ("d", np.float64),
])
"""Gains (kp, ki, kd; T s; limit A), the integral and the last error, and the P, I and D parts of
the last output, before saturation (A)."""


def pid_record(kp: float, ki: float, kd: float, T: float, limit: float) -> np.ndarray:
    """A one-element PID_STATE array at its start."""
    if T <= 0:
        raise ValueError(f"tick T must be > 0 s, got {T}")
    if limit <= 0:
        raise ValueError(f"limit must be > 0, got {limit}")
    out = np.zeros(1, PID_STATE)
    for name, value in (("kp", kp), ("ki", ki), ("kd", kd), ("T", T), ("limit", limit)):
        out[0][name] = value
    return out


@jit
def pid_update(pid, e):
    """u = kP e + kI I + kD (e_k - e_{k-1})/T, saturated to +-limit, for error e (rad); in A.

    I += T e each tick, except while the output is saturated in the direction of e
    (conditional integration), so the integral cannot wind up. The derivative is zero on the
    first update after a reset."""
    d = 0.0 if not pid.has_last else pid.kd * (e - pid.last_e) / pid.T
    pid.last_e = e
    pid.has_last = True
    p = pid.kp * e
    candidate = pid.integral + pid.T * e
    u = p + pid.ki * candidate + d
    limit = pid.limit
    if (u > limit and e > 0) or (u < -limit and e < 0):
        u = p + pid.ki * pid.integral + d  # frozen: saturated towards e
    else:
        pid.integral = candidate
    pid.p, pid.i, pid.d = p, pid.ki * pid.integral, d
    return saturate(u, limit)


class PID:
    """The PID as the cores hold it: a PID_STATE record, stepped by `pid_update`."""

    __slots__ = ("record",)

    def __init__(self, kp: float, ki: float, kd: float, T: float, limit: float):
        self.record = pid_record(kp, ki, kd, T, limit)

    _pid = RecordView("record")

    def reset(self) -> None:
        for name in ("integral", "last_e", "has_last", "p", "i", "d"):
            self._pid[name] = 0

    @property
    def integral(self) -> float:
        return float(self._pid["integral"])

    @integral.setter
    def integral(self, value: float) -> None:
        self._pid["integral"] = value

    @property
    def components(self) -> tuple[float, float, float]:
        """The P, I and D parts of the last output, before saturation (A)."""
        return float(self._pid["p"]), float(self._pid["i"]), float(self._pid["d"])

    def update(self, e: float) -> float:
        """One tick with error e (rad); returns the saturated output (A)."""
        return float(pid_update(self._pid, e))
