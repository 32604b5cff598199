"""The netem process, `python -m telemu.netem` or `telemu netem`: real UDP around the netem core.

    master --> [bind]  netem  [slave-bind] --> slave
    master <-- [bind]  netem  [slave-bind] <-- slave

Datagrams from the master arrive on `bind` and leave towards the slave from
`slave-bind`, and the reverse; so each endpoint has exactly one peer, netem.
A datagram is handed to the core (netem/pair.py) with the time it arrived and
released when the clock reaches its scheduled time, never before.

The live control endpoint (netem/control.py) is served between releases,
rate-limited. Without a key it must be on a loopback address.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import time
from pathlib import Path
from typing import Any

from telemu.common import codec
from telemu.common import recording as rec
from telemu.common.compiled_batch import PYTHON, SIDE, take_counts
from telemu.common.compiled_side import LoopReport, load_compiled, unsupported
from telemu.common.directions import DIRECTIONS
from telemu.common.process import (
    MAX_DATAGRAM,
    TELEMETRY_HZ,
    Address,
    DatagramReader,
    Shutdown,
    StartupError,
    Telemetry,
    add_common_arguments,
    clock_for,
    go,
    is_loopback,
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
from telemu.netem.config import LinkConfig, Slot, setup_from_table
from telemu.netem.control import MAX_REQUEST_BYTES, ControlEndpoint
from telemu.netem.link import Fate, Link
from telemu.netem.models import UniformDelay
from telemu.netem.pair import NetemPair

TELEMETRY_PERIOD_NS = 1_000_000_000 // TELEMETRY_HZ
IDLE_WAIT_NS = 5_000_000
COALESCE_MIN_NS = 2_000_000
"""Below this delay floor netem wakes for each arrival (see `plan` in `serve`)."""
CONTROL_PER_WAKE = 8
"""Control requests read per readable event; the token bucket bounds how many are served."""


def arguments(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bind", type=parse_bind, required=True, metavar="HOST:PORT",
                   help="where the master sends (or fd:N, a socket handed down)")
    p.add_argument("--peer", type=parse_address, required=True, metavar="HOST:PORT",
                   help="the master's address: the only one heard on --bind")
    p.add_argument("--slave-bind", type=parse_bind, required=True, metavar="HOST:PORT",
                   help="where the slave sends (or fd:N)")
    p.add_argument("--slave-peer", type=parse_address, required=True, metavar="HOST:PORT",
                   help="the slave's address: the only one heard on --slave-bind")
    p.add_argument("--control", type=parse_bind, default=None, metavar="HOST:PORT",
                   help="a UDP address for live control (`telemu ctl`, docs/netem.md), or fd:N; "
                        "loopback only unless keyed")
    add_common_arguments(p, runs_until="a signal")
    return p


class Watch:
    """What netem's wait watches (see `plan` in `serve`)."""

    ahead_ns = 0
    """How long arrivals may wait unread in their sockets; 0: wake for each."""
    sockets: tuple[socket.socket, ...] = ()


class Wires:
    """netem's sockets, the peers they hear, and where each direction leaves."""

    def __init__(self, args: argparse.Namespace):
        self.master_side = udp_socket(args.bind, "--bind")
        self.slave_side = udp_socket(args.slave_bind, "--slave-bind")
        self.master: Address = resolve(args.peer, "--peer")
        self.slave: Address = resolve(args.slave_peer, "--slave-peer")
        self.control = udp_socket(args.control, "--control") if args.control is not None else None
        # Where each direction's packets leave, from which socket.
        self.exits = {"slave": (self.slave_side, self.slave), "master": (self.master_side, self.master)}

    def close(self) -> None:
        for s in (self.master_side, self.slave_side, self.control):
            if s is not None:
                s.close()


