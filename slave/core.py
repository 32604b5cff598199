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
from common.endpoint import EndpointCore
from common.plant import Arm, LinearModel, saturate
from common.states import SLAVE_TRANSITIONS, State
from slave.mtc import ModelTrackingControl

COLUMNS = ("k", "t", "u_slv", "theta_model", "omega_model", "theta_act", "omega_act",
           "u_aux", "load", "state", "u_arm", "u_seq", "occupancy", "underruns")


class SlaveCore(EndpointCore):
    def __init__(self, config: Config, session: int, key: bytes | None = None):
        super().__init__(config, Kind.CONTROL, config.control_ticks, 0.0, SLAVE_TRANSITIONS,
                         config.slave.watchdog_ms, session, key)
        self.T = config.T
        nominal = config.plant.params
        self.i_max = config.plant.i_max_A
        self.model = LinearModel(nominal, self.T)
        self.arm = Arm(config.actual_params, config.slave.load, self.T, config.slave.rk4_substeps,
                       theta=config.slave.theta0_rad)
        self.mtc = ModelTrackingControl(nominal, config.slave.mtc.k, self.T, config.slave.mtc.law)
        self.send_actual = config.slave.feedback == "actual"

    def tick(self, k: int, now_ns: int) -> tuple[bytes, tuple]:
        """Run tick k; returns the feedback datagram to send and the CSV row."""
        played, state = self._play(k)
        t = k * self.T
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
