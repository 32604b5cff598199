"""The process shell shared by master and slave: sockets, ticks, files, telemetry, signals.

This is the thin asyncio layer around a core (`MasterCore` or `SlaveCore`):
it reads datagrams from a real UDP socket and hands them to the core with
the clock, runs `core.tick(k)` at absolute deadlines t0 + k T, sends what
the core returns, and writes the rows. The core never sees a socket or a
clock.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import math
import os
import signal
import socket
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import msgpack

from common import recording as rec
from common.config import Config, load_config
from common.ticker import DeadlineWaiter, Lateness, die_with_parent, set_timer_slack

TELEMETRY_HZ = 15
MAX_OPERATOR_RAD = 100.0
"""Operator references beyond this many rad are refused."""
MAX_DATAGRAM = 2048


def parse_address(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def udp_socket(bind: tuple[str, int]) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind(bind)
    sock.setblocking(False)
    return sock


def resolve(address: tuple[str, int]) -> tuple[str, int]:
    """The address as recvfrom reports it (an IP, not a name)."""
    return socket.gethostbyname(address[0]), address[1]


class Telemetry:
    """Fire-and-forget msgpack datagrams to the launcher; never blocks, never raises."""

    def __init__(self, address: tuple[str, int] | None):
        self.address = address
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if address else None
        if self._sock:
            self._sock.setblocking(False)
        self.dropped = 0

    def send(self, message: dict[str, Any]) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(msgpack.packb(message, use_bin_type=True), self.address)
        except OSError:
            self.dropped += 1


def clock_for(name: str) -> Callable[[], int]:
    """The shared clock: monotonic on one host, the (user-synchronised) wall clock across hosts."""
    return time.monotonic_ns if name == "monotonic" else time.time_ns


def add_common_arguments(p: argparse.ArgumentParser) -> None:
    """The options every process takes, besides its addresses."""
    p.add_argument("--config", default=None, help="a TOML file or preset name (default: paper-asp-noload)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides")
    p.add_argument("--clock", choices=("monotonic", "wall"), default="wall",
                   help="monotonic on one host (the launcher's choice); wall across hosts (NTP/PTP)")
    p.add_argument("--epoch-ns", type=int, default=None,
                   help="t0 on --clock, shared by all processes (default: the next whole second + 2 s)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="run for S seconds (default: the config's run.duration_s; netem: until a signal)")
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR", help="where to write files")
    p.add_argument("--telemetry", type=parse_address, default=None, metavar="HOST:PORT")
    p.add_argument("--parent-pid", type=int, default=None,
                   help="exit when this process (the launcher) is gone")


KEY_ENV = "TELEMU_KEY"


def read_key(path: Path | None) -> bytes | None:
    """The shared authentication key: the file's bytes (one trailing newline dropped), else
    $TELEMU_KEY, else None (no authentication). An empty key is refused."""
    if path is not None:
        key = path.read_bytes()
        key = key[:-1] if key.endswith(b"\n") else key
    elif os.environ.get(KEY_ENV):
        key = os.environ[KEY_ENV].encode()
    else:
        return None
    if not key:
        raise ValueError(f"the key in {path or KEY_ENV} is empty")
    return key


def process_arguments(prog: str, description: str, operator: bool = False) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--key-file", type=Path, default=None, metavar="PATH",
                   help=f"authenticate every datagram with this shared key (or set ${KEY_ENV}); "
                        "datagrams without a valid tag are counted and dropped")
    if operator:
        p.add_argument("--operator", type=parse_address, default=None, metavar="HOST:PORT",
                       help="a local UDP address for operator commands (telemu run's keyboard)")
    p.add_argument("--bind", type=parse_address, required=True, metavar="HOST:PORT",
                   help="the local UDP address to receive on")
    p.add_argument("--peer", type=parse_address, required=True, metavar="HOST:PORT",
                   help="where to send, and the only address datagrams are accepted from")
    add_common_arguments(p)
    return p


def default_epoch(clock: Callable[[], int]) -> int:
    now = clock()
    return (now // 1_000_000_000 + 3) * 1_000_000_000


def load_process_config(args: argparse.Namespace) -> Config:
    overrides = list(args.overrides)
    if args.duration is not None:
        overrides.append(f"run.duration_s={args.duration!r}")
    return load_config(args.config, overrides)


class Shutdown:
    """Set by SIGINT/SIGTERM, or when the parent has gone."""

    def __init__(self, parent_pid: int | None):
        self.requested = False
        self.reason = ""
        self.parent_pid = parent_pid
        if parent_pid is not None:
            die_with_parent(signal.SIGTERM)

    def install(self, loop: asyncio.AbstractEventLoop) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.request, signal.Signals(sig).name)

    def request(self, reason: str) -> None:
        self.requested = True
        self.reason = self.reason or reason

    def check_parent(self) -> None:
        if self.parent_pid is not None and os.getppid() != self.parent_pid:
            self.request("parent gone")


def datagrams_from(sock: socket.socket, peer: tuple[str, int], counts: dict[str, int]) -> Iterator[bytes]:
    """Every datagram waiting on `sock` from `peer`. Others are counted as `foreign` and
    dropped (SPEC §11: a process hears only its configured peer)."""
    while True:
        try:
            data, addr = sock.recvfrom(MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            counts["recv_errors"] += 1
            return
        if addr != peer:
            counts["foreign"] += 1
            continue
        yield data


INVALID = object()


def parse_operator_command(data: bytes) -> Any:
    """An operator command, msgpack {"r": rad | "hold" | None}, or INVALID; never raises."""
    try:
        r = msgpack.unpackb(data, raw=False)["r"]
    except Exception:  # junk from a local process is refused, never crashes the tick loop
        return INVALID
    if r is None or r == "hold":
        return r
    if isinstance(r, (int, float)) and not isinstance(r, bool) and math.isfinite(r) \
            and abs(r) <= MAX_OPERATOR_RAD:
        return float(r)
    return INVALID


def run(main_coro) -> int:
    """Run a shell's main coroutine on uvloop; returns its exit status."""
    import uvloop

    set_timer_slack(1)
    return uvloop.run(main_coro)


