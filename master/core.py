"""The master core (paper §4): sans-I/O, driven by `receive` and `tick` (common/endpoint.py).

Each tick k: the feedback regulator plays the slave's sample of k - L_f,
the configuration computes u(k) from r(k) and that feedback, and u goes
out with the 31 before it. While feedback is missing for `degraded_ms` the
master is DEGRADED and keeps running on its model. For a built-in scheme the
tick is one call of `master_tick` (master/compiled.py), the compiled engines' own.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from telemu.common.codec import Kind
from telemu.common.endpoint import EndpointCore, watchdog_ticks
from telemu.common.jit import FastCall
from telemu.common.states import MASTER_TRANSITIONS
from telemu.master.adaptive import NO_DELAYED, ScheduleLeader, scheduled_delay_for
from telemu.master.compiled import (
    MASTER_FLOATS,
    MASTER_MACHINE,
    MasterState,
    controller_params,
    master_play_at,
    master_record_at,
    master_tick_at,
)
from telemu.master.config import MasterSetup, feedback_limits
from telemu.master.controllers import Controller, make_controller
from telemu.master.ideal import IdealLoop


class MasterRow(NamedTuple):
    """One master tick; the columns of master.csv (docs/recording.md)."""

    k: int
    t: float
    r: float
    y_fb: float
    theta_hat: float
    u: float
    state: str
    omega_fb: float
    fb_seq: int
    occupancy: int
    underruns: int


class MasterCore(EndpointCore):
    name = "master"
    Row = MasterRow

    def __init__(self, setup: MasterSetup, session: int, key: bytes | None = None):
        timing = setup.timing
        self._watchdog = watchdog_ticks(setup.master.degraded_ms, timing.tick_ms)
        super().__init__(Kind.FEEDBACK, timing.inbound(timing.feedback_ticks), feedback_limits(setup),
                         MASTER_TRANSITIONS, self._watchdog, session, key, MASTER_MACHINE)
        self.machine.machine[0]["value_seq"] = -1
        self.T = setup.T
        self.reference = setup.master.reference
        self.delayed = scheduled_delay_for(setup)
        """Adaptive mode, sp and asp: the predictor's model delay on the slave's schedule."""
        self.controller = make_controller(setup, self.delayed)
        self.leader: ScheduleLeader | None = None
        """Adaptive mode: decides the switches of L (master/adaptive.py)."""
        if self.regulator.playhead is not None:
            self.leader = self.inbox.schedule = ScheduleLeader(setup, self.regulator, self.delayed)
        self.operator_override: float | None = None
        """r (rad) set by the operator at the keyboard; replaces the reference while not None."""
        self._setup = setup
        self._row = np.zeros(1, MASTER_FLOATS)
        self._tick: FastCall | None = None
        """A built-in scheme's tick: the compiled engines' own (master/compiled.py), over the
        machine's, the controller's and the model delay's records. None for a plugin, whose
        update is Python's between the same tick's two halves (`_plugin_tick`)."""
        if isinstance(self.controller, Controller):
            self._tick = FastCall(master_tick_at)
            self._params = controller_params(setup, session)
            self._state = MasterState(self.machine.machine, self.controller.record, self.controller.rings)
            self._delayed_model = self.delayed.model if self.delayed is not None else NO_DELAYED
        else:
            self._play_feedback, self._record = FastCall(master_play_at), FastCall(master_record_at)
        self._ideal: IdealLoop | None = None
        self.theta_ideal: float | None = None
        """The delay-free loop's angle at this tick, when tracked (for the live dashboard)."""

    def track_ideal(self) -> None:
        """Also run the delay-free nominal loop on the same r, for telemetry. It never touches u."""
        self._ideal = IdealLoop(self._setup)

    @property
    def tracks_ideal(self) -> bool:
        """Whether the delay-free loop runs beside this one (track_ideal)."""
        return self._ideal is not None

    def set_operator_reference(self, r: float | None) -> None:
        """The keyboard operator sets r (rad), or hands it back to the reference with None."""
        self.operator_override = r

    def hold_operator_reference(self) -> None:
        """The keyboard operator takes r over where it is now, without a jump."""
        self.operator_override = self.last.r if self.last is not None else 0.0

    @property
    def nonfinite(self) -> int:
        """Ticks whose u was not finite (a plugin's bug), sent as 0 A instead."""
        return int(self.machine.machine[0]["nonfinite_u"])

    def tick(self, k: int, now_ns: int) -> tuple[bytes, MasterRow]:
        """Run tick k; returns the control datagram to send and the row."""
        leader = self.leader
        if leader is not None:
            leader.before_tick(k)
        r = self.reference.value(k * self.T) if self.operator_override is None else self.operator_override
        if self._ideal is not None:
            self.theta_ideal = self._ideal.step(r)
        self._start(k)
        if self._tick is not None:
            seq, _ = self._tick(k, self.T, self._params, self._state, self.regulator.state, self._watchdog, r,
                                self._row, self._delayed_model, self.delayed is not None)
        else:
            seq = self._plugin_tick(k, r)
        t, r, theta_fb, theta_hat, u, omega_fb = self._row[0].item()
        datagram = self.outbox.datagram(k, now_ns, (u,), leader.announced if leader is not None else None)
        reg = self.regulator
        row = self.last = MasterRow(k, t, r, theta_fb, theta_hat, u, self.machine.state.value,
                                    omega_fb, int(seq), reg.occupancy, reg.underruns)
        return datagram, row

    def _plugin_tick(self, k: int, r: float) -> int:
        """A plugin's tick: `master_tick`'s two halves, compiled, with the plugin's update in place
        of `control` between them; returns the played seq (the row is in `_row`)."""
        machine = self.machine.machine
        seq, theta_fb, second = self._play_feedback(k, machine, self.regulator.state, self._watchdog)
        c = self.controller
        u = float(c.update(r, float(theta_fb), float(second)))
        self._record(k, self.T, machine, self._row, r, float(theta_fb), float(second), float(c.theta_hat), u)
        return int(seq)

    def stats(self) -> dict[str, Any]:
        out = {**super().stats(), "nonfinite_u": self.nonfinite}
        if self.leader is not None:
            out.update(self.leader.stats())
        return out

    def telemetry(self) -> dict[str, Any]:
        row = self.last
        out = super().telemetry()
        if row is not None:
            out.update(r=row.r, y_fb=row.y_fb, theta_hat=row.theta_hat, u=row.u)
        if self.theta_ideal is not None:
            out["theta_ideal"] = self.theta_ideal
        out["operator"] = self.operator_override
        return out
