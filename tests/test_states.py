"""The state machines, walked through their tables (common/states.py)."""

import pytest

from telemu.common.states import (
    MASTER_TRANSITIONS,
    SLAVE_TRANSITIONS,
    Event,
    IllegalTransition,
    State,
    StateMachine,
    Watchdog,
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


def test_watchdog_expires_after_its_limit_of_consecutive_misses():
    dog = Watchdog(3)
    assert [dog.observe(False) for _ in range(4)] == [
        Event.SAMPLE_MISSING, Event.SAMPLE_MISSING, Event.WATCHDOG_EXPIRED, Event.WATCHDOG_EXPIRED]
    assert dog.observe(True) is Event.SAMPLE_FRESH
    assert dog.observe(False) is Event.SAMPLE_MISSING
