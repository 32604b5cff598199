"""The netem process: two real UDP sockets around two `Link` cores (SPEC §8).

    master --> [bind]  netem  [slave-bind] --> slave
    master <-- [bind]  netem  [slave-bind] <-- slave

Datagrams from the master arrive on `bind` and leave towards the slave from
`slave-bind`, and the reverse; so each endpoint has exactly one peer, netem.
A datagram is handed to its link the moment it arrives and released when
the clock reaches its scheduled time, never before.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import sys
import time

from common import recording as rec
from common.config import load_config
from common.schema import ConfigError
from common.shell import (Shutdown, Telemetry, add_common_arguments, clock_for, datagrams_from,
                          default_epoch, parse_address, resolve, run, udp_socket)
from common.ticker import DeadlineWaiter, Lateness
from netem import control as netem_control
from netem.control import MAX_REQUEST_BYTES
from netem.core import Link

TELEMETRY_PERIOD_NS = 1_000_000_000 // 15
IDLE_WAIT_NS = 5_000_000


def arguments() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="telemu netem", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bind", type=parse_address, required=True, metavar="HOST:PORT",
                   help="where the master sends")
    p.add_argument("--peer", type=parse_address, required=True, metavar="HOST:PORT",
                   help="the master's address")
    p.add_argument("--slave-bind", type=parse_address, required=True, metavar="HOST:PORT",
                   help="where the slave sends")
    p.add_argument("--slave-peer", type=parse_address, required=True, metavar="HOST:PORT",
                   help="the slave's address")
    p.add_argument("--control", type=parse_address, default=None, metavar="HOST:PORT",
                   help="a local UDP address for live control: read stats, change impairments "
                        "(netem/control.py; `telemu ctl`)")
    add_common_arguments(p)
    return p


def link_counts(link: Link) -> dict:
    """One direction's seed and counts, as telemetry and netem_stats.json carry them."""
    return {"seed": link.seed, **link.stats.as_dict()}


async def serve(args: argparse.Namespace) -> int:
    config = load_config(args.config, args.overrides)
    shutdown = Shutdown(args.parent_pid)
    shutdown.install(asyncio.get_running_loop())
    clock = clock_for(args.clock)
    t0 = args.epoch_ns if args.epoch_ns is not None else default_epoch(clock)
    stop_at = t0 + round(args.duration * 1e9) if args.duration is not None else None
    master_side = udp_socket(args.bind)
    slave_side = udp_socket(args.slave_bind)
    control = udp_socket(args.control) if args.control else None
    master_addr, slave_addr = resolve(args.peer), resolve(args.slave_peer)
    links = {d: Link(getattr(config.netem, d), config.link_seed(d))
             for d in ("master_to_slave", "slave_to_master")}
    m2s, s2m = links["master_to_slave"], links["slave_to_master"]
    # Where each direction's packets come from, and where they go, from which socket.
    routes = {master_side: (master_addr, m2s), slave_side: (slave_addr, s2m)}
    exits = {"master_to_slave": (slave_side, slave_addr), "slave_to_master": (master_side, master_addr)}
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    fates = rec.CsvLog(out / rec.NETEM_CSV, rec.NETEM_COLUMNS)
    release_lateness = Lateness(config.T_ns)
    counts = {"foreign": 0, "send_errors": 0, "recv_errors": 0, "early": 0, "control_requests": 0}
    telemetry = Telemetry(args.telemetry)
    # No spin: netem waits once per packet, not once per tick, and the VM's ~50 µs
    # wake-up latency already keeps its p50 well under the floor's (docs/performance.md).
    waiter = DeadlineWaiter(clock, spin_ns=0)
    started_wall = started_cpu = None

    def drain(sock: socket.socket) -> None:
        if sock is control:
            serve_control(sock)
            return
        source, link = routes[sock]
        for data in datagrams_from(sock, source, counts):
            link.submit(data, clock() - t0)

    def serve_control(sock: socket.socket) -> None:
        while True:
            try:
                request, addr = sock.recvfrom(MAX_REQUEST_BYTES + 1)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                counts["recv_errors"] += 1
                return
            counts["control_requests"] += 1
            try:
                sock.sendto(netem_control.handle(request, links), addr)
            except OSError:
                counts["send_errors"] += 1

    def release() -> None:
        now = clock() - t0
        for direction, link in links.items():
            due = link.next_release_ns()
            if due is None or due > now:
                continue
            sock, addr = exits[direction]
            for data in link.release_due(now):
                try:
                    sock.sendto(data, addr)
                except OSError:
                    counts["send_errors"] += 1

    def record_fates() -> None:
        for direction, link in links.items():
            for fate in link.fates:
                fates.write((direction,) + fate)
                if fate[4] >= 0:  # released: delivered, a duplicate, or corrupted
                    if fate[4] < fate[3]:
                        counts["early"] += 1
                    release_lateness.add(fate[4] - fate[3])
            link.fates.clear()

    release_lateness.warm_up()
    telemetry.send({"p": "netem", "event": "ready", "pid": os.getpid()})
    next_telemetry = clock()
    sockets = (master_side, slave_side) + ((control,) if control else ())
    try:
        while not shutdown.requested and (stop_at is None or clock() < stop_at):
            target = min(clock() + IDLE_WAIT_NS, next_telemetry)
            for link in (m2s, s2m):
                due = link.next_release_ns()
                if due is not None and t0 + due < target:
                    target = t0 + due
            # The wait hands in every datagram select reports; one that arrives after its
            # last select is reported by the next wait, microseconds later.
            await waiter.wait(target, sockets, drain)
            release()
            record_fates()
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
                                "control": counts["control_requests"],
                                "links": {d: link_counts(l) for d, l in links.items()}})
    finally:
        for link in links.values():
            link.abandon_queued()
        record_fates()
        fates.close()
        rec.write_json(out / "netem_stats.json", {
            "name": "netem", "stopped_by": shutdown.reason or "duration", "epoch_ns": t0,
            "seeds": {d: l.seed for d, l in links.items()},
            "links": {d: link_counts(l) for d, l in links.items()},
            "release_lateness_us": release_lateness.summary_us(),
            "cpu_s": time.process_time() - started_cpu if started_cpu is not None else 0.0,
            "wall_s": time.monotonic() - started_wall if started_wall is not None else 0.0,
            **counts})
        telemetry.send({"p": "netem", "event": "done"})
        master_side.close()
        slave_side.close()
        if control:
            control.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    args = arguments().parse_args(argv)
    try:
        load_config(args.config, args.overrides)
    except ConfigError as e:
        print(f"telemu netem: {e}", file=sys.stderr)
        return 2
    return run(serve(args))
