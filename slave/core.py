"""The slave core (paper §5): sans-I/O, driven by `receive` and `tick` (common/endpoint.py).

Each tick k, in this order:
 1. the regulated u_slv(k) = u(k - L_c) drives the slave model (nominal parameters, eq. 14);
    with wave variables the regulated sample is a wave, and the wave port (slave/wave.py)
    turns it into u_slv and the returning wave;
 2. the MTC computes u_aux from e = theta_act - theta_model;
 3. the actual arm receives sat(u_slv + u_aux) for one tick;
 4. the model state at k (or the arm's, for the ablation) goes back to the master.
After `watchdog_ms` of missing samples the slave is in SAFE_HOLD: u_slv = 0,
the model comes to rest and the MTC holds the arm on it. It is also in
SAFE_HOLD while its model or arm is outside the finite, plausible range
(plant.max_angle_rad, plant.max_speed_rad_s); an invalid model is put back
at rest where the arm is (docs/security.md). The tick is one call of
`slave_tick` (slave/compiled.py), the compiled engines' own; with a MuJoCo arm, of
`slave_control`, and MuJoCo steps the arm.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from telemu.common.codec import Kind
from telemu.common.contact import wall_numbers
from telemu.common.endpoint import EndpointCore, watchdog_ticks
from telemu.common.jit import FastCall
from telemu.common.plant import Arm, LinearModel, model_record
from telemu.common.states import SLAVE_TRANSITIONS
from telemu.common.wave import wave_bound
from telemu.slave.adaptive import ScheduleFollower
from telemu.slave.compiled import (
    SLAVE_FLOATS,
    SLAVE_MACHINE,
    SlaveState,
    slave_control_at,
    slave_params,
    slave_tick_at,
)
from telemu.slave.config import SlaveSetup
from telemu.slave.mtc import ModelTrackingControl
from telemu.slave.wave import WAVE_PORT, WavePort

if TYPE_CHECKING:
    from telemu.slave.mujoco_arm import MujocoArm


class SlaveRow(NamedTuple):
    """One slave tick; the columns of slave.csv (docs/recording.md)."""

    k: int
    t: float
    u_slv: float
    theta_model: float
    omega_model: float
    theta_act: float
    omega_act: float
    u_aux: float
    load: float
    state: str
    u_arm: float
    u_seq: int
    occupancy: int
    underruns: int
    contact_Nm: float
    """The wall's torque on the arm at the tick's start (0 without a wall: common/contact.py)."""
    penetration_rad: float
    in_contact: int
    """1 while the arm is into the wall (penetration > 0)."""


def make_arm(setup: SlaveSetup) -> Arm | MujocoArm:
    """The actual arm slave.plant asks for: telemu's RK4 link, or the same link in MuJoCo."""
    slave, plant = setup.slave, setup.slave.plant
    if plant is not None and plant.kind == "mujoco":
        from telemu.slave.mujoco_arm import MujocoArm

        return MujocoArm(setup.actual_params, slave.load, setup.T, slave.rk4_substeps, theta=slave.theta0_rad,
                         wall=wall_numbers(slave.wall), model_path=plant.model, integrator=plant.integrator)
    return Arm(setup.actual_params, slave.load, setup.T, slave.rk4_substeps, theta=slave.theta0_rad,
               wall=wall_numbers(slave.wall))


class SlaveCore(EndpointCore):
    name = "slave"
    Row = SlaveRow

    def __init__(self, setup: SlaveSetup, session: int, key: bytes | None = None):
        timing, plant, slave = setup.timing, setup.plant, setup.slave
        self.wave: WavePort | None = None
        """With wave variables: the port that turns u waves into current (slave/wave.py)."""
        limit = plant.i_max_A
        if slave.wave is not None:
            limit = wave_bound(slave.wave.b, plant)
            self.wave = WavePort(slave.wave, plant.params, setup.T, plant.i_max_A, limit)
        self._watchdog = watchdog_ticks(slave.watchdog_ms, timing.tick_ms)
        super().__init__(Kind.CONTROL, timing.inbound(timing.control_ticks), (limit,),
                         SLAVE_TRANSITIONS, self._watchdog, session, key, SLAVE_MACHINE)
        self.T = setup.T
        nominal = plant.params
        self.model = LinearModel(nominal, self.T)
        self.arm = make_arm(setup)
        self.mtc = ModelTrackingControl(nominal, slave.mtc.k, self.T, slave.mtc.law)
        self.follower: ScheduleFollower | None = None
        if self.regulator.playhead is not None:
            self.follower = self.inbox.schedule = ScheduleFollower(timing, self.regulator)
        # The tick is the compiled engines' own (slave/compiled.py), over these objects' records.
        self._params = slave_params(setup, session)
        self._stepped_here = isinstance(self.arm, Arm)
        """telemu's arm is stepped by the compiled tick; a MuJoCo arm, by MuJoCo after it."""
        self._state = SlaveState(self.machine.machine, self.mtc.record, self.model.array,
                                 self.arm.array if isinstance(self.arm, Arm) else model_record(),
                                 self.wave.record if self.wave is not None else np.zeros(1, WAVE_PORT))
        self._row = np.zeros(1, SLAVE_FLOATS)
        self._sample = np.zeros(2)
        self._tick = FastCall(slave_tick_at if self._stepped_here else slave_control_at)
        """Each tick's one call, past numba's dispatch (common/jit.py)."""

    @property
    def invalid_ticks(self) -> int:
        """Ticks that began with the model or the arm outside the plausible range."""
        return int(self.machine.machine[0]["invalid_ticks"])

    def tick(self, k: int, now_ns: int) -> tuple[bytes, SlaveRow]:
        """Run tick k; returns the feedback datagram to send and the row."""
        self._start(k)
        arm = self.arm
        if not self._stepped_here:
            self._state.arm[0] = (arm.theta, arm.omega)
        played = self._tick(k, self.T, self._params, self._state, self.regulator.state, self._watchdog,
                            self._row, self._sample)
        if not self._stepped_here:
            played, u_arm = played
            self._row[0]["contact_Nm"] = arm.contact()[0]  # MuJoCo's own contact force, before its step
            arm.step(float(u_arm), float(self._row[0]["t"]))
        datagram = self.outbox.datagram(k, now_ns, tuple(self._sample.tolist()),
                                        self.follower.report(k) if self.follower is not None else None)
        t, u_slv, theta_m, omega_m, theta_a, omega_a, u_aux, load, u_arm, contact, depth = self._row[0].item()
        reg = self.regulator
        row = self.last = SlaveRow(k, t, u_slv, theta_m, omega_m, theta_a, omega_a, u_aux, load,
                                   self.machine.state.value, u_arm, int(played), reg.occupancy, reg.underruns,
                                   contact, depth, int(depth > 0.0))
        return datagram, row

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "invalid_ticks": self.invalid_ticks}

    def telemetry(self) -> dict[str, Any]:
        row = self.last
        out = super().telemetry()
        if row is not None:
            out.update(u_slv=row.u_slv, theta_model=row.theta_model, theta_act=row.theta_act,
                       u_aux=row.u_aux, load=row.load, contact_Nm=row.contact_Nm)
        out["invalid_ticks"] = self.invalid_ticks
        return out
