"""The state machines, walked through their tables (common/states.py)."""

import pytest

from telemu.common.states import (
    MASTER_TRANSITIONS,
    SLAVE_TRANSITIONS,
    Event,
    IllegalTransition,
    State,
    StateMachine,
)


@pytest.mark.parametrize("table", [SLAVE_TRANSITIONS, MASTER_TRANSITIONS])
def test_every_entry_of_the_table_is_what_fire_does(table):
    for state, moves in table.items():
        for event, target in moves.items():
            machine = StateMachine(table, state)
            assert machine.fire(event) is target
            assert machine.transitions == (0 if target is state else 1)


def test_slave_table_has_the_documented_shape():
    assert SLAVE_TRANSITIONS[State.RUNNING][Event.WATCHDOG_EXPIRED] is State.SAFE_HOLD
    assert SLAVE_TRANSITIONS[State.SAFE_HOLD][Event.SAMPLE_FRESH] is State.RUNNING
    assert MASTER_TRANSITIONS[State.RUNNING][Event.WATCHDOG_EXPIRED] is State.DEGRADED
    assert MASTER_TRANSITIONS[State.DEGRADED][Event.SAMPLE_FRESH] is State.RUNNING
    assert State.DEGRADED not in SLAVE_TRANSITIONS and State.SAFE_HOLD not in MASTER_TRANSITIONS


def test_an_illegal_transition_raises_and_leaves_the_state():
    machine = StateMachine(SLAVE_TRANSITIONS, State.DEGRADED)
    with pytest.raises(IllegalTransition):
        machine.fire(Event.SAMPLE_FRESH)
    assert machine.state is State.DEGRADED


def test_the_watchdog_expires_after_its_limit_of_consecutive_misses():
    machine = StateMachine(SLAVE_TRANSITIONS, watchdog_ticks=3)
    assert [machine.tick(False) for _ in range(4)] == [State.RUNNING, State.RUNNING, State.SAFE_HOLD, State.SAFE_HOLD]
    assert machine.tick(True) is State.RUNNING and machine.transitions == 2
    assert [machine.tick(False) for _ in range(2)] == [State.RUNNING, State.RUNNING]  # the count began again
    assert machine.tick(True, valid=False) is State.SAFE_HOLD  # an invalid state holds, fresh or not


def test_a_tick_with_no_entry_in_the_table_raises():
    machine = StateMachine(MASTER_TRANSITIONS)
    with pytest.raises(IllegalTransition, match="a fresh sample, invalid is not allowed in RUNNING"):
        machine.tick(True, valid=False)  # the master's table has no STATE_INVALID
    assert machine.state is State.RUNNING and machine.transitions == 0
