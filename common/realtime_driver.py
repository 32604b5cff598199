"""The real-time driver of an endpoint core (master or slave): sockets, deadlines, files.

It feeds the core the datagrams from its UDP socket with the clock, runs
`core.tick(k)` at absolute deadlines t0 + k T, sends what the core returns
and writes the rows. It calls nothing but the `Endpoint` contract
(common/endpoint.py); the virtual-time driver (telemu/virtual_driver.py)
calls the same methods on the same objects.

A full or failing disk ends the run cleanly: the loop stops, whatever could
be written is kept, and the process says why on stderr and exits 1.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import secrets
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, cast

from telemu.common import recording as rec
from telemu.common.compiled_batch import BATCH_TICKS, SIDE
from telemu.common.compiled_side import LoopReport, load_compiled
from telemu.common.config import LoopTiming
from telemu.common.endpoint import Arrival, Endpoint
from telemu.common.process import (
    TELEMETRY_HZ,
    Address,
    DatagramReader,
    Shutdown,
    StartupError,
    Telemetry,
    add_common_arguments,
    go,
    parse_address,
    parse_bind,
    prepare_event_loop,
    refuse,
    resolve,
    run,
    say,
    start,
    udp_socket,
)
from telemu.common.readiness import NotReady
from telemu.common.schema import ConfigError
from telemu.common.ticker import DeadlineWaiter, Lateness

EXIT_OK, EXIT_FAILED = 0, 1

MakeCore = Callable[[dict[str, Any], int, "bytes | None"], "tuple[Endpoint, LoopTiming]"]
"""(config table, session id, data key) -> the core and its loop timing."""
MakeSide = Callable[[Endpoint, "bytes | None"], "list[SideInput]"]
"""(core, local key) -> the side inputs the process reads before each tick."""
MakeFast = Callable[[Endpoint, "bytes | None", dict], "FastLoop | str"]
"""(core, data key, its I/O: sock, peer, side, clock, t0, period_ns) -> a compiled loop, or why not."""


class SideInput(Protocol):
    """A local socket read just before each tick (the master's operator port)."""

    sock: socket.socket

    def poll(self) -> None: ...

    def stats(self) -> dict[str, int]: ...


@dataclass
class Wiring:
    """Where an endpoint process talks and writes; built and checked by its shell before the run."""

    prog: str
    sock: socket.socket
    peer: Address
    clock: Callable[[], int]
    clock_name: str
    t0: int
    out: Path
    telemetry: Telemetry
    parent_pid: int | None
    rows: Any
    """The per-tick rows, opened before the run (and `lateness_us` last)."""
    arrivals: Any
    """The arrival log, opened before the run."""
    side: list[SideInput] = field(default_factory=list)
    refused_before_go: dict[str, int] = field(default_factory=dict)
    """What arrived on the telemetry socket before the go and was not it (common/readiness.py)."""


async def drive(core: Endpoint, wire: Wiring, n_ticks: int, period_ns: int,
                telemetry_phase: Callable[[], int] = lambda: 0, fast: FastLoop | str | None = None) -> int:
    """Tick `core` in real time until the duration ends or a signal arrives; the exit status.

    Telemetry goes out on ticks k with (k - telemetry_phase()) % every == 0, so the
    launcher can pair the slave's tick k with the master's tick k - L_c, even while
    the adaptive regulator moves L_c.

    With `fast`, a compiled loop (common/compiled_records.py), the ticks run compiled in
    batches, and the loop writes its own rows and arrivals, telemetry and stats, as the core
    would have (docs/realtime.md). A string instead of a loop says why the Python loop runs.
    """
    name = core.name
    # The compiled loop's methods run only while loop.compiled (LoopReport), which only a FastLoop sets.
    compiled = cast(FastLoop, fast)
    shutdown = Shutdown(wire.parent_pid)
    shutdown.install(asyncio.get_running_loop())
    clock, t0, sock, peer, telemetry = wire.clock, wire.t0, wire.sock, wire.peer, wire.telemetry
    rows, arrivals = wire.rows, wire.arrivals
    lateness = Lateness(period_ns)
    waiter = DeadlineWaiter(clock)
    counts = {"foreign": 0, "send_errors": 0, "recv_errors": 0}
    every = max(1, round(1e9 / TELEMETRY_HZ / period_ns))
    failure = ""
    loop = LoopReport(fast if fast is not None else "this process has no compiled loop")
    # A batch is handed to the core in the gap before the next deadline: fewer ticks when they are shorter.
    batch_ticks = max(1, min(BATCH_TICKS, period_ns * BATCH_TICKS // 1_000_000))
    # CPU and wall time are counted from the first tick: start-up is not the 1 kHz load.
    started_wall = started_cpu = None

    reader = DatagramReader(sock, peer, counts)

    def drain() -> None:
        for data in reader.read():
            arrivals.write(core.receive(data, clock() - t0))

    def finish(k: int, row: Any, late: int) -> None:
        """What follows every tick of the Python loop: its row, its lateness, and now and then
        telemetry (`after_batch` does the same once a compiled batch)."""
        nonlocal started_wall, started_cpu
        lateness.add(late)
        rows.write(row + (late / 1e3,))
        if started_wall is None:
            started_wall, started_cpu = time.monotonic(), time.process_time()
        if (k - telemetry_phase()) % every == 0:
            send_telemetry(k)
        if k % 1000 == 0:
            shutdown.check_parent()

    def send_telemetry(k: int) -> None:
        """Tick k's telemetry, once it has run; the files are flushed on the same schedule."""
        now_s = k * period_ns / 1e9
        rows.maybe_flush(now_s)
        arrivals.maybe_flush(now_s)
        telemetry.send({"p": name, "k": k, "t": now_s, "late_p99_us": lateness.recent_p99_us(),
                        "overruns": lateness.overruns,
                        **(compiled if loop.compiled else core).telemetry()})

    def python_tick(k: int, late: int) -> None:
        """Tick k in Python, once it has waited and its datagrams are in."""
        for side in wire.side:
            side.poll()
        datagram, row = core.tick(k, clock() - t0)
        try:
            sock.sendto(datagram, peer)
        except OSError:
            counts["send_errors"] += 1
        finish(k, row, late)

    def take_records(start: int, reached: int) -> None:
        """Write the compiled loop's batch of ticks start..reached-1, as the core would have."""
        arrivals.write_many(compiled.arrival_records())
        rows.write_many(compiled.row_records(start, reached))
        after_batch(start, reached)

    def after_batch(start: int, reached: int) -> None:
        """What `finish` does tick by tick, done once a batch with the same result: the lateness
        added in order, and the telemetry of the batch's last tick, the only one that can be due
        (a batch ends there)."""
        nonlocal started_wall, started_cpu
        if started_wall is None:
            started_wall, started_cpu = time.monotonic(), time.process_time()
        batch = compiled.batch
        lateness.add_many(batch.arrays.ticks["lateness_ns"][:reached - start].tolist())
        if reached > start:
            last = reached - 1
            if (last - telemetry_phase()) % every == 0:
                send_telemetry(last)
            if last // 1000 != (start - 1) // 1000:  # a multiple of 1000 in the batch, as `finish` checks
                shutdown.check_parent()
        batch.take_counts(counts)

    k = phase = late = 0
    gc.freeze()  # what start-up made lives for the run: the collector need not scan it each pass
    try:
        while k < n_ticks and not shutdown.requested:
            if loop.compiled:
                # A batch ends at a telemetry tick, so the dashboard hears from the loop on time.
                to_telemetry = (telemetry_phase() - k) % every
                k_end = min(n_ticks, k + min(batch_ticks, to_telemetry + 1))
                start = k
                k, why, late = compiled.run(k, k_end, phase, late)
                phase = 0
                take_records(start, k)
                if why == SIDE:  # tick k has waited and read
                    if loop.compiled:
                        for side in wire.side:
                            side.poll()
                        phase = 1  # the loop goes on with its tick
                    else:
                        drain()
                        python_tick(k, late)
                        k += 1
                await asyncio.sleep(0)  # signals and the loop's own callbacks
                continue
            # Arrivals wait in the socket and are all handed in just before the tick's
            # playout, so waking for each one would change nothing but the CPU load.
            late = await waiter.wait(t0 + k * period_ns)
            drain()
            python_tick(k, late)
            k += 1
    except OSError as e:  # the run directory's disk is full or failing
        failure = f"cannot write the run directory: {e.strerror or e} ({getattr(e, 'filename', '') or wire.out})"
        say(wire.prog, failure)
    finally:
        for log in (rows, arrivals):
            try:
                log.close()
            except OSError as e:
                failure = failure or f"cannot write {log.path}: {e.strerror or e}"
        wall = time.monotonic() - started_wall if started_wall is not None else 0.0
        cpu = time.process_time() - started_cpu if started_cpu is not None else 0.0
        side_counts: dict[str, int] = {}
        for side in wire.side:
            side_counts.update(side.stats())
        stats = {
            **(compiled if loop.started else core).stats(), "name": name, "ticks": k, "rows": rows.rows,
            "stopped_by": "failure" if failure else shutdown.reason or "duration", "failure": failure,
            "epoch_ns": t0, "clock": wire.clock_name, "lateness_us": lateness.summary_us(),
            "overruns": lateness.overruns, "cpu_s": cpu, "wall_s": wall, **counts, **side_counts,
            "loop": loop.stats(("compiled_ticks", compiled.ticks if loop.started else 0), "fallback_tick"),
            "refused_before_go": wire.refused_before_go,
        }
        try:
            rec.write_json(wire.out / f"{name}_stats.json", stats)
        except OSError as e:
            if not failure:
                failure = f"cannot write {name}_stats.json: {e.strerror or e}"
                say(wire.prog, failure)
        telemetry.send({"p": name, "event": "done", "ticks": k})
        telemetry.close()
        sock.close()
        for side in wire.side:
            side.sock.close()
    return EXIT_FAILED if failure else EXIT_OK


class FastLoop(Protocol):
    """A compiled loop (common/compiled_records.py), as the driver sees it."""

    batch: Any
    ticks: int

    def run(self, k: int, k_end: int, phase: int, late: int) -> tuple[int, int, int]: ...

    def arrival_records(self) -> list[tuple]: ...

    def row_records(self, start: int, reached: int) -> list[tuple]: ...

    def telemetry(self) -> dict[str, Any]: ...

    def stats(self) -> dict[str, Any]: ...

    def set_epoch(self, t0: int) -> None: ...


def endpoint_arguments(prog: str, description: str) -> argparse.ArgumentParser:
    """The command line of `telemu master` and `telemu slave`."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--bind", type=parse_bind, required=True, metavar="HOST:PORT",
                   help="the local UDP address to receive on (or fd:N, a socket handed down)")
    p.add_argument("--peer", type=parse_address, required=True, metavar="HOST:PORT",
                   help="where to send, and the only address datagrams are accepted from")
    add_common_arguments(p, runs_until="the config's run.duration_s")
    return p


def launch_endpoint(name: str, prog: str, args: argparse.Namespace, make_core: MakeCore,
                    make_side: MakeSide | None = None,
                    telemetry_phase: Callable[[Any], int] = lambda side: 0,
                    make_fast: MakeFast | None = None) -> int:
    """Everything an endpoint process does: check what it was given, prepare everything the run
    needs (its core, sockets, files and loop), wait for the go (common/readiness.py), then drive
    its core.

    A bad config, key, directory or address is one line on stderr and exit 2, before anything
    runs; a process that cannot be ready in time for its epoch is one line and exit 1.
    """
    try:
        started = start(args)
        started.doing(name, "building its core")
        core, timing = make_core(started.table, secrets.randbits(32), started.key("data"))
        started.doing(name, "opening its sockets and files")
        sock = udp_socket(args.bind, "--bind")
        peer = resolve(args.peer, "--peer")
        side = make_side(core, started.key("local")) if make_side else []
        rows, arrivals = open_logs(args.out, core, started.file_format)
    except (ConfigError, StartupError) as e:
        return refuse(prog, e, args)
    io = {"sock": sock, "peer": peer, "side": side[0].sock if side else None, "clock": args.clock, "t0": 0,
          "period_ns": timing.T_ns}
    fast = fast_loop(make_fast, core, started, io)
    started.doing(name, "loading what its Python loop calls")
    warm_up(make_core, started.table, started.key("data"))
    prepare_event_loop()
    try:
        t0 = go(started, args, name, "Python: " + fast if isinstance(fast, str) else "compiled", [(name, sock, peer)])
    except NotReady as e:
        say(prog, str(e))
        for log in (rows, arrivals):
            log.close()
        return EXIT_FAILED
    if not isinstance(fast, str):
        fast.set_epoch(t0)
    wiring = Wiring(prog, sock, peer, started.clock, args.clock, t0, args.out, started.telemetry,
                    args.parent_pid, rows, arrivals, side, started.refused_before_go)
    ticking = core if isinstance(fast, str) else fast  # what steps the regulator: the core, or its compiled loop
    return run(drive(core, wiring, timing.ticks, timing.T_ns, lambda: telemetry_phase(ticking), fast))


WARM_UP_TICKS = 3


def warm_up(make_core: MakeCore, table: dict[str, Any], key: bytes | None) -> None:
    """Run a few ticks of a core of its own, datagrams in and out, before the epoch: every compiled
    function the Python loop calls is loaded from numba's cache (or compiled, the first time on a
    machine) now, not in the run's first ticks."""
    core, timing = make_core(table, 1, key)
    warm_up_core(core, timing.T_ns)


def warm_up_core(core: Any, T_ns: int) -> None:
    """A few ticks of `core` (a master or slave core), a datagram from its peer before each."""
    for k in range(WARM_UP_TICKS):
        now = k * T_ns
        core.receive(core.peer_datagram(k, now), now)
        core.tick(k, now)
    core.stats()
    core.telemetry()


def open_logs(out: Path, core: Endpoint, file_format: str) -> tuple[Any, Any]:
    """An endpoint's rows (with their lateness) and arrival log, opened; StartupError if not."""
    try:
        return (rec.open_log(out, core.name, core.Row, file_format, ((rec.LATENESS_COLUMN, float),)),
                rec.open_log(out, rec.ARRIVALS[core.name], Arrival, file_format))
    except FileExistsError as e:
        raise StartupError("--out", f"{out} already holds {Path(e.filename).name}: telemu writes a run's "
                                    "files new, never over others; choose another directory") from None
    except OSError as e:
        raise StartupError("--out", f"cannot write to {out}: {e.strerror or e}") from None


def fast_loop(make_fast: MakeFast | None, core: Endpoint, started: Any, io: dict[str, Any]) -> FastLoop | str:
    """The compiled loop run.loop asks for, loaded (or compiled) now; or why the Python loop runs."""
    if started.loop == "python":
        return 'run.loop = "python"'
    if make_fast is None:
        return "this process has no compiled loop"
    started.doing(core.name, "loading its compiled loop")
    return load_compiled(lambda: make_fast(core, started.key("data"), io))
