"""The master core (paper §4, SPEC §6): sans-I/O, driven by `receive` and `tick`.

Each tick k: the feedback regulator plays the slave's sample of k - L_f,
the configuration computes u(k) from r(k) and that feedback, and u goes
out with the 31 before it. While feedback is missing for `degraded_ms` the
master is DEGRADED and keeps running on its model.
"""

from __future__ import annotations

from common.codec import Kind
from common.config import Config
from common.endpoint import Arrival, Inbox, Outbox
from common.regulator import DelayRegulator
from common.states import MASTER_TRANSITIONS, State, StateMachine, Watchdog
from master.controllers import (AstromSmithPredictor, PidOnFeedback, SlidingModeObserver,
                                SmithPredictor)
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
    return SlidingModeObserver(pid, nominal, T, n, m.smo.c, m.smo.d, m.smo.initial_offset_rad)


class MasterCore:
    def __init__(self, config: Config, session: int, key: bytes | None = None):
        self.config = config
        self.T = config.T
        self.reference = config.master.reference
        self.controller = make_controller(config)
        self.regulator = DelayRegulator(config.feedback_ticks, (0.0, 0.0), config.regulator.cells,
                                        config.regulator.mode)
        self.inbox = Inbox(Kind.FEEDBACK, self.regulator, key)
        self.outbox = Outbox(Kind.CONTROL, session, key)
        self.machine = StateMachine(MASTER_TRANSITIONS)
        self.watchdog = Watchdog(max(1, round(config.master.degraded_ms / config.run.tick_ms)))
        self.next_tick = 0
        self.reference_override: float | None = None
        """Set by the shell for keyboard control; replaces r while not None."""
        self.last: tuple = ()

    @property
    def state(self) -> State:
        return self.machine.state

    def receive(self, data: bytes, now_ns: int) -> Arrival:
        """A feedback datagram arrived at now_ns (ns since the epoch)."""
        return self.inbox.receive(data, self.next_tick, now_ns)

    def tick(self, k: int, now_ns: int) -> tuple[bytes, tuple]:
        """Run tick k; returns the control datagram to send and the CSV row."""
        if k != self.next_tick:
            raise ValueError(f"tick {k} out of order; expected {self.next_tick}")
        self.next_tick = k + 1
        t = k * self.T
        played = self.regulator.play(k)
        state = self.machine.fire(self.watchdog.observe(not played.underrun))
        theta_fb, omega_fb = played.value
        r = self.reference.value(t) if self.reference_override is None else self.reference_override
        c = self.controller
        u = c.update(r, theta_fb, omega_fb)
        datagram = self.outbox.datagram(k, now_ns, (u,))
        st = self.regulator.stats
        row = self.last = (k, t, r, theta_fb, c.theta_hat, u, state.value, omega_fb, played.seq,
                           st.occupancy, st.underruns)
        return datagram, row
