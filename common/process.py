"""What the three process shells share: arguments, sockets, the clock, telemetry, signals.

This is I/O: the cores never import it. Addresses are `HOST:PORT`, or
`fd:N` for a UDP socket the launcher has bound already and handed down.
Handing sockets down means no other local process can take a port between
the launcher choosing it and the child binding it (docs/security.md).
"""

from __future__ import annotations

import argparse
import errno
import ipaddress
import math
import os
import select
import signal
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgpack

from telemu.common import auth
from telemu.common.config_files import DEFAULT_PRESET
from telemu.common.readiness import PREPARING, READY_MARGIN_NS, NotReady, check_ahead, wait_for_go
from telemu.common.recording import create_new
from telemu.common.rendezvous import NoRendezvous, meet

if TYPE_CHECKING:  # asyncio and the ticker load only in a process that runs a loop
    import asyncio

TELEMETRY_HZ = 15
"""How often each process tells the launcher what it is doing (docs/realtime.md)."""
MAX_DATAGRAM = 2048
"""Receive buffer per datagram: larger than any valid one (1400 bytes), so oversize is seen."""
DRAIN_LIMIT = 256
"""Datagrams read from one socket per wake-up: a flood cannot hold the loop."""
EXIT_USAGE = 2

Address = tuple[str, int]
Inherited = int
Where = Address | Inherited
"""Where to bind: an address, or the fd of a socket handed down by the launcher."""


def parse_address(text: str) -> Address:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def parse_bind(text: str) -> Where:
    """HOST:PORT, or fd:N for a socket handed down by the launcher."""
    if text.startswith("fd:"):
        fd = text[3:]
        if not fd.isdigit():
            raise argparse.ArgumentTypeError(f"expected fd:N, got {text!r}")
        return int(fd)
    return parse_address(text)


class StartupError(Exception):
    """Something outside the process (a port, a file, a key) stops it from starting; one line."""

    def __init__(self, flag: str, message: str):
        super().__init__(f"{flag}: {message}")


def udp_socket(where: Where, flag: str) -> socket.socket:
    """A non-blocking UDP socket bound where asked, or the inherited one."""
    try:
        if isinstance(where, int):
            sock = socket.socket(fileno=where)
            if sock.type != socket.SOCK_DGRAM:
                raise StartupError(flag, f"fd {where} is not a UDP socket")
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind(where)
    except OSError as e:
        shown = f"fd {where}" if isinstance(where, int) else f"{where[0]}:{where[1]}"
        reason = "the address is already in use" if e.errno == errno.EADDRINUSE else e.strerror
        raise StartupError(flag, f"cannot use {shown}: {reason}") from None
    sock.setblocking(False)
    return sock


def resolve(address: Address, flag: str) -> Address:
    """The address as recvfrom reports it (an IP, not a name)."""
    try:
        return socket.gethostbyname(address[0]), address[1]
    except OSError:
        raise StartupError(flag, f"cannot resolve {address[0]!r}") from None


def is_loopback(sock: socket.socket) -> bool:
    return ipaddress.ip_address(sock.getsockname()[0]).is_loopback


SO_TIMESTAMPNS = 35
"""Linux's SO_TIMESTAMPNS (and SCM_TIMESTAMPNS), which Python's socket module does not name."""
_TIMESPEC = struct.Struct("@qq")


class DatagramReader:
    """The datagrams waiting on one socket from its one peer, at most DRAIN_LIMIT per read.

    Datagrams from any other address are counted as `foreign` and dropped: a
    process hears only its configured peer. Whether one is waiting is asked
    of poll(2) with no timeout, so an empty socket costs a syscall but no
    exception: at 1 kHz that is a third of what reading to EAGAIN costs
    (docs/performance-log.md).

    With `stamped`, the kernel stamps each datagram as it arrives (Linux's
    SO_TIMESTAMPNS), so a reader that comes late still knows when it came;
    `stamped` stays False where the kernel cannot. Linux switches stamping on
    asynchronously, so the very first datagrams may be stamped when read: late,
    never early.
    """

    def __init__(self, sock: socket.socket, peer: Address, counts: dict[str, int], stamped: bool = False):
        self.sock = sock
        self.peer = peer
        self.counts = counts
        poller = select.poll()
        poller.register(sock, select.POLLIN)
        self._waiting = poller.poll
        self.stamped = stamped and _stamp_arrivals(sock)

    def read(self) -> Iterator[bytes]:
        for data, _ in self._read(False):
            yield data

    def read_stamped(self, clock: Callable[[], int]) -> Iterator[tuple[bytes, int]]:
        """Each datagram with when it arrived on `clock` (ns): the kernel's stamp, or now."""
        to_clock = clock() - time.time_ns()  # the stamps are CLOCK_REALTIME
        for data, stamp in self._read(self.stamped):
            yield data, stamp + to_clock if stamp is not None else clock()

    def _read(self, stamped: bool) -> Iterator[tuple[bytes, int | None]]:
        sock, waiting, counts = self.sock, self._waiting, self.counts
        for _ in range(DRAIN_LIMIT):
            if not waiting(0):
                return
            try:
                ancillary: list[tuple[int, int, bytes]] = []
                if stamped:
                    data, ancillary, _, addr = sock.recvmsg(MAX_DATAGRAM, 64)
                else:
                    data, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                counts["recv_errors"] += 1
                return
            if addr != self.peer:
                counts["foreign"] += 1
                continue
            stamp = None
            for level, kind, payload in ancillary:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                    seconds, nanoseconds = _TIMESPEC.unpack_from(payload)
                    stamp = seconds * 1_000_000_000 + nanoseconds
            yield data, stamp