async def run_endpoint(name: str, core: Any, columns: tuple[str, ...], args: argparse.Namespace,
                       config: Config, telemetry_fields: Callable[[Any], dict[str, Any]]) -> int:
    """Tick a master or slave core in real time until the duration ends or a signal arrives."""
    shutdown = Shutdown(args.parent_pid)
    loop = asyncio.get_running_loop()
    shutdown.install(loop)
    clock = clock_for(args.clock)
    t0 = args.epoch_ns if args.epoch_ns is not None else default_epoch(clock)
    period = config.T_ns
    n_ticks = config.ticks
    sock = udp_socket(args.bind)
    peer = resolve(args.peer)
    telemetry = Telemetry(args.telemetry)
    operator = udp_socket(args.operator) if getattr(args, "operator", None) else None
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    rows = rec.CsvLog(out / f"{name}.csv", columns + ("lateness_us",))
    arrivals = rec.CsvLog(out / rec.ARRIVALS_CSV[name], rec.ARRIVAL_COLUMNS)
    lateness = Lateness(period)
    waiter = DeadlineWaiter(clock)
    counts = {"foreign": 0, "send_errors": 0, "recv_errors": 0, "operator_commands": 0,
              "operator_rejected": 0}
    telemetry_every = max(1, round(1e9 / TELEMETRY_HZ / period))
    # CPU and wall time are counted from the first tick: start-up is not the 1 kHz load.
    started_wall = started_cpu = None

    def drain(s: socket.socket) -> None:
        for data in datagrams_from(s, peer, counts):
            arrivals.write(rec.arrival_row(core.receive(data, clock() - t0)))

    def read_operator(s: socket.socket) -> None:
        while True:
            try:
                data = s.recv(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            command = parse_operator_command(data)
            if command is INVALID:
                counts["operator_rejected"] += 1
            elif command == "hold":
                counts["operator_commands"] += 1
                core.hold_operator_reference()
            else:
                counts["operator_commands"] += 1
                core.set_operator_reference(command)

    lateness.warm_up()
    telemetry.send({"p": name, "event": "ready", "pid": os.getpid()})
    k = 0
    try:
        while k < n_ticks and not shutdown.requested:
            # Arrivals wait in the socket and are all handed in just before the tick's
            # playout, so waking for each one would change nothing but the CPU load.
            late = await waiter.wait(t0 + k * period, (), drain)
            drain(sock)
            if operator is not None:
                read_operator(operator)
            datagram, row = core.tick(k, clock() - t0)
            try:
                sock.sendto(datagram, peer)
            except OSError:
                counts["send_errors"] += 1
            lateness.add(late)
            rows.write(row + (late / 1e3,))
            if started_wall is None:
                started_wall, started_cpu = time.monotonic(), time.process_time()
            if k % telemetry_every == 0:
                now_s = k * period / 1e9
                rows.maybe_flush(now_s)
                arrivals.maybe_flush(now_s)
                telemetry.send({"p": name, "k": k, "t": now_s, "late_p99_us":
                                lateness.recent_p99_us(), "overruns": lateness.overruns,
                                "state": core.state.value, **telemetry_fields(core)})
            if k % 1000 == 0:
                shutdown.check_parent()
            k += 1
    finally:
        rows.close()
        arrivals.close()
        wall = time.monotonic() - started_wall if started_wall is not None else 0.0
        cpu = time.process_time() - started_cpu if started_cpu is not None else 0.0
        stats = {
            "name": name, "ticks": k, "rows": rows.rows, "session": core.outbox.session,
            "stopped_by": shutdown.reason or "duration", "epoch_ns": t0, "clock": args.clock,
            "lateness_us": lateness.summary_us(), "overruns": lateness.overruns,
            "cpu_s": cpu, "wall_s": wall,
            "sent": core.outbox.sent, "regulator": dataclasses.asdict(core.regulator.stats),
            "rejected": dict(core.inbox.rejected), "resyncs": core.inbox.resyncs,
            "state_changes": core.machine.transitions, **counts,
        }
        rec.write_json(out / f"{name}_stats.json", stats)
        telemetry.send({"p": name, "event": "done", "ticks": k})
        sock.close()
        if operator is not None:
            operator.close()
    return 0


def endpoint_main(name: str, description: str, make_core: Callable[[Config, int, bytes | None], Any],
                  columns: tuple[str, ...], fields: tuple[str, ...], argv: list[str] | None,
                  operator: bool = False) -> int:
    """`python -m master|slave`: parse, validate the config, and run the core in real time.

    `fields` names the row columns that go out as telemetry; `operator` adds the
    --operator command socket (the master's).
    """
    import secrets

    from common.schema import ConfigError

    args = process_arguments(f"telemu {name}", description, operator).parse_args(argv)
    try:
        config = load_process_config(args)
    except ConfigError as e:
        print(f"telemu {name}: {e}", file=sys.stderr)
        return 2
    try:
        key = read_key(args.key_file)
    except (OSError, ValueError) as e:
        print(f"telemu {name}: --key-file: {e}", file=sys.stderr)
        return 2
    core = make_core(config, secrets.randbits(32), key)
    index = [columns.index(f) for f in fields]

    def telemetry_fields(c: Any) -> dict[str, Any]:
        row = c.last
        st = c.regulator.stats
        return {**{f: row[i] for f, i in zip(fields, index)}, "occupancy": st.occupancy,
                "underruns": st.underruns, "late": st.late, "received": st.packets,
                "duplicates": st.duplicate_packets, "rescued": st.rescued,
                "rejected": sum(c.inbox.rejected.values()), "delay_ms": c.inbox.last_delay_ns / 1e6,
                "sent": c.outbox.sent, "operator": getattr(c, "operator_override", None)}

    return run(run_endpoint(name, core, columns, args, config, telemetry_fields))
