"""Operating states as data (the h11 way): an Enum, one transition table, nothing else.

Slave:  RUNNING --watchdog expired, or state invalid--> SAFE_HOLD --fresh sample--> RUNNING
Master: RUNNING --feedback lost--> DEGRADED --fresh feedback--> RUNNING

The tables below are what runs, in every engine: `table_array` turns one into
the array `fire` reads, and `fire` and `observe` are the compiled functions
that the cores' `StateMachine` and `Watchdog` call and the compiled loops
call directly. An event with no entry in the table for the current state is
a bug in the caller: `fire` says so (ILLEGAL), and `StateMachine.fire`
raises and leaves the state unchanged.
"""

from __future__ import annotations

import enum

import numpy as np

from telemu.common.jit import jit


class State(enum.Enum):
    RUNNING = "RUNNING"
    DEGRADED = "DEGRADED"
    SAFE_HOLD = "SAFE_HOLD"


class Event(enum.Enum):
    SAMPLE_FRESH = "sample_fresh"
    """The regulator played a received sample."""
    SAMPLE_MISSING = "sample_missing"
    """The regulator underran, but not for long enough to matter."""
    WATCHDOG_EXPIRED = "watchdog_expired"
    """Samples have been missing for longer than the watchdog allows."""
    STATE_INVALID = "state_invalid"
    """The slave's model or arm left the finite, plausible range (docs/security.md)."""


STATES = tuple(State)
"""Each state's code is its index here (the compiled engines and the records keep codes)."""
EVENTS = tuple(Event)
RUNNING, DEGRADED, SAFE_HOLD = (STATES.index(s) for s in (State.RUNNING, State.DEGRADED, State.SAFE_HOLD))
FRESH, MISSING, EXPIRED, INVALID = (EVENTS.index(e) for e in (Event.SAMPLE_FRESH, Event.SAMPLE_MISSING,
                                                               Event.WATCHDOG_EXPIRED, Event.STATE_INVALID))
ILLEGAL = -1
"""What `fire` gives for an event the table has no entry for."""

SLAVE_TRANSITIONS: dict[State, dict[Event, State]] = {
    State.RUNNING: {
        Event.SAMPLE_FRESH: State.RUNNING,
        Event.SAMPLE_MISSING: State.RUNNING,
        Event.WATCHDOG_EXPIRED: State.SAFE_HOLD,
        Event.STATE_INVALID: State.SAFE_HOLD,
    },
    State.SAFE_HOLD: {
        Event.SAMPLE_FRESH: State.RUNNING,
        Event.SAMPLE_MISSING: State.SAFE_HOLD,
        Event.WATCHDOG_EXPIRED: State.SAFE_HOLD,
        Event.STATE_INVALID: State.SAFE_HOLD,
    },
}

MASTER_TRANSITIONS: dict[State, dict[Event, State]] = {
    State.RUNNING: {
        Event.SAMPLE_FRESH: State.RUNNING,
        Event.SAMPLE_MISSING: State.RUNNING,
        Event.WATCHDOG_EXPIRED: State.DEGRADED,
    },
    State.DEGRADED: {
        Event.SAMPLE_FRESH: State.RUNNING,
        Event.SAMPLE_MISSING: State.DEGRADED,
        Event.WATCHDOG_EXPIRED: State.DEGRADED,
    },
}


def table_array(table: dict[State, dict[Event, State]]) -> np.ndarray:
    """`table` as the array `fire` reads: [state code, event code] -> the next state's code, or ILLEGAL."""
    out = np.full((len(STATES), len(EVENTS)), ILLEGAL, np.int8)
    for state, moves in table.items():
        for event, target in moves.items():
            out[STATES.index(state), EVENTS.index(event)] = STATES.index(target)
    return out


SLAVE_TABLE = table_array(SLAVE_TRANSITIONS)
MASTER_TABLE = table_array(MASTER_TRANSITIONS)


@jit
def fire(table, state, event):
    """The state after `event` in `state` (codes), by the table; ILLEGAL if it has no entry."""
    return table[state, event]


@jit
def observe(fresh, missing, limit):
    """A playout's event for the state machine, and the run of missing samples it makes:
    (FRESH, 0) for a played sample, else MISSING, or EXPIRED once `limit` are missing in a row."""
    if fresh:
        return FRESH, 0
    missing += 1
    return (EXPIRED if missing >= limit else MISSING), missing


class IllegalTransition(RuntimeError):
    pass


class StateMachine:
    __slots__ = ("_code", "_table", "transitions")

    def __init__(self, table: dict[State, dict[Event, State]], initial: State = State.RUNNING):
        self._table = table_array(table)
        self._code = STATES.index(initial)
        self.transitions = 0
        """How many times the state has changed."""

    @property
    def state(self) -> State:
        return STATES[self._code]

    def fire(self, event: Event) -> State:
        new = int(fire(self._table, self._code, EVENTS.index(event)))
        if new == ILLEGAL:
            raise IllegalTransition(f"{event.name} is not allowed in {self.state.name}")
        if new != self._code:
            self.transitions += 1
            self._code = new
        return STATES[new]


class Watchdog:
    """Turns a stream of playouts into events: expired after `limit_ticks` misses in a row."""

    __slots__ = ("limit_ticks", "missing")

    def __init__(self, limit_ticks: int):
        self.limit_ticks = limit_ticks
        self.missing = 0

    def observe(self, fresh: bool) -> Event:
        event, self.missing = observe(fresh, self.missing, self.limit_ticks)
        return EVENTS[event]
