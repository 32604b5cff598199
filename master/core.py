"""The master core (paper §4, SPEC §6): sans-I/O, driven by `receive` and `tick`.

Each tick k: the feedback regulator plays the slave's sample of k - L_f,
the configuration computes u(k) from r(k) and that feedback, and u goes
out with the 31 before it. While feedback is missing for `degraded_ms` the
master is DEGRADED and keeps running on its model.
"""

from __future__ import annotations

from common.codec import Kind
from common.config import Config, load_plugin
from common.endpoint import EndpointCore
from common.states import MASTER_TRANSITIONS
from master.controllers import (AstromSmithPredictor, PidOnFeedback, PluginController,
                                SlidingModeObserver, SmithPredictor)
from master.pid import PID

COLUMNS = ("k", "t", "r", "y_fb", "theta_hat", "u", "state", "omega_fb", "fb_seq",
           "occupancy", "underruns")


def make_controller(config: Config):
    """The configuration named by master.configuration, with its gains."""
    m, T = config.master, config.T
    pid = PID(m.pid.kp, m.pid.ki, m.pid.kd, T, config.plant.i_max_A)
    nominal, n = config.plant.params, config.round_trip_ticks
    if m.configuration == "pid":
        return PidOnFeedback(pid)
    if m.configuration == "sp":
        return SmithPredictor(pid, nominal, T, n)
    if m.configuration == "asp":
        return AstromSmithPredictor(pid, nominal, T, n, m.asp.kpm, m.asp.kdm, config.plant.i_max_A)
    if m.configuration == "plugin":
        return PluginController(load_plugin(m.plugin)(config), config.plant.i_max_A)
    return SlidingModeObserver(pid, nominal, T, n, m.smo.c, m.smo.d, m.smo.initial_offset_rad)


class MasterCore(EndpointCore):
    def __init__(self, config: Config, session: int, key: bytes | None = None):
        super().__init__(config, Kind.FEEDBACK, config.feedback_ticks, (0.0, 0.0),
                         MASTER_TRANSITIONS, config.master.degraded_ms, session, key)
        self.T = config.T
        self.reference = config.master.reference
        self.controller = make_controller(config)
        self.operator_override: float | None = None
        """r (rad) set by the operator at the keyboard; replaces the reference while not None."""

    def set_operator_reference(self, r: float | None) -> None:
        """The keyboard operator sets r (rad), or hands it back to the reference with None."""
        self.operator_override = r

    def hold_operator_reference(self) -> None:
        """The keyboard operator takes r over where it is now, without a jump."""
        self.operator_override = self.last[2] if self.last else 0.0

    def tick(self, k: int, now_ns: int) -> tuple[bytes, tuple]:
        """Run tick k; returns the control datagram to send and the CSV row."""
        played, state = self._play(k)
        theta_fb, omega_fb = played.value
        r = self.reference.value(k * self.T) if self.operator_override is None else self.operator_override
        c = self.controller
        u = c.update(r, theta_fb, omega_fb)
        datagram = self.outbox.datagram(k, now_ns, (u,))
        st = self.regulator.stats
        row = self.last = (k, k * self.T, r, theta_fb, c.theta_hat, u, state.value, omega_fb,
                           played.seq, st.occupancy, st.underruns)
        return datagram, row