def _stamp_arrivals(sock: socket.socket) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


class Telemetry:
    """Fire-and-forget msgpack datagrams to the launcher, sealed when keyed; never blocks or raises."""

    def __init__(self, address: Address | None, key: bytes | None, sock: socket.socket | None = None):
        self.address = address
        self.key = key
        self._sock = None
        if address is not None:
            self._sock = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
        self.dropped = 0

    def send(self, message: dict[str, Any]) -> None:
        if self._sock is None or self.address is None:
            return
        try:
            self._sock.sendto(auth.seal(self.key, msgpack.packb(message, use_bin_type=True)),
                              self.address)
        except (OSError, ValueError, TypeError):
            self.dropped += 1

    def socket(self) -> socket.socket:
        """The socket telemetry leaves from, where the starter's go arrives (--wait-for-go)."""
        if self._sock is None:
            raise ValueError("no telemetry address")
        return self._sock

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()


MAX_CLOCK_OFFSET_MS = 10_000.0
"""--clock-offset-ms is a drill: an offset of seconds says nothing a smaller one does not."""


def clock_for(name: str) -> Callable[[], int]:
    """The shared clock: monotonic on one host, the (user-synchronised) wall clock across hosts."""
    return time.monotonic_ns if name == "monotonic" else time.time_ns


def default_epoch(clock: Callable[[], int]) -> int:
    """For a process started alone without --epoch-ns, once it is ready: the next whole second
    at least 2 s ahead (on several hosts, processes started within the same second agree)."""
    return (clock() // 1_000_000_000 + 3) * 1_000_000_000


def add_common_arguments(p: argparse.ArgumentParser, runs_until: str) -> None:
    """The options every process takes, besides its addresses."""
    p.add_argument("--config", default=None, metavar="CONFIG",
                   help=f"a TOML file or preset name (default: {DEFAULT_PRESET})")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config value, e.g. --set run.tick_ms=2; repeatable")
    p.add_argument("--key-file", type=Path, default=None, metavar="PATH",
                   help=f"the shared secret for keyed authentication (or set ${auth.KEY_ENV}); "
                        "docs/security.md")
    p.add_argument("--clock", choices=("monotonic", "wall"), default="wall",
                   help="monotonic on one host (telemu run's choice); wall across hosts, "
                        "synchronised by NTP or PTP (default: wall)")
    p.add_argument("--clock-offset-ms", type=float, default=0.0, metavar="MS",
                   help="run this process's clock MS ahead of the others (negative: behind), for tests "
                        "and drills of the clock offset estimate (docs/realtime.md); at most "
                        f"{MAX_CLOCK_OFFSET_MS:g} ms either way (default: 0)")
    p.add_argument("--epoch-ns", type=int, default=None, metavar="NS",
                   help="t0 on --clock, in ns, shared by all processes; a process not ready "
                        f"{READY_MARGIN_NS // 1_000_000} ms before it exits 1 "
                        "(default: the next whole second at least 2 s after it is ready)")
    p.add_argument("--rendezvous", action="store_true",
                   help="once ready, find the other processes through --peer (netem: both sides) and agree "
                        "on the epoch with them: start them in any order, on several hosts "
                        "(docs/realtime.md); a keyed run needs --run-id, the same on all")
    p.add_argument("--wait-for-go", action="store_true",
                   help="once ready, say so to --telemetry and take the epoch from its go "
                        "(how telemu run starts its processes; docs/realtime.md)")
    p.add_argument("--rejoin", action="store_true",
                   help="the run of --epoch-ns is under way (a process restarted after it died): "
                        "start at once, its missed ticks run late to catch up")
    p.add_argument("--run-id", default=None, metavar="ID",
                   help="the run's identity, the same for all its processes: keys are bound to it "
                        "(default: the epoch)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help=f"run for S seconds (default: {runs_until})")
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                   help="where to write this process's files (default: the current directory)")
    p.add_argument("--telemetry", type=parse_address, default=None, metavar="HOST:PORT",
                   help=f"send telemetry to the launcher here, {TELEMETRY_HZ} times a second")
    p.add_argument("--telemetry-from", type=parse_bind, default=None, metavar="fd:N",
                   help="send telemetry from this socket (the launcher's, handed down)")
    p.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                   help="exit when this process (the launcher) is gone")


