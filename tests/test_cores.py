"""Master and slave cores driven by hand: bad input, watchdog states, session resync.

The session and plausibility rules themselves are in tests/test_endpoint.py."""

import numpy as np

from telemu.common import codec
from telemu.common.codec import Kind
from telemu.common.states import State
from telemu.master.core import MasterCore
from telemu.slave.core import SlaveCore
from tests.conftest import preset

T_NS = 1_000_000


def control(session, seq, u=0.5):
    return codec.encode(Kind.CONTROL, session, seq, seq * T_NS, [u] * min(seq + 1, 32))


def slave_core(name, *overrides, **kwargs):
    return SlaveCore(preset(name, *overrides).slave_setup, **kwargs)


def master_core(name, *overrides, **kwargs):
    return MasterCore(preset(name, *overrides).master_setup, **kwargs)


def test_junk_never_raises_and_is_counted_by_reason():
    slave = slave_core("paper-asp-noload", session=1)
    junk = [b"", b"\x01" * 10, b"\x00" * 100, b"\xff" * 1500,
            codec.encode(Kind.FEEDBACK, 5, 1, 0, [0.0, 0.0]),  # the wrong direction
            control(5, 3)[:-1] + b"\x00"]
    for data in junk:
        slave.receive(data, 0)
    for k in range(10):
        slave.tick(k, k * T_NS)
    assert slave.inbox.rejected() == {"truncated": 2, "bad_version": 1, "oversize": 1,
                                      "wrong_kind": 1, "bad_crc": 1}
    assert slave.regulator.stats.packets == 0


def test_slave_enters_safe_hold_after_the_watchdog_and_holds_the_arm_against_gravity():
    config = preset("paper-asp-gravity", "slave.theta0_rad=0.0")
    slave = SlaveCore(config.slave_setup, session=1)
    L, watchdog = config.control_ticks, 50
    states = []
    for k in range(L + 4000):
        if k < 300:  # the master sends 0.3 A for 0.3 s, then goes silent
            slave.receive(control(7, k, u=0.3), k * T_NS)
        elif k < 600:
            slave.receive(control(7, k, u=0.0), k * T_NS)
        _, row = slave.tick(k, k * T_NS)
        states.append(row.state)
    # Samples 0..599 play at ticks L..L+599; then 50 missing ticks trip the watchdog.
    first_hold = states.index("SAFE_HOLD")
    assert first_hold == L + 600 + watchdog - 1
    assert set(states[first_hold:]) == {"SAFE_HOLD"}
    model, arm = slave.model, slave.arm
    assert abs(model.omega) < 1e-6  # u_slv = 0: the model came to rest...
    assert abs(arm.theta - model.theta) < 1e-4  # ...and the MTC holds the arm there against gravity
    assert abs(arm.load.torque(0, arm.theta)) > 5.0


def test_slave_leaves_safe_hold_when_samples_flow_again_and_resyncs_on_a_restarted_master():
    config = preset("paper-asp-noload")
    slave = SlaveCore(config.slave_setup, session=1)
    L = config.control_ticks
    for k in range(L):  # the first master: its samples play from tick L on
        slave.receive(control(7, k), k * T_NS)
        slave.tick(k, k * T_NS)
    for k in range(L, L + 700):  # ... then it dies: 700 ticks of silence
        slave.tick(k, k * T_NS)
    assert slave.state is State.SAFE_HOLD
    # A restarted master: a new session, sequence ids on the shared tick grid.
    for k in range(L + 700, L + 1000):
        slave.receive(control(9, k - L + 5), k * T_NS)  # 5 ticks ahead of playout
        slave.tick(k, k * T_NS)
    assert slave.state is State.RUNNING and slave.inbox.resyncs == 1
    # The old master's stragglers are dropped, and do not reset the regulator again.
    slave.receive(control(7, 10), (L + 1000) * T_NS)
    assert slave.inbox.resyncs == 1 and slave.inbox.rejected()["old_session"] == 1


def test_master_is_degraded_without_feedback_and_keeps_running_on_its_model():
    master = master_core("paper-smo-noload", session=2)
    us = []
    for k in range(3000):
        _, row = master.tick(k, k * T_NS)
        us.append(row.u)
    assert master.state is State.DEGRADED
    assert np.ptp(us) > 0.1  # still controlling: u keeps following the reference


def test_ticks_must_come_in_order():
    import pytest
    slave = slave_core("paper-asp-noload", session=1)
    slave.tick(0, 0)
    with pytest.raises(ValueError):
        slave.tick(2, 0)


def test_with_a_key_only_authenticated_datagrams_move_the_arm():
    config = preset("paper-asp-noload")
    key = b"shared secret"
    slave = SlaveCore(config.slave_setup, session=1, key=key)
    L = config.control_ticks
    spoofed = [codec.encode(Kind.CONTROL, 7, seq, 0, [5.0]) for seq in range(50)]
    forged = [codec.encode(Kind.CONTROL, 7, seq, 0, [5.0], key=b"guess") for seq in range(50)]
    for data in spoofed + forged:
        slave.receive(data, 0)
    for k in range(L + 50):
        slave.tick(k, k * T_NS)
    assert slave.arm.theta == 0.0 and slave.regulator.stats.packets == 0
    assert slave.inbox.rejected() == {"missing_tag": 50, "bad_tag": 50}
    genuine = codec.encode(Kind.CONTROL, 7, 60, 0, [5.0], key=key)  # plays at tick L + 60
    slave.receive(genuine, 0)
    for k in range(L + 50, L + 70):
        slave.tick(k, k * T_NS)
    assert slave.regulator.stats.packets == 1 and slave.arm.theta != 0.0


def test_the_delay_free_loop_tick_by_tick_is_the_compiled_whole_run():
    """IdealLoop (the master core's, for the dashboard) steps `ideal_step`; `ideal_trajectory` (the
    metrics') runs the same loop compiled whole: the same angles, bit for bit."""
    from telemu.master.ideal import IdealLoop, ideal_trajectory

    setup = preset("paper-asp-gravity").master_setup
    r = [setup.master.reference.value(k * setup.T) for k in range(3000)]
    loop = IdealLoop(setup)
    stepped = np.array([loop.step(value) for value in r])
    assert np.ptp(stepped) > 0.5 and np.array_equal(stepped, ideal_trajectory(setup, r))
