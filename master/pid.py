"""The main controller C of both paper configurations: a discrete PID with output limits and
anti-windup (paper §4, gains kPC, kIC, kDC of §6)."""

from __future__ import annotations

from telemu.common.plant import saturate


class PID:
    """u = kP e + kI I + kD (e_k - e_{k-1})/T, saturated to +-limit.

    I += T e each tick, except while the output is saturated in the direction
    of e (conditional integration), so the integral cannot wind up.
    The derivative is zero on the first update after `reset`.
    """

    __slots__ = ("T", "_last_e", "d", "i", "integral", "kd", "ki", "kp", "limit", "p")

    def __init__(self, kp: float, ki: float, kd: float, T: float, limit: float):
        if T <= 0:
            raise ValueError(f"tick T must be > 0 s, got {T}")
        if limit <= 0:
            raise ValueError(f"limit must be > 0, got {limit}")
        self.kp, self.ki, self.kd, self.T, self.limit = kp, ki, kd, T, limit
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self._last_e: float | None = None
        self.p = self.i = self.d = 0.0

    @property
    def components(self) -> tuple[float, float, float]:
        """The P, I and D parts of the last output, before saturation (A)."""
        return self.p, self.i, self.d

    def update(self, e: float) -> float:
        """One tick with error e (rad); returns the saturated output (A)."""
        last = self._last_e
        self.d = 0.0 if last is None else self.kd * (e - last) / self.T
        self._last_e = e
        self.p = self.kp * e
        candidate = self.integral + self.T * e
        u = self.p + self.ki * candidate + self.d
        limit = self.limit
        if (u > limit and e > 0) or (u < -limit and e < 0):
            u = self.p + self.ki * self.integral + self.d  # frozen: saturated towards e
        else:
            self.integral = candidate
        self.i = self.ki * self.integral
        return saturate(u, limit)
