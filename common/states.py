"""Operating states as data (the h11 way): an Enum, one transition table, nothing else.

Slave:  RUNNING --watchdog expired, or state invalid--> SAFE_HOLD --fresh sample--> RUNNING
Master: RUNNING --feedback lost--> DEGRADED --fresh feedback--> RUNNING

An event with no entry in the table for the current state is a bug in the
caller: it raises and leaves the state unchanged.
"""

from __future__ import annotations

import enum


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


class IllegalTransition(RuntimeError):
    pass


class StateMachine:
    __slots__ = ("_moves", "state", "table", "transitions")

    def __init__(self, table: dict[State, dict[Event, State]], initial: State = State.RUNNING):
        self.table = table
        self.state = initial
        self.transitions = 0
        """How many times the state has changed."""
        self._moves = table.get(initial, {})
        """The current state's row of the table (fire runs every tick)."""

    def fire(self, event: Event) -> State:
        try:
            new = self._moves[event]
        except KeyError:
            raise IllegalTransition(f"{event.name} is not allowed in {self.state.name}") from None
        if new is not self.state:
            self.transitions += 1
            self.state = new
            self._moves = self.table[new]
        return new


class Watchdog:
    """Turns a stream of playouts into events: expired after `limit_ticks` misses in a row."""

    __slots__ = ("limit_ticks", "missing")

    def __init__(self, limit_ticks: int):
        self.limit_ticks = limit_ticks
        self.missing = 0

    def observe(self, fresh: bool) -> Event:
        if fresh:
            self.missing = 0
            return Event.SAMPLE_FRESH
        self.missing += 1
        return Event.WATCHDOG_EXPIRED if self.missing >= self.limit_ticks else Event.SAMPLE_MISSING
