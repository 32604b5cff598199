"""The actual arm stepped by MuJoCo (slave.plant.kind = "mujoco", docs/contact.md).

The same link as common/plant.py's `Arm` — telemu writes the config's J, B,
K_t and wall into the loaded MJCF model, so the file holds the arm's shape and
the config its numbers — stepped at the tick by MuJoCo's own integrator with
the current held. The wall is the hinge's limit, a soft constraint. MuJoCo
makes a violated constraint accelerate as

    a = (1 - d) a_0 + d a_ref,   a_ref = -b v - k r

(r the violation, v its rate, a_0 the unconstrained acceleration, d the
impedance). With solref = (-stiffness, -damping) ("direct" values) and
solimp's dmin = dmax = d, MuJoCo takes b = damping / d and k = stiffness / d,
so d a_ref = -damping v - stiffness r, and with stiffness = K / J, damping =
D / J the arm against the wall obeys the spring-damper's law but for the
term -d a_0: d = 1e-4 (MuJoCo's smallest) leaves a relative difference of
1e-4 (at rest on the wall, p = (1 - d) tau / K). The limit pushes only,
as telemu's wall does.

A load T_L(t, theta) is applied as a generalized force held over each
sub-step at its midpoint's estimate (MuJoCo's integrators take it as given),
where common/plant.py evaluates it at every RK4 stage: with a load the two
arms differ by that hold's second-order error (docs/contact.md). MuJoCo runs from Python, so a slave with
this arm runs the Python paths (said before the epoch in real time).
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from telemu.common.contact import NO_WALL, WallNumbers, penetration
from telemu.common.loads import Load, NoLoad
from telemu.common.plant import ArmParams
from telemu.common.schema import ConfigError

IMPEDANCE = 1e-4
"""solimp's dmin = dmax: MuJoCo's smallest, so the limit is (nearly) the spring-damper itself."""
MAX_MODEL_BYTES = 1 << 20
"""An MJCF file larger than this is refused before MuJoCo parses it."""
JOINT, ACTUATOR = "hinge", "motor"
"""The names telemu looks for in a model: the arm's hinge and the motor that drives it."""
INTEGRATORS = ("RK4", "Euler", "implicit", "implicitfast")


def shipped_model() -> Path:
    """telemu's own MJCF of the link (package data)."""
    return Path(str(resources.files("telemu.slave") / "link.xml"))


def _mujoco():
    try:
        import mujoco
    except ImportError:
        raise ConfigError("slave.plant.kind", "'mujoco' needs MuJoCo: pip install 'telemu[contact]'") from None
    return mujoco


def load_model(path: str):
    """The MJCF at `path` (empty: telemu's own), parsed; one ConfigError naming slave.plant.model
    for a file that is missing, too large, not MJCF, or has no hinge "hinge" driven by a motor "motor"."""
    mujoco = _mujoco()
    file = Path(path) if path else shipped_model()
    try:
        size = os.stat(file).st_size
    except OSError as e:
        raise ConfigError("slave.plant.model", f"cannot read {file}: {e.strerror or e}") from None
    if size > MAX_MODEL_BYTES:
        raise ConfigError("slave.plant.model", f"{file} is {size} bytes; an arm's MJCF is under "
                                               f"{MAX_MODEL_BYTES} bytes")
    try:
        model = mujoco.MjModel.from_xml_path(str(file))
    except Exception as e:  # MuJoCo's parser says what is wrong in one message
        said = " ".join(line.strip() for line in str(e).splitlines() if line.strip())
        raise ConfigError("slave.plant.model", f"{file} is not a model MuJoCo loads: {said[:300]}") from None
    joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, JOINT)
    motor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, ACTUATOR)
    if joint < 0 or model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_HINGE or model.nv != 1:
        raise ConfigError("slave.plant.model", f"{file} must have one degree of freedom, a hinge named {JOINT!r}")
    if motor < 0 or model.actuator_trnid[motor, 0] != joint:
        raise ConfigError("slave.plant.model", f"{file} must have an actuator {ACTUATOR!r} on the hinge")
    return model


