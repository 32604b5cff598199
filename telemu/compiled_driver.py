"""The compiled virtual-time driver: telemu/compiled_kernel.py for one config, its results as records.

`supports(config)` says whether the kernel can run a config exactly as the
cores would (None), or why not; `simulate(config)` then returns a
`CompiledRun` with the interface of telemu.virtual_driver.VirtualRun: the
same records into the same sink, the same stats() and summary. Records and
run directories are byte-identical to the cores' (tests/test_compiled.py).
For what the kernel does not cover, `telemu sim` runs the cores and says so.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telemu.common import codec
from telemu.common.adaptive import NONE
from telemu.common.codec import Kind, Rejection
from telemu.common.compiled_batch import ROW_INTS
from telemu.common.compiled_codes import STATES, STATUSES
from telemu.common.directions import DIRECTIONS
from telemu.common.endpoint import Arrival, Status, session_state
from telemu.common.regulator import STATS_FIELDS, regulator_state
from telemu.config import Config
from telemu.master.core import MasterRow
from telemu.master.ideal import ideal_values
from telemu.netem.link import MAX_IN_FLIGHT, OUTCOMES, Fate
from telemu.netem.link import link_stats as stats_of
from telemu.netem.link_path import link_record
from telemu.slave.core import SlaveRow
from telemu.summary import summarize
from telemu.virtual_driver import MemorySink, RecordsByName, sessions_for


def in_contact(slave_f: np.ndarray) -> np.ndarray:
    """SlaveRow's in_contact from the slave's row floats: 1 where the penetration is > 0."""
    return (slave_f["penetration_rad"] > 0.0).astype(np.int64)


ROW_COLUMNS = {"master": MasterRow._fields, "slave": SlaveRow._fields}
INT_COLUMNS = {"state": "state", "fb_seq": "played", "u_seq": "played", "occupancy": "occupancy",
               "underruns": "underruns"}
"""A row's columns that come from its ROW_INTS record (common/compiled_batch.py), and that record's
names for them; `k` is the tick, in_contact comes from the penetration, and every other column is
a field of the side's row floats (master/compiled.py's MASTER_FLOATS, slave/compiled.py's SLAVE_FLOATS)."""


def _matrix(records: np.ndarray) -> np.ndarray:
    """Records whose fields are all of one 8-byte type, as a matrix, a field a column."""
    return records.view(records.dtype[0]).reshape(len(records), -1)


def supports(config: Config) -> str | None:
    """None if the kernel runs `config` exactly as the cores would; else the reason it cannot."""
    from telemu.master.compiled import CONFIGURATIONS
    from telemu.netem.compiled_loop import not_compiled

    if config.master.configuration not in CONFIGURATIONS:
        return f"master.configuration = {config.master.configuration!r} runs only on the cores"
    if config.slave.mujoco:
        return "slave.plant.kind = 'mujoco' steps MuJoCo from Python: it runs only on the cores"
    for direction in DIRECTIONS:
        what = not_compiled(direction, getattr(config.netem, direction))
        if what is not None:
            return f"{what}: it runs only on the cores"
    return None


COMPILING = ("compiling the engine for this machine, once (up to a minute on 2 cores; later runs load it from "
             "numba's cache)")


@contextmanager
def compile_notice(say: Callable[[str], None], notice: str = COMPILING):
    """Within this, `say` hears `notice` once if numba has to compile rather than load its cache."""
    from numba.core import event

    class Notice(event.Listener):
        said = False

        def on_start(self, _event) -> None:
            if not Notice.said:
                Notice.said = True
                say(notice)

        def on_end(self, _event) -> None:
            pass

    with event.install_listener("numba:compile", Notice()):
        yield


