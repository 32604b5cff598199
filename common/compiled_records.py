"""What an endpoint's compiled loop says of itself, from its arrays: records, telemetry, stats.

A compiled loop (master/compiled_loop.py, slave/compiled_loop.py) keeps
the core's state in records and arrays (common/regulator.py, common/compiled_wire.py)
and fills a batch (common/compiled_batch.py). `CompiledEndpoint` turns those
into what the core would give the driver (common/realtime_driver.py): the
Arrival records, the rows, the telemetry and the stats, value for value, so
that a run directory is the cores' byte for byte (tests/test_compiled_loop.py
replays a compiled run through the cores and compares every file).
"""

from __future__ import annotations

from typing import Any

from telemu.common.codec import HEADER_BYTES
from telemu.common.compiled_batch import ARRIVAL_META
from telemu.common.compiled_codes import STATES, STATUSES
from telemu.common.compiled_side import CompiledSide
from telemu.common.endpoint import DELIVERED, DUP, OK, floor_telemetry
from telemu.common.regulator import STATS_FIELDS, switch_stats

U64 = 1 << 64
assert ARRIVAL_META.names == ("tick", "at_ns", "length", "status", "seq", "session", "delay_ns")  # arrival_records


class CompiledEndpoint(CompiledSide):
    """A master's or slave's compiled loop, with what its core would say. Its arguments start
    (wire, rx, params, state, ...): wire its Wire (common/compiled_batch.py), rx its RegulatorState,
    state[0] its state machine's record, with the side's own count."""

    side_count = ""
    """The side's own count in its stats and telemetry, a field of its machine's record."""

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        wire, rx, _, state = self._arguments[:4]
        self._rx, self._schedule = rx, wire.schedule
        self._counts_by_code, self._session = wire.session.counts, wire.session.scalars[0]
        self._own_session, self._reg, self._machine = wire.own_session, rx.scalars[0], state[0][0]
        self.last_row: tuple | None = None

    def arrival_records(self) -> list[tuple]:
        """The batch's Arrivals (common/endpoint.py), as the core's receive returns them."""
        meta = self.batch.arrays.meta[:self.batch.arrivals_held].tolist()
        return [(tick, -1 if length < HEADER_BYTES else seq % U64, session, STATUSES[status], delay)
                for tick, _, length, status, seq, session, delay in meta]  # seq: a u64's bits; -1 as peek_seq

    def row_records(self, start: int, reached: int) -> list[tuple]:
        """Rows start..reached-1 with their lateness (µs) last, as the driver writes the core's."""
        n = reached - start
        arrays = self.batch.arrays
        rows = self.rows(range(start, reached), arrays.rows[:n].tolist(), arrays.row_ints[:n].tolist(),
                         (arrays.ticks["lateness_ns"][:n] / 1e3).tolist())
        if rows:
            self.last_row = rows[-1]
        return rows

    def rows(self, ticks: range, floats: list, ints: list, lateness_us: list) -> list[tuple]:
        """The side's rows from the batch's row floats and ints (common/compiled_batch.py)."""
        raise NotImplementedError

    def _counts(self) -> tuple[dict[str, int], int, int]:
        """Datagrams by status (those seen), and how many were delivered and duplicates."""
        counts = self._counts_by_code.tolist()
        by_status = {STATUSES[i]: n for i, n in enumerate(counts) if n}
        return by_status, counts[OK] + counts[DUP], counts[DUP]

    def telemetry(self) -> dict[str, Any]:
        """EndpointCore.telemetry, after the last row."""
        reg = self._reg
        by_status, delivered, duplicates = self._counts()
        return {
            "state": STATES[int(self._machine["state"])], "L_ticks": self.delay_ticks,
            "occupancy": int(reg["occupancy"]), "underruns": int(reg["underruns"]), "late": int(reg["late"]),
            "rescued": int(reg["rescued"]), "received": delivered, "duplicates": duplicates,
            "rejected": sum(by_status.values()) - delivered, **floor_telemetry(self._session),
            "sent": self.ticks, **self.side_telemetry(),
        }

    def side_telemetry(self) -> dict[str, Any]:
        """What the side's core adds to the telemetry."""
        raise NotImplementedError

    @property
    def delay_ticks(self) -> int:
        """L now (it moves with the adaptive regulator's switches), as the regulator's record has it."""
        return int(self._reg["delay"])

    def stats(self) -> dict[str, Any]:
        """EndpointCore.stats and the side's count, at the end of the run."""
        session, reg = self._session, self._reg
        by_status, delivered, duplicates = self._counts()
        out = {
            "session": self._own_session, "peer_session": int(session["peer"]) if session["adopted"] else None,
            "sent": self.ticks, "received": delivered, "duplicates": duplicates,
            "rejected": {s: n for s, n in sorted(by_status.items()) if s not in DELIVERED},
            "resyncs": int(session["resyncs"]), "state_changes": int(self._machine["transitions"]),
            "regulator": {f: int(reg[f]) for f in STATS_FIELDS},
        }
        if self._schedule.on:
            out.update(switch_stats(self._rx))
        out[self.side_count] = int(self._machine[self.side_count])
        return out