class Shutdown:
    """Set by SIGINT/SIGTERM, or when the parent has gone."""

    def __init__(self, parent_pid: int | None):
        self.requested = False
        self.reason = ""
        self.parent_pid = parent_pid
        if parent_pid is not None:
            from telemu.common.ticker import die_with_parent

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


def check_writable(out: Path, flag: str = "--out") -> None:
    """Make `out` and prove it takes a file, or raise StartupError with the reason."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".telemu-probe-{os.getpid()}"
        probe.unlink(missing_ok=True)  # a probe of a killed process of the same pid
        create_new(probe).close()
        probe.unlink()
    except OSError as e:
        raise StartupError(flag, f"cannot write to {out}: {e.strerror or e}") from None


@dataclass
class Started:
    """What a process has once its command line has checked out."""

    table: dict[str, Any]
    """The run's config table (each process builds its own setup from it)."""
    secret: bytes | None
    clock: Callable[[], int]
    t0: int | None
    """The epoch, ns on `clock`: given by --epoch-ns, else fixed by `go` once the process is ready."""
    run_id: str | None
    """--run-id: what the run's keys are bound to, if not the epoch."""
    telemetry: Telemetry
    file_format: str = "csv"
    """run.file_format: how this process writes its run files."""
    loop: str = "auto"
    """run.loop: whether master and slave may run their compiled loops."""
    ready_timeout_s: float = 120.0
    """run.ready_timeout_s: how long to wait for the starter's go, once ready."""
    run: Any = None
    """The run's RunConfig (common/config.py): its scheduling settings."""
    refused_before_go: dict[str, int] = field(default_factory=dict)
    """What arrived while it waited for the go and was not the go: foreign, refused."""

    def key(self, purpose: str, per_run: bool = True) -> bytes | None:
        """The key for one purpose (common/auth.py), bound to this run unless not `per_run`."""
        if not per_run:
            return auth.derive(self.secret, purpose)
        return auth.derive(self.secret, purpose, self.t0, self.run_id)

    def doing(self, name: str, what: str) -> None:
        """Tell the starter what this process is preparing (shown while it waits)."""
        self.telemetry.send({"p": name, "event": PREPARING, "what": what})


def start(args: argparse.Namespace) -> Started:
    """The start-up every process shares: key, config, clock, --out, telemetry.
    Raises StartupError or ConfigError, each one line naming the flag or the key."""
    from telemu.common.config import RunConfig
    from telemu.common.config_files import load_table, overrides_from, section
    from telemu.common.schema import build

    try:
        secret = auth.read_key(args.key_file)
    except ValueError as e:
        raise StartupError("--key-file", str(e)) from None
    if args.wait_for_go and (args.telemetry is None or args.run_id is None):
        raise StartupError("--wait-for-go", "needs --telemetry (whom to tell) and --run-id")
    if args.rejoin and args.epoch_ns is None:
        raise StartupError("--rejoin", "needs --epoch-ns, the epoch of the run it rejoins")
    if args.wait_for_go and args.epoch_ns is not None:
        raise StartupError("--epoch-ns", "cannot go with --wait-for-go, whose go gives the epoch")
    if args.rendezvous and (args.epoch_ns is not None or args.wait_for_go or args.rejoin):
        raise StartupError("--rendezvous", "agrees on the epoch itself: it cannot go with --epoch-ns, "
                                           "--wait-for-go or --rejoin")
    if secret is not None and args.epoch_ns is None and args.run_id is None:
        raise StartupError("--key-file", "a keyed process needs --epoch-ns or --run-id, the same on "
                                         "every process of the run: its keys are bound to it")
    if not (math.isfinite(args.clock_offset_ms) and abs(args.clock_offset_ms) <= MAX_CLOCK_OFFSET_MS):
        raise StartupError("--clock-offset-ms", f"must be a number of ms in [-{MAX_CLOCK_OFFSET_MS:g}, "
                                                f"{MAX_CLOCK_OFFSET_MS:g}]")
    if args.run_id is not None and not (0 < len(args.run_id) <= 64 and args.run_id.isprintable()):
        raise StartupError("--run-id", "must be 1 to 64 printable characters")
    table = load_table(args.config, overrides_from(args))
    run_config = build(RunConfig, section(table, "run"), "run")
    clock = clock_for(args.clock)
    check_writable(args.out)
    started = Started(table, secret, clock, args.epoch_ns, args.run_id, Telemetry(
        resolve(args.telemetry, "--telemetry") if args.telemetry else None, None,
        udp_socket(args.telemetry_from, "--telemetry-from") if args.telemetry_from is not None else None),
        run_config.file_format, run_config.loop, run_config.ready_timeout_s, run_config)
    if args.run_id is not None or args.epoch_ns is not None:
        started.telemetry.key = started.key("local")
    return started


