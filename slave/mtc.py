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
"""

from __future__ import annotations

from telemu.common.plant import ArmParams, zoh


class ModelTrackingControl:
    """Discrete MTC: F(s) is stepped by its exact ZOH discretisation, e held over the tick."""

    LAWS = ("corrected", "paper-eq57", "off")

    def __init__(self, nominal: ArmParams, k_mtc: float, T: float, law: str = "corrected"):
        if law not in self.LAWS:
            raise ValueError(f"unknown MTC law {law!r}; expected one of {self.LAWS}")
        self.law = law
        self.k = k_mtc
        self.gain = nominal.J * k_mtc / nominal.Kt
        # F(s) = 1/(s(s+a)) as z'' = -a z' + e: the same form as the arm model.
        self._p12, self._p22, self._g1, self._g2 = zoh(nominal.B / nominal.J, 1.0, T)
        self.reset()

    def reset(self) -> None:
        self._z = 0.0
        self._z_dot = 0.0

    def output(self, e: float) -> float:
        """u_aux (A) for tracking error e (rad) at this tick."""
        if self.law == "corrected":
            return -self.gain * (2.0 * e + self.k * self._z)
        if self.law == "paper-eq57":
            return self.gain * self.k * self._z
        return 0.0

    def advance(self, e: float, saturated: bool) -> None:
        """Step F(s) over the tick with e held.

        While the arm's current is saturated F is frozen (conditional
        integration): its integrator would otherwise wind up, since u_aux
        then has no authority. The paper is silent on saturation.
        """
        if saturated:
            return
        z, z_dot = self._z, self._z_dot
        self._z = z + self._p12 * z_dot + self._g1 * e
        self._z_dot = self._p22 * z_dot + self._g2 * e