def corruption_table(schedule: bool) -> np.ndarray:
    """What the codec says of a datagram with one of its first 32 bits flipped, by receiver
    (0: the slave, control; 1: the master, feedback), sample count and bit; [r, 0, 0] is the
    reason for any later bit (the CRC). Made by decoding stand-ins with the real codec, with a
    schedule block if `schedule` (the adaptive regulator's datagrams carry one)."""
    table = np.zeros((2, 33, 32), dtype=np.int64)
    block = (NONE, 0, 0) if schedule else None
    for r, kind in enumerate((Kind.CONTROL, Kind.FEEDBACK)):
        width = codec.SAMPLE_WIDTH[kind]
        for count in range(1, 33):
            standin = bytearray(codec.encode(kind, 1, count - 1, 0, [0.0] * (count * width), None, block))
            for bit in range(32):
                flipped = bytearray(standin)
                flipped[bit // 8] ^= 1 << (bit % 8)
                result = codec.decode(bytes(flipped))
                assert isinstance(result, Rejection)
                table[r, count, bit] = STATUSES.index(result.reason.value)
            flipped = bytearray(standin)
            flipped[len(standin) - 1] ^= 1
            bad_crc = codec.decode(bytes(flipped))
            assert isinstance(bad_crc, Rejection)
            table[r, 0, 0] = STATUSES.index(bad_crc.reason.value)
    return table


_CORRUPTION: dict[bool, np.ndarray] = {}
"""corruption_table's, made once a process, without and with a schedule block."""


@dataclass
class CompiledRun(RecordsByName):
    """A virtual run made by the kernel, as arrays; the interface of VirtualRun
    (telemu/virtual_driver.py), with the records built only when asked for."""

    config: Config
    sessions: dict[str, int]
    seeds: dict[str, int]
    ticks: int
    endpoint_stats: dict[str, dict[str, Any]]
    link_stats: dict[str, dict[str, Any]]
    arrays: dict[str, np.ndarray]
    netem: None = None
    mismatches: list[str] = field(default_factory=list)
    mismatch_count: int = 0
    _memory: MemorySink | None = None

    @property
    def sink(self) -> MemorySink:
        """Every record, as the cores' MemorySink holds them."""
        if self._memory is None:
            self._memory = MemorySink()
            self.into(self._memory)
        return self._memory

    def record_columns(self, lists: bool = True) -> dict[str, list[Any]]:
        """Each file's columns in its record's field order: "master", "slave", the two
        directions' fates, "arrivals:slave", "arrivals:master". As lists of plain Python values,
        or (not `lists`) as numpy arrays, text as object arrays."""
        a = self.arrays
        n = self.ticks
        out_as = (lambda x: x.tolist()) if lists else (lambda x: x)
        ticks = out_as(np.arange(n))
        out = {}
        for name in ("master", "slave"):
            columns = self.columns(name, as_floats=False)
            out[name] = [ticks, *(out_as(columns[c]) for c in ROW_COLUMNS[name][1:])]
        outcomes = np.array(OUTCOMES, dtype=object)
        for direction in DIRECTIONS:
            f = a[f"fates:{direction}"].T
            out[direction] = [out_as(np.full(f.shape[1], direction, dtype=object)),
                              *(out_as(f[j]) for j in range(5)), out_as(outcomes[f[5]])]
        statuses = np.array(STATUSES, dtype=object)
        for receiver in ("slave", "master"):
            r = a[f"arrivals:{receiver}"].T
            seqs = r[1].view(np.uint64)  # a datagram's sequence id is a u64; the kernel keeps its bits
            out[f"arrivals:{receiver}"] = [out_as(r[0]), out_as(seqs), out_as(r[2]),
                                           out_as(statuses[r[3]]), out_as(r[4])]
        return out

    def csv_tables(self) -> dict[str, list[Any]]:
        """Each file's rows as telemu.compiled_csv tables, in record_columns' order and formats."""
        from telemu.compiled_csv import FLOAT, INT, TEXT, UINT, Table

        a, n = self.arrays, self.ticks
        out = {}
        int_names = ("k", *(ROW_INTS.names or ()), "in_contact")  # the int matrix's columns
        for name in ("master", "slave"):
            f, i = a[f"{name}_f"], a[f"{name}_i"]
            float_names = list(f.dtype.names or ())
            layout = []
            for column in ROW_COLUMNS[name]:
                if column in INT_COLUMNS:
                    layout.append((TEXT if column == "state" else INT, int_names.index(INT_COLUMNS[column])))
                elif column in ("k", "in_contact"):
                    layout.append((INT, int_names.index(column)))
                else:
                    layout.append((FLOAT, float_names.index(column)))
            contact = in_contact(f) if name == "slave" else np.zeros(n, np.int64)
            out[name] = [Table(layout, _matrix(f), np.column_stack([np.arange(n), _matrix(i), contact]), STATES)]
        for direction in DIRECTIONS:
            f = a[f"fates:{direction}"]
            names = (*OUTCOMES, direction)
            layout = [(TEXT, 0), *((INT, j) for j in range(1, 6)), (TEXT, 6)]
            direction_code = np.full((len(f), 1), len(OUTCOMES), np.int64)  # names[-1], the direction
            out[direction] = [Table(layout, np.zeros((len(f), 0)), np.column_stack([direction_code, f]), names)]
        for receiver in ("slave", "master"):
            r = a[f"arrivals:{receiver}"]
            layout = [(INT, 0), (UINT, 1), (INT, 2), (TEXT, 3), (INT, 4)]
            out[f"arrivals:{receiver}"] = [Table(layout, np.zeros((len(r), 0)), np.ascontiguousarray(r),
                                                 STATUSES)]
        return out

    def into(self, sink: Any) -> None:
        """Hand every record to `sink`, as the cores' driver does."""
        cols = self.record_columns()
        sink.rows("master", [MasterRow(*row) for row in zip(*cols["master"], strict=True)])
        sink.rows("slave", [SlaveRow(*row) for row in zip(*cols["slave"], strict=True)])
        for direction in DIRECTIONS:
            sink.fates(direction, [Fate(*row) for row in zip(*cols[direction], strict=True)])
        for receiver in ("slave", "master"):
            sink.arrivals(receiver, [Arrival(*row) for row in zip(*cols[f"arrivals:{receiver}"], strict=True)])

    def columns(self, name: str, as_floats: bool = True) -> dict[str, np.ndarray]:
        """An endpoint's columns as numpy arrays (text as object arrays), in its record's order:
        with `as_floats` every number as a float, as the metrics read them, else as its record has it."""
        f, i = self.arrays[f"{name}_f"], self.arrays[f"{name}_i"]
        number = (lambda x: x.astype(float)) if as_floats else (lambda x: x)
        out: dict[str, np.ndarray] = {}
        for column in ROW_COLUMNS[name]:
            if column == "k":
                out[column] = number(np.arange(self.ticks))
            elif column == "in_contact":
                out[column] = number(in_contact(f))
            elif column == "state":
                out[column] = np.array(STATES, dtype=object)[i["state"]]
            elif column in INT_COLUMNS:
                out[column] = number(i[INT_COLUMNS[column]])
            else:
                out[column] = f[column]
        return out

    def summary(self) -> dict[str, Any]:
        return summarize(self.config, self.columns("master"), self.columns("slave"), self.endpoint_stats,
                         self.link_stats, self.ticks, ideal=self.arrays["ideal"])


def warm_up() -> None:
    """Load (or compile) the kernel and its CSV writer now, with a run of 10 ms."""
    from telemu.common.config_files import DEFAULT_PRESET
    from telemu.config import load_config

    run = simulate(load_config(DEFAULT_PRESET, ["run.duration_s=0.01"]))
    from telemu.compiled_csv import write_rows

    with open(os.devnull, "wb") as nowhere:
        write_rows(nowhere, ("k",), run.csv_tables()["master"][:1])


def simulate(config: Config, sessions: dict[str, int] | None = None) -> CompiledRun:
    """Run `config` in virtual time on the kernel."""
    from telemu import compiled_kernel as kernel
    from telemu.master.compiled import MASTER_FLOATS, controller_params
    from telemu.master.compiled import new_state as master_state
    from telemu.slave.compiled import SLAVE_FLOATS, slave_params
    from telemu.slave.compiled import new_state as slave_state

    why = supports(config)
    if why:
        raise ValueError(f"the compiled kernel cannot run this config: {why}")
    adaptive = config.regulator.mode == "adaptive"
    if adaptive not in _CORRUPTION:
        _CORRUPTION[adaptive] = corruption_table(adaptive)
    sessions = sessions or sessions_for(config.run.seed)
    timing = config.timing
    n, T, T_ns = timing.ticks, timing.T, timing.T_ns
    reference = config.master.reference.values(n, T)
    seeds = config.netem_setup.seeds
    links = config.netem_setup.links
    ctl = controller_params(config.master_setup, sessions["master"])
    sl = slave_params(config.slave_setup, sessions["slave"])
    inbound = timing.inbound(0)
    from telemu.common.endpoint import watchdog_ticks

    reg = kernel.Rules(inbound.fresh_ns, watchdog_ticks(config.slave.watchdog_ms, timing.tick_ms),
                       watchdog_ticks(config.master.degraded_ms, timing.tick_ms), MAX_IN_FLIGHT)
    out = kernel.Output(np.zeros(n, MASTER_FLOATS), np.zeros(n, ROW_INTS), np.zeros(n, SLAVE_FLOATS),
                        np.zeros(n, ROW_INTS), np.zeros((2 * n + 2, 5), np.int64), np.zeros((2 * n + 2, 5), np.int64),
                        np.zeros((2, len(STATUSES)), np.int64), np.zeros(2, np.int64))
    # Each direction queues at most the copies of every packet, and keeps every fate of the run.
    paths = [link_record(links[d], min(2 * n + 2, MAX_IN_FLIGHT), 2 * n + 2) for d in DIRECTIONS]
    cells, mode = timing.regulator.cells, timing.regulator.mode
    window = inbound.window_ticks
    receivers = (regulator_state(timing.control_ticks, 1, cells, mode, window),  # the slave's, then the master's
                 regulator_state(timing.feedback_ticks, 2, cells, mode, window))
    sched = schedule_for(config)
    session_states = (session_state(), session_state())
    rngs = [np.random.default_rng(seeds[d]) for d in DIRECTIONS]
    machines: dict[str, Any] = {"master": master_state(ctl), "slave": slave_state(sl)}
    kernel.run(n, T, T_ns, reference, paths[0], paths[1], rngs[0], rngs[1], reg, *receivers, *session_states, ctl,
               sl, machines["master"], machines["slave"], _CORRUPTION[adaptive], sched, out)
    ideal = ideal_values(reference, ctl.pid.copy(), ctl.gains.zoh)
    fates = {f"fates:{d}": path.fates[:path.scalars[0]["fates"], :6]  # short is 0: every datagram has a seq
             for d, path in zip(DIRECTIONS, paths, strict=True)}
    logged = out.arrivals_logged
    arrays = {"master_f": out.master_f, "master_i": out.master_i, "slave_f": out.slave_f, "slave_i": out.slave_i,
              **fates, "arrivals:slave": out.arrivals_slave[:logged[0]],
              "arrivals:master": out.arrivals_master[:logged[1]], "ideal": ideal}
    endpoint_stats = _endpoint_stats({name: state.machine[0] for name, state in machines.items()}, out.statuses,
                                     receivers, session_states, sessions, n, sched)
    link_stats = {d: {"seed": seeds[d], **stats_of(path).as_dict()} for d, path in zip(DIRECTIONS, paths, strict=True)}
    return CompiledRun(config, sessions, dict(seeds), n, endpoint_stats, link_stats, arrays)


def schedule_for(config: Config) -> Any:
    """The kernel's Schedule for `config` (common/adaptive.py): its blocks kept for every tick."""
    from telemu.common.adaptive import schedule
    from telemu.master.adaptive import NO_DELAYED, delayed_model
    from telemu.master.schemes import SCHEMES

    timing = config.timing
    predicts = SCHEMES[config.master.configuration].predicts
    return schedule(timing, delayed_model(timing.control_ticks) if predicts else NO_DELAYED, predicts, timing.ticks)


def _endpoint_stats(machines, statuses, receivers, session_states, sessions, n, sched) -> dict[str, dict[str, Any]]:
    """What the cores' stats() would say of the endpoints, from their machines' records (with each
    side's own count), the receivers' statuses, regulators and sessions, and the Schedule."""
    from telemu.common.regulator import switch_stats
    from telemu.master.adaptive import leader_stats

    out = {}
    for r, (name, peer) in enumerate((("slave", "master"), ("master", "slave"))):
        reg = receivers[r].scalars[0]
        counts = {STATUSES[i]: int(c) for i, c in enumerate(statuses[r]) if c}
        delivered = {Status.OK.value, Status.DUPLICATE.value}
        regulator = {f: int(reg[f]) for f in STATS_FIELDS}
        adopted = session_states[r].scalars[0]["adopted"]
        stats = {
            "session": sessions[name], "peer_session": sessions[peer] if adopted else None,
            "sent": n, "received": sum(counts.get(s, 0) for s in delivered),
            "duplicates": counts.get(Status.DUPLICATE.value, 0),
            "rejected": {s: c for s, c in sorted(counts.items()) if s not in delivered},
            "resyncs": 0, "state_changes": int(machines[name]["transitions"]), "regulator": regulator,
        }
        if sched.on:
            stats.update(switch_stats(receivers[r]))
        side_count = "nonfinite_u" if name == "master" else "invalid_ticks"
        stats[side_count] = int(machines[name][side_count])
        if sched.on and name == "master":
            stats.update(leader_stats(sched.leader, sched.decisions))
        out[name] = stats
    return out