async def serve(prog: str, args: argparse.Namespace, pair: NetemPair, wires: Wires,
                control: ControlEndpoint, telemetry: Telemetry, t0: int, T_ns: int,
                fates: Any, fast: Any,
                refused_before_go: dict[str, int] | None = None) -> int:
    """Serve both directions from the epoch t0 until the duration or a signal; the exit status.
    `fates` is the open fate log, `fast` the compiled loop (or why the Python loop runs)."""
    shutdown = Shutdown(args.parent_pid)
    shutdown.install(asyncio.get_running_loop())
    clock = clock_for(args.clock)
    stop_at = t0 + round(args.duration * 1e9) if args.duration is not None else None
    out: Path = args.out
    release_lateness = Lateness(T_ns)
    counts = {"foreign": 0, "send_errors": 0, "recv_errors": 0, "early": 0, "control_requests": 0}
    # No spin: netem waits once per release, not once per tick, and the VM's ~50 µs
    # wake-up latency already keeps its p50 well under the floor's (docs/performance-log.md).
    waiter = DeadlineWaiter(clock, spin_ns=0)
    started_wall = started_cpu = None
    next_telemetry = clock()
    failure = ""
    readers = {wires.master_side: ("master", DatagramReader(wires.master_side, wires.master, counts, stamped=True)),
               wires.slave_side: ("slave", DatagramReader(wires.slave_side, wires.slave, counts, stamped=True))}

    def read_arrivals(sock: socket.socket) -> None:
        sender, reader = readers[sock]
        for data, arrival in reader.read_stamped(clock):
            pair.submit(sender, data, arrival - t0)

    def on_readable(sock: socket.socket) -> None:
        if sock is wires.control:
            serve_control(sock)
            plan()
        else:
            read_arrivals(sock)

    def plan() -> None:
        """Whether to wake for each arrival, or let arrivals wait in their sockets.

        No packet leaves sooner than the delay model's floor after it came, and the kernel
        stamps each arrival; so when the floor is long enough netem need not wake for
        arrivals at all: it reads them, at their stamps, whenever it wakes, and wakes at
        least every half floor. That halves its wake-ups (docs/performance-log.md)."""
        floor = pair.min_delay_ns()
        stamped = all(reader.stamped for _, reader in readers.values())
        watch.ahead_ns = min(floor // 2, IDLE_WAIT_NS) if stamped and floor >= COALESCE_MIN_NS else 0
        watched = () if watch.ahead_ns else (wires.master_side, wires.slave_side)
        watch.sockets = watched + ((wires.control,) if wires.control else ())

    def serve_control(sock: socket.socket) -> None:
        for _ in range(CONTROL_PER_WAKE):
            try:
                request, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                counts["recv_errors"] += 1
                return
            counts["control_requests"] += 1
            reply = control.handle(request[:MAX_REQUEST_BYTES + 1], clock(), time.time_ns())
            if reply is not None:
                try:
                    sock.sendto(reply, addr)
                except OSError:
                    counts["send_errors"] += 1

    def release() -> None:
        for receiver, data in pair.release_due(clock() - t0):
            sock, addr = wires.exits[receiver]
            try:
                sock.sendto(data, addr)
            except OSError:
                counts["send_errors"] += 1

    def record_fates(taken: list[Fate] | None = None) -> None:
        taken = pair.take_fates() if taken is None else taken
        fates.write_many(taken)
        # Released: delivered, a copy, or corrupted. Earlier than scheduled would be a bug.
        late = [f.released_ns - f.scheduled_ns for f in taken if f.released_ns >= 0]
        counts["early"] += sum(1 for x in late if x < 0)
        release_lateness.add_many(late)

    def after_wake() -> None:
        nonlocal started_wall, started_cpu, next_telemetry
        now = clock()
        if started_wall is None and now >= t0:
            started_wall, started_cpu = time.monotonic(), time.process_time()
        if now >= next_telemetry:
            next_telemetry = now + TELEMETRY_PERIOD_NS
            fates.maybe_flush((now - t0) / 1e9)
            shutdown.check_parent()
            telemetry.send({"p": "netem", "t": (now - t0) / 1e9,
                            "release_p99_us": release_lateness.recent_p99_us(),
                            "early": counts["early"], "foreign": counts["foreign"],
                            "control": counts["control_requests"], "links": pair.stats()})

    def hand_over(why: int) -> None:
        """Write the compiled loop's batch of fates (and give the pair what it needs if it goes on)."""
        if why == PYTHON:  # the pair goes on from here, with the arrival the loop left to it
            fast.hand_to(pair, last_arrival=True)
        record_fates(fast.fates_in_order())
        take_counts(fast.buffers.counts, counts)
        fast.clear()

    watch = Watch()
    plan()
    loop = LoopReport(fast)
    batches = 0
    try:
        while not shutdown.requested and (stop_at is None or clock() < stop_at):
            if loop.compiled:
                # A batch ends where the next release leaves time to write it, about every
                # batch_ns (netem/compiled_loop.py); at the latest a little after the telemetry is due.
                batch_ns = fast.pace.batch_ns
                soft = min(clock() + batch_ns, next_telemetry)
                hard = soft + batch_ns if stop_at is None else min(soft + batch_ns, stop_at)
                why = fast.run(soft, hard, watch.ahead_ns, IDLE_WAIT_NS)
                batches += 1
                now_s = (clock() - t0) / 1e9
                hand_over(why)
                if why == PYTHON:
                    loop.fall_back(now_s, "the compiled loop's pool of queued copies is full")
                elif why == SIDE:
                    configs = [link.config for link in pair.links.values()]
                    if wires.control is not None:  # SIDE: the control socket is readable
                        serve_control(wires.control)
                    plan()
                    if [link.config for link in pair.links.values()] != configs:
                        fast.hand_to(pair)  # the change applies as it would have in Python
                        loop.fall_back(now_s, "a live control request changed a link")
                after_wake()
                await asyncio.sleep(0)  # signals and the event loop's own callbacks
                continue
            target = min(clock() + (watch.ahead_ns or IDLE_WAIT_NS), next_telemetry)
            due = pair.next_release_ns()
            if due is not None and t0 + due < target:
                target = t0 + due
            # The wait hands in every datagram select reports; one that arrives after its
            # last select is reported by the next wait, microseconds later.
            await waiter.wait(target, watch.sockets, on_readable)
            if watch.ahead_ns:
                for sock in readers:
                    read_arrivals(sock)
            release()
            record_fates()
            after_wake()
    except OSError as e:  # the run directory's disk is full or failing
        failure = f"cannot write the run directory: {e.strerror or e}"
        say(prog, failure)
    except Exception as e:  # a bug: say so in the stats, not "duration"
        failure = f"internal error: {type(e).__name__}: {e}"
        say(prog, failure)
        raise
    finally:
        if loop.compiled:
            fast.hand_to(pair)  # the queues, to be logged as undelivered, and the counts
        pair.abandon_queued()
        try:
            record_fates()
            fates.close()
        except OSError as e:
            failure = failure or f"cannot write {fates.path.name}: {e.strerror or e}"
        stats = {
            "name": "netem", "stopped_by": "failure" if failure else shutdown.reason or "duration",
            "failure": failure, "epoch_ns": t0, "seeds": {d: pair.links[d].seed for d in DIRECTIONS},
            "links": pair.stats(), "release_lateness_us": release_lateness.summary_us(),
            "cpu_s": time.process_time() - started_cpu if started_cpu is not None else 0.0,
            "wall_s": time.monotonic() - started_wall if started_wall is not None else 0.0,
            "control": control.counts, **counts,
            "loop": loop.stats(("compiled_batches", batches), "fallback_s"),
            "refused_before_go": refused_before_go or {}}
        try:
            rec.write_json(out / "netem_stats.json", stats)
        except OSError as e:
            if not failure:
                failure = f"cannot write netem_stats.json: {e.strerror or e}"
                say(prog, failure)
        telemetry.send({"p": "netem", "event": "done"})
        telemetry.close()
        wires.close()
    return 1 if failure else 0


def main(argv: list[str] | None = None, prog: str = "python -m telemu.netem") -> int:
    args = arguments(prog).parse_args(argv)
    try:
        started = start(args)
        started.doing("netem", "building its core")
        setup = setup_from_table(started.table)
        wires = Wires(args)
        if wires.control is not None and started.secret is None and not is_loopback(wires.control):
            raise StartupError("--control", "without a key, live control is only offered on a "
                                            "loopback address (docs/security.md)")
        pair = NetemPair(setup)
        started.doing("netem", "opening its files")
        fates = open_fates(args.out, started.file_format)
    except (ConfigError, StartupError) as e:
        return refuse(prog, e, args)
    control = ControlEndpoint(pair, started.key("control", per_run=False))
    started.doing("netem", "warming up its Python loop")
    warm_up()
    if started.loop == "python":
        fast: Any = 'run.loop = "python"'
    else:
        started.doing("netem", "loading its compiled loop")
        fast = load_compiled(lambda: compiled_netem(pair, wires, args.clock, 0))
    prepare_event_loop()
    try:
        t0 = go(started, args, "netem", "Python: " + fast if isinstance(fast, str) else "compiled",
                [("netem-master", wires.master_side, wires.master), ("netem-slave", wires.slave_side, wires.slave)])
    except NotReady as e:
        say(prog, str(e))
        fates.close()
        return 1
    if not isinstance(fast, str):
        fast.set_epoch(t0)
    return run(serve(prog, args, pair, wires, control, started.telemetry, t0, setup.T_ns, fates, fast,
                     started.refused_before_go))


WARM_UP_LINKS = (
    LinkConfig(rate_kbps=1000.0, duplicate=0.5, corrupt=0.5, seed=1),
    LinkConfig(semantics="tc", delay=UniformDelay(1.0, 2.0), duplicate=0.5, corrupt=0.5,
               slot=Slot(min_ms=1.0, max_ms=2.0), seed=1),
)
"""Both packet paths, every branch the Python loop may take (a direction can turn to tc's
semantics live, netem/control.py)."""


def warm_up() -> None:
    """Every compiled function netem's Python loop calls, loaded from numba's cache (or compiled,
    the first time on a machine) before the epoch, not when the Python loop takes over in the
    middle of a run: links of its own take a few datagrams, release them, and give them up."""
    for config in WARM_UP_LINKS:
        link = Link("master_to_slave", config, 1)
        for k in range(8):
            link.submit(codec.encode(codec.Kind.CONTROL, 1, k, 0, [0.0]), k * 1_000_000)
            link.release_due(k * 1_000_000 + 500_000)
        link.release_due(10**9)
        link.abandon_queued()
        _ = link.stats


def open_fates(out: Path, file_format: str) -> Any:
    """netem's fate log, opened; StartupError if it cannot be."""
    try:
        return rec.open_log(out, rec.NETEM, Fate, file_format)
    except OSError as e:
        raise StartupError("--out", f"cannot write to {out}: {e.strerror or e}") from None


def compiled_netem(pair: NetemPair, wires: Wires, clock: str, t0: int) -> Any:
    """netem's compiled loop (netem/compiled_loop.py), or why not; numba loads only when it may run."""
    why = unsupported(None, wires.master_side, wires.slave_side)
    if why is not None:
        return why
    from telemu.netem.compiled_loop import compiled_netem as build

    return build(pair, wires, clock, t0)
