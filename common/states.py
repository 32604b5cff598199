"""Operating states as data (the h11 way): an Enum, one transition table, nothing else.

Slave:  RUNNING --watchdog expired, or state invalid--> SAFE_HOLD --fresh sample--> RUNNING
Master: RUNNING --feedback lost--> DEGRADED --fresh feedback--> RUNNING

The tables below are what runs, in every engine: `table_array` turns one into
the array `fire` reads. A machine is a record (MACHINE_FIELDS: the state, the
watchdog's count of samples missing in a row, the state changes so far), and
`take` and `step` are the compiled functions over it that the cores'
`StateMachine` calls and the compiled ticks call directly. An event with no
entry in the table for the current state is a bug in the caller: `fire`
says so (ILLEGAL), and `StateMachine` raises and leaves the state unchanged.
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


MACHINE_FIELDS = [("state", np.int64), ("missing", np.int64), ("transitions", np.int64)]
"""A state machine's record: its state's code, the samples missing in a row (the watchdog's count),
and how many times the state has changed. The compiled ticks keep one with their side's own count
(master/compiled.py, slave/compiled.py); `StateMachine` is the cores' object over one."""


def machine_record(fields: list = MACHINE_FIELDS, initial: State = State.RUNNING) -> np.ndarray:
    """A one-element array of a machine's record (with `fields`), in `initial`."""
    out = np.zeros(1, np.dtype(fields))
    out[0]["state"] = STATES.index(initial)
    return out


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


@jit
def take(table, machine, event):
    """`event` (a code) in the machine (a one-element record array): the state after it, counted
    if it changed; ILLEGAL, and nothing changed, if the table has no entry."""
    m = machine[0]
    new = fire(table, m.state, event)
    if new != ILLEGAL and new != m.state:
        m.transitions += 1
        m.state = new
    return new


@jit
def step(table, machine, fresh, limit, valid):
    """A tick's playout in the machine: the watchdog's event (`observe`, `limit` missing in a row
    expire), or INVALID if the tick is not `valid`, taken; the state after it (`take`)."""
    m = machine[0]
    event, m.missing = observe(fresh, m.missing, limit)
    return take(table, machine, event if valid else INVALID)


class IllegalTransition(RuntimeError):
    pass


class StateMachine:
    """The cores' object over a machine's record: its table, its watchdog's limit."""

    __slots__ = ("_limit", "_table", "machine")

    def __init__(self, table: dict[State, dict[Event, State]], initial: State = State.RUNNING,
                 watchdog_ticks: int = 1, fields: list = MACHINE_FIELDS):
        self._table = table_array(table)
        self._limit = watchdog_ticks
        self.machine = machine_record(fields, initial)
        """Its record: MACHINE_FIELDS, and a side's own counts after them (`fields`)."""

    @property
    def state(self) -> State:
        return STATES[int(self.machine[0]["state"])]

    @property
    def transitions(self) -> int:
        """How many times the state has changed."""
        return int(self.machine[0]["transitions"])

    def fire(self, event: Event) -> State:
        """Take `event`; IllegalTransition if the table has no entry for it here."""
        return self._checked(int(take(self._table, self.machine, EVENTS.index(event))), event.name)

    def tick(self, fresh: bool, valid: bool = True) -> State:
        """A tick's playout (`step`): fresh or missing, judged by the watchdog, or the state invalid."""
        new = int(step(self._table, self.machine, fresh, self._limit, valid))
        return self._checked(new, ("a fresh" if fresh else "a missing") + " sample" + ("" if valid else ", invalid"))

    def _checked(self, new: int, what: str) -> State:
        if new == ILLEGAL:
            raise IllegalTransition(f"{what} is not allowed in {self.state.name}")
        return STATES[new]
