"""The receive path's trust rules (docs/security.md), driven by hand on real cores.

Sessions: a lone datagram never retires a live session; a new session must be
fresh; with a key, a datagram of another run never authenticates, and replays
within a run are caught by the anti-replay window. Plausibility: samples
outside the physical range never reach the regulator, and no state turns
non-finite.
"""

import math

import pytest

from telemu.common import auth, codec
from telemu.common.auth import ReplayWindow
from telemu.common.codec import Kind
from telemu.common.endpoint import TAKEOVER_DATAGRAMS, Status
from telemu.common.states import State
from telemu.master.core import MasterCore
from telemu.slave.core import SlaveCore
from tests.conftest import preset

T_NS = 1_000_000


def control(session, seq, u=0.5, sent_ns=None, key=None):
    sent = seq * T_NS if sent_ns is None else sent_ns
    return codec.encode(Kind.CONTROL, session, seq, sent, [u] * min(seq + 1, 32), key)


def feedback(session, seq, theta=0.1, omega=0.0):
    return codec.encode(Kind.FEEDBACK, session, seq, seq * T_NS, [theta, omega] * min(seq + 1, 32))


def slave(key=None, *overrides):
    return SlaveCore(preset("paper-asp-noload", *overrides).slave_setup, session=1, key=key)


def run_with_master(core, ticks, session=7, key=None, start=0, inject=None):
    """Tick `core` with a live master sending one datagram per tick; `inject(k)` adds datagrams."""
    statuses = []
    for k in range(start, start + ticks):
        core.receive(control(session, k, key=key), k * T_NS)
        if inject is not None:
            statuses += [core.receive(data, k * T_NS).status for data in inject(k)]
        core.tick(k, k * T_NS)
    return statuses


def test_a_lone_datagram_from_a_new_session_never_retires_a_live_one():
    core = slave()
    statuses = run_with_master(core, 1000, inject=lambda k: [control(666, k)] if k % 100 == 50 else [])
    assert statuses == [Status.LIVE_SESSION] * 10
    assert core.inbox.peer_session == 7 and core.inbox.resyncs == 0
    assert core.state is State.RUNNING


def test_even_a_stream_from_a_new_session_waits_while_the_current_one_lives():
    core = slave()
    statuses = run_with_master(core, 1000, inject=lambda k: [control(666, k, u=7.0)])
    assert set(statuses) == {Status.LIVE_SESSION} and core.inbox.peer_session == 7


def test_after_its_sender_falls_silent_a_new_session_takes_over_after_enough_in_order_datagrams():
    core = slave()
    run_with_master(core, 500)
    for k in range(500, 1100):  # the master dies
        core.tick(k, k * T_NS)
    arrivals = [core.receive(control(9, k), k * T_NS) for k in range(1100, 1100 + TAKEOVER_DATAGRAMS)]
    assert [a.status for a in arrivals] == [Status.PENDING] * (TAKEOVER_DATAGRAMS - 1) + [Status.OK]
    assert core.inbox.peer_session == 9 and core.inbox.resyncs == 1


def test_a_datagram_sent_long_ago_cannot_start_a_session():
    core = slave()
    recorded = control(7, 5, sent_ns=5 * T_NS)
    arrival = core.receive(recorded, 60_000 * T_NS)  # a minute after it was sent
    assert arrival.status == Status.NOT_FRESH and core.inbox.peer_session is None


def test_with_a_key_a_datagram_of_another_run_never_authenticates():
    secret = b"one secret for every run"
    this_run = auth.derive(secret, "data", epoch_ns=2_000_000_000)
    earlier_run = auth.derive(secret, "data", epoch_ns=1_000_000_000)
    core = slave(key=this_run)
    run_with_master(core, 500, key=this_run)
    recorded = control(666, 600, key=earlier_run)  # genuine, fresh-looking, from another run
    assert core.receive(recorded, 600 * T_NS).status == codec.Reason.BAD_TAG.value
    assert core.inbox.peer_session == 7


def test_with_a_key_replays_within_the_run_are_caught_by_the_window():
    key = auth.derive(b"secret", "data", 0)
    core = slave(key=key)
    run_with_master(core, 2000, key=key)
    assert core.receive(control(7, 1990, key=key), 2000 * T_NS).status == Status.DUPLICATE
    assert core.receive(control(7, 100, key=key), 2000 * T_NS).status == Status.TOO_OLD
    assert core.inbox.rejected() == {"too_old": 1} and core.inbox.counts[Status.DUPLICATE] == 1


def test_with_a_key_a_fresh_authentic_new_session_takes_over_at_once():
    key = auth.derive(b"secret", "data", 0)
    core = slave(key=key)
    run_with_master(core, 500, key=key)
    assert core.receive(control(9, 500, key=key), 500 * T_NS).status == Status.OK
    assert core.inbox.peer_session == 9 and core.inbox.resyncs == 1


@pytest.mark.parametrize("u", [1e308, -1e308, 7.6, 100.0])
def test_control_samples_beyond_the_current_limit_are_implausible(u):
    core = slave()
    run_with_master(core, 500)
    assert core.receive(control(7, 500, u=u), 500 * T_NS).status == Status.IMPLAUSIBLE
    run_with_master(core, 1000, start=500)
    assert all(math.isfinite(v) for v in (core.model.theta, core.model.omega, core.arm.theta))


@pytest.mark.parametrize("theta, omega", [(1e308, 0.0), (0.0, 1e308), (2000.0, 0.0), (0.0, -5000.0)])
def test_feedback_beyond_the_angle_and_speed_bounds_is_implausible(theta, omega):
    master = MasterCore(preset("paper-smo-noload").master_setup, session=2)
    assert master.receive(feedback(3, 0), 0).status == Status.OK
    assert master.receive(feedback(3, 1, theta, omega), T_NS).status == Status.IMPLAUSIBLE
    for k in range(3000):
        _, row = master.tick(k, k * T_NS)
        assert math.isfinite(row.u) and math.isfinite(row.theta_hat)


def test_a_slave_whose_model_stops_being_finite_holds_and_says_so():
    core = slave()
    run_with_master(core, 600)
    core.model.theta = math.inf  # as if something had got through
    _, row = core.tick(600, 600 * T_NS)
    assert row.state == "SAFE_HOLD" and core.stats()["invalid_ticks"] == 1
    # Put back at rest where the arm was, so the MTC holds the arm there.
    assert row.theta_model == row.theta_act and row.omega_model == 0.0 and row.u_slv == 0.0
    run_with_master(core, 400, start=601)  # fresh samples: running again, and finite
    assert core.state is State.RUNNING and math.isfinite(core.model.theta)


def test_the_replay_window_follows_rfc_4303():
    w = ReplayWindow(64)
    assert [w.check(s) for s in (5, 3, 5, 70, 6, 7, 200, 137, 136)] == [
        "new", "new", "duplicate", "new", "too_old", "new", "new", "new", "too_old"]
