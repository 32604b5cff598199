"""The slave core (paper §5, SPEC §7): sans-I/O, driven by `receive` and `tick`.

Each tick k, in this order:
 1. the regulated u_slv(k) = u(k - L_c) drives the slave model (nominal parameters);
 2. the MTC computes u_aux from e = theta_act - theta_model;
 3. the actual arm receives sat(u_slv + u_aux) for one tick;
 4. the model state at k (or the arm's, for the ablation) goes back to the master.
After `watchdog_ms` of missing samples the slave is in SAFE_HOLD: u_slv = 0,
the model comes to rest and the MTC holds the arm on it.
"""

from __future__ import annotations

from common.codec import Kind
from common.config import Config
from common.endpoint import Arrival, Inbox, Outbox
from common.plant import Arm, LinearModel, saturate
from common.regulator import DelayRegulator
from common.states import SLAVE_TRANSITIONS, State, StateMachine, Watchdog
from slave.mtc import ModelTrackingControl

COLUMNS = ("k", "t", "u_slv", "theta_model", "omega_model", "theta_act", "omega_act",
           "u_aux", "load", "state", "u_arm", "u_seq", "occupancy", "underruns")


class SlaveCore:
    def __init__(self, config: Config, session: int, key: bytes | None = None):
        self.config = config
        T = self.T = config.T
        self._T_ns = config.T_ns
        nominal = config.plant.params
        self.i_max = config.plant.i_max_A
        self.model = LinearModel(nominal, T)
        self.arm = Arm(config.actual_params, config.slave.load, T, config.slave.rk4_substeps,
                       theta=config.slave.theta0_rad)
        self.mtc = ModelTrackingControl(nominal, config.slave.mtc.k, T, config.slave.mtc.law)
        self.regulator = DelayRegulator(config.control_ticks, 0.0, config.regulator.cells,
                                        config.regulator.mode)
        self.inbox = Inbox(Kind.CONTROL, self.regulator, key)
        self.outbox = Outbox(Kind.FEEDBACK, session, key)
        self.machine = StateMachine(SLAVE_TRANSITIONS)
        self.watchdog = Watchdog(max(1, round(config.slave.watchdog_ms / config.run.tick_ms)))
        self.send_actual = config.slave.feedback == "actual"
        self.next_tick = 0
        self.last: tuple = ()
        """The last row, for telemetry."""

    @property
    def state(self) -> State:
        return self.machine.state

    def receive(self, data: bytes, now_ns: int) -> Arrival:
        """A control datagram arrived at now_ns (ns since the epoch)."""
        return self.inbox.receive(data, self.next_tick, now_ns)

    def tick(self, k: int, now_ns: int) -> tuple[bytes, tuple]:
        """Run tick k; returns the feedback datagram to send and the CSV row."""
        if k != self.next_tick:
            raise ValueError(f"tick {k} out of order; expected {self.next_tick}")
        self.next_tick = k + 1
        t = k * self.T
        played = self.regulator.play(k)
        state = self.machine.fire(self.watchdog.observe(not played.underrun))
        u_slv = 0.0 if state is State.SAFE_HOLD else played.value
        model, arm = self.model, self.arm
        theta_m, omega_m = model.theta, model.omega
        theta_a, omega_a = arm.theta, arm.omega
        e = theta_a - theta_m
        u_aux = self.mtc.output(e)
        u_arm = saturate(u_slv + u_aux, self.i_max)
        self.mtc.advance(e, u_arm != u_slv + u_aux)
        load = arm.load.torque(t, theta_a)
        if self.send_actual:
            datagram = self.outbox.datagram(k, now_ns, (theta_a, omega_a))
        else:
            datagram = self.outbox.datagram(k, now_ns, (theta_m, omega_m), (theta_a, omega_a))
        model.step(u_slv)
        arm.step(u_arm, t)
        st = self.regulator.stats
        row = self.last = (k, t, u_slv, theta_m, omega_m, theta_a, omega_a, u_aux, load,
                           state.value, u_arm, played.seq, st.occupancy, st.underruns)
        return datagram, row