def go(started: Started, args: argparse.Namespace, name: str, loop: str,
       links: Sequence[tuple[str, socket.socket, Address]] = ()) -> int:
    """Once everything is prepared: the epoch its loop runs from. With --wait-for-go, tell the
    starter this process is ready (and which loop it will run) and take the epoch from its go;
    with --epoch-ns, check that it still lies ahead; else choose one. Raises NotReady
    (common/readiness.py).

    With --clock-offset-ms X the loop runs from the epoch minus X: a process whose clock reads X
    ahead of the true time ticks X early and stamps its datagrams X late, which is what this does
    (its keys stay bound to the epoch the run agreed on, `started.t0`).

    With --rendezvous, the processes agree on the epoch through `links` (kind, socket, peer), the
    sockets of the run's datagrams (common/rendezvous.py); NoRendezvous is a NotReady."""
    from telemu.common.realtime_os import apply

    notes = apply(started.run.realtime_priority)
    for note in notes:
        say(name, note)
    telemetry, starter = started.telemetry, started.telemetry.address
    if args.wait_for_go and starter is not None and started.run_id is not None:  # start() checked both
        t0, refused = wait_for_go(telemetry.socket(), starter, telemetry.send,
                                  telemetry.key, started.run_id, started.clock,
                                  round(started.ready_timeout_s * 1e9), name,
                                  {"pid": os.getpid(), "loop": loop, **({"note": "; ".join(notes)} if notes else {})})
        started.refused_before_go = refused
    elif args.rendezvous:
        try:
            t0, refused = meet(name, list(links), auth.derive(started.secret, "rendezvous", run_id=started.run_id),
                               started.run_id or "", started.clock, round(started.ready_timeout_s * 1e9),
                               lambda line: say(name, line))
        except NoRendezvous as e:
            raise NotReady(str(e)) from None
        started.refused_before_go = refused
    elif started.t0 is not None:
        if not args.rejoin:
            check_ahead(started.t0, started.clock())
        t0 = started.t0
    else:
        t0 = default_epoch(started.clock)
    started.t0 = t0
    if started.run_id is None:
        started.telemetry.key = started.key("local")
    offset_ns = round(args.clock_offset_ms * 1e6)
    if offset_ns and not args.rejoin and t0 - offset_ns <= started.clock():
        raise NotReady(f"--clock-offset-ms {args.clock_offset_ms:g} puts this process's first tick in the past: "
                       "give a smaller offset, or an epoch further ahead")
    return t0 - offset_ns


def refuse(prog: str, error: Exception, args: argparse.Namespace) -> int:
    """A process that cannot start: one line naming the flag or key, and exit status 2."""
    from telemu.common.config_files import blame_flag
    from telemu.common.schema import ConfigError

    say(prog, str(blame_flag(error, args) if isinstance(error, ConfigError) else error))
    return EXIT_USAGE


def say(prog: str, message: str) -> None:
    """One line on stderr; quiet if stderr is gone (the launcher died)."""
    try:
        print(f"{prog}: {message}", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def prepare_event_loop() -> None:
    """Import what `run` needs, as part of a process's preparation (nothing loads after the go)."""
    import asyncio  # noqa: F401

    import uvloop  # noqa: F401


def run(main_coro) -> int:
    """Run a shell's main coroutine on uvloop; returns its exit status."""
    import uvloop

    from telemu.common.ticker import set_timer_slack

    set_timer_slack(1)
    return uvloop.run(main_coro)
