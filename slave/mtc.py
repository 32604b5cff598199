"""Model tracking control (paper §5, eq. 44-57): drive the actual arm onto the slave model.

With e = theta_act - theta_model, a = B_n/J_n and k = k_mtc, the corrected law is

    u_aux = -(J_n k / K_tn) (2 e + k F(s) e),   F(s) = 1 / (s (s + a)),

a disturbance observer with filter k/(s^2 + a s + k) (eq. 54) on top of the
error dynamics of eq. 46. The error then obeys
(s(s+a) + k)^2 e = -s(s+a) d / J_n: stable, and a constant load is rejected.

The paper's closing eq. 57 reads u_aux = +(J_n k^2 / K_tn) F(s) e: the sign
is wrong and the 2e term is gone, so (s(s+a) - k)(s(s+a) + k) e = ... has a
root in the right half-plane. It is kept as law "paper-eq57" only to show
that (docs/paper-notes.md).

`mtc_output` and `mtc_advance` are the one implementation, compiled
(common/jit.py), on `MtcGains` and a `MTC_STATE` record (F(s)'s state);
`ModelTrackingControl` is the cores' object over them.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from telemu.common.jit import RecordView, jit
from telemu.common.plant import ArmParams, zoh

LAWS = ("corrected", "paper-eq57", "off")
CORRECTED, PAPER_EQ57, OFF = range(3)
MTC_STATE = np.dtype([("z", np.float64), ("z_dot", np.float64)])
"""F(s) e, and its derivative."""


class MtcGains(NamedTuple):
    law: int
    """A LAWS code."""
    gain: float
    """J_n k / K_tn, A/rad."""
    k: float
    p12: float
    """F(s) = 1/(s(s+a)) as z'' = -a z' + e, stepped exactly (common/plant.py's zoh)."""
    p22: float
    g1: float
    g2: float


def mtc_gains(nominal: ArmParams, k_mtc: float, T: float, law: str = "corrected") -> MtcGains:
    if law not in LAWS:
        raise ValueError(f"unknown MTC law {law!r}; expected one of {LAWS}")
    return MtcGains(LAWS.index(law), nominal.J * k_mtc / nominal.Kt, k_mtc, *zoh(nominal.B / nominal.J, 1.0, T))


@jit
def mtc_output(g, s, e):
    """u_aux (A) for tracking error e (rad) at this tick."""
    if g.law == CORRECTED:
        return -g.gain * (2.0 * e + g.k * s.z)
    if g.law == PAPER_EQ57:
        return g.gain * g.k * s.z
    return 0.0


@jit
def mtc_advance(g, s, e, saturated):
    """Step F(s) over the tick with e held.

    While the arm's current is saturated F is frozen (conditional integration): its integrator
    would otherwise wind up, since u_aux then has no authority. The paper is silent on saturation."""
    if saturated:
        return
    z, z_dot = s.z, s.z_dot
    s.z, s.z_dot = z + g.p12 * z_dot + g.g1 * e, g.p22 * z_dot + g.g2 * e


class ModelTrackingControl:
    """Discrete MTC: F(s) is stepped by its exact ZOH discretisation, e held over the tick."""

    LAWS = LAWS

    def __init__(self, nominal: ArmParams, k_mtc: float, T: float, law: str = "corrected"):
        self.gains = mtc_gains(nominal, k_mtc, T, law)
        self.law = law
        self.k = k_mtc
        self.gain = self.gains.gain
        self.record = np.zeros(1, MTC_STATE)

    _s = RecordView("record")

    def reset(self) -> None:
        self._s["z"] = self._s["z_dot"] = 0.0

    def output(self, e: float) -> float:
        """u_aux (A) for tracking error e (rad) at this tick."""
        return float(mtc_output(self.gains, self._s, e))

    def advance(self, e: float, saturated: bool) -> None:
        """Step F(s) over the tick with e held, unless the arm's current is `saturated`."""
        mtc_advance(self.gains, self._s, e, saturated)