class MujocoArm:
    """The actual arm in MuJoCo, with `Arm`'s interface (common/plant.py): theta, omega, load,
    step(u, t) and contact()."""

    def __init__(self, params: ArmParams, load: Load, T: float, substeps: int = 4, theta: float = 0.0,
                 omega: float = 0.0, wall: WallNumbers = NO_WALL, model_path: str = "",
                 integrator: str = "RK4"):
        mujoco = self._mj = _mujoco()
        model = self.model = load_model(model_path)
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, JOINT)
        motor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, ACTUATOR)
        # The config's arm, written into the model: the link's inertia about the hinge, its friction,
        # the motor's torque constant, and the wall as the hinge's limit.
        model.body_inertia[model.jnt_bodyid[joint]] = params.J
        model.dof_armature[0] = 0.0
        model.dof_damping[0] = params.B
        model.actuator_gear[motor] = 0.0
        model.actuator_gear[motor, 0] = params.Kt
        model.actuator_ctrllimited[motor] = 0
        model.opt.gravity[:] = 0.0
        model.opt.timestep = T / substeps
        model.opt.integrator = getattr(mujoco.mjtIntegrator, f"mjINT_{integrator.upper()}")
        model.jnt_limited[joint] = wall.on
        if wall.on:
            far = 1e9  # the limit's other end: never reached (the plausible range ends at 1e6 rad)
            model.jnt_range[joint] = (-far, wall.position) if wall.sign > 0 else (wall.position, far)
            model.jnt_solref[joint] = (-wall.K / params.J, -wall.D / params.J)
            model.jnt_solimp[joint] = (IMPEDANCE, IMPEDANCE, 0.001, 0.5, 2.0)
            model.jnt_margin[joint] = 0.0
        self.data = mujoco.MjData(model)
        self.data.qpos[0], self.data.qvel[0] = theta, omega
        self.load, self.wall, self.T, self.substeps = load, wall, T, substeps
        self._h = T / substeps
        self._loaded = not isinstance(load, NoLoad)
        # mj_step's integration step, called by itself (mj_implicit does implicitfast too)
        self._integrate = {"RK4": lambda: mujoco.mj_RungeKutta(model, self.data, 4),
                           "EULER": lambda: mujoco.mj_Euler(model, self.data)}.get(
            integrator.upper(), lambda: mujoco.mj_implicit(model, self.data))

    @property
    def theta(self) -> float:
        return float(self.data.qpos[0])

    @property
    def omega(self) -> float:
        return float(self.data.qvel[0])

    def step(self, u: float, t: float) -> None:
        """Advance from time t (s) to t + T with u (A) held, by MuJoCo's forward dynamics and its
        integrator, sub-step by sub-step. (mj_step would also put a non-finite state back to the
        model's start, in silence; stepped by its parts, a non-finite state reaches the slave, which
        holds: SAFE_HOLD.)"""
        mj, model, data = self._mj, self.model, self.data
        data.ctrl[0] = u
        for i in range(self.substeps):
            if self._loaded:
                # held over the sub-step at its midpoint's estimate: second order, where holding
                # the start's value lags the load by half a sub-step
                half = 0.5 * self._h
                data.qfrc_applied[0] = -self.load.torque(t + i * self._h + half,
                                                         float(data.qpos[0] + half * data.qvel[0]))
            mj.mj_forward(model, data)
            self._integrate()

    def contact(self) -> tuple[float, float]:
        """The limit's torque on the arm at the state now (N m, in common/contact.py's sign) and
        the penetration (rad). MuJoCo's soft limit depends on the applied torque too (by its
        impedance, 1e-4): this is under the current of the tick before."""
        self._mj.mj_forward(self.model, self.data)
        return -float(self.data.qfrc_constraint[0]), float(penetration(self.wall, self.theta))
