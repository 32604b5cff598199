"""Ready, then go: a run's epoch is fixed only once every process is ready (docs/realtime.md).

A process first does everything that takes time: its imports, its config,
its sockets and files, and its compiled loop loaded from numba's cache (or
compiled). Only then does it say `ready` to whoever starts the run, on its
telemetry socket, sealed with the run's local key like all telemetry; and
it waits for a `go` that carries the epoch. The starter (`telemu run`, or
a test's harness) fixes the epoch when the last process is ready, a
`START_MARGIN_NS` ahead, and sends each its `go` until the process confirms
it (`armed`). Nothing waits a fixed time for start-up.

`StartGate` is the starter's side, sans-I/O: what it heard, who it still
waits for, the epoch. `wait_for_go` is the process's side, a blocking wait
that sends `ready` again every `RESEND_NS` until the go arrives, and
refuses anything that is not the starter's go for this run: a datagram from
another address, a forged or malformed one, or a go for another run, are
counted and ignored (docs/security.md).
"""

from __future__ import annotations

import math
import select
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack

from telemu.common import auth

PREPARING, READY, GO, ARMED = "preparing", "ready", "go", "armed"
START_MARGIN_NS = 300_000_000
"""The epoch is this long after the last process said ready: time for the go to reach all three and
for each to enter its loop, with room for a busy machine's scheduling delays (tens of ms)."""
READY_MARGIN_NS = 50_000_000
"""A process must be ready (and have its go) at least this long before its epoch, or it does not
start: a late start is never silent."""
RESEND_NS = 250_000_000
"""A `ready` not yet answered with a go is sent again this often."""
GO_RESEND_NS = 50_000_000
"""A go not yet confirmed (`armed`) is sent again this often, until the epoch."""
MAX_GO_BYTES = 512
MAX_AHEAD_NS = 600_000_000_000
"""A go whose epoch lies further ahead than this (10 min) is not a go telemu sends."""


class NotReady(Exception):
    """A process cannot start on time; the message says why, in one line."""


def go_message(run_id: str, epoch_ns: int) -> dict[str, Any]:
    return {"event": GO, "run": run_id, "epoch_ns": epoch_ns}


def read_go(data: bytes, key: bytes | None, run_id: str) -> int | None:
    """The epoch in a go for this run, or None for anything else; never raises."""
    if len(data) > MAX_GO_BYTES:
        return None
    body = auth.unseal(key, data)
    if body is None:
        return None
    try:
        message = msgpack.unpackb(body, raw=False, strict_map_key=True)
    except Exception:  # whatever msgpack makes of junk: refused, never raised
        return None
    if not isinstance(message, dict) or message.get("event") != GO or message.get("run") != run_id:
        return None
    epoch = message.get("epoch_ns")
    if not isinstance(epoch, int) or isinstance(epoch, bool) or not 0 < epoch < 2**63:
        return None
    return epoch


def wait_for_go(sock: socket.socket, starter: tuple[str, int], send: Callable[[dict[str, Any]], None],
                key: bytes | None, run_id: str, clock: Callable[[], int], bound_ns: int,
                name: str, ready: dict[str, Any]) -> tuple[int, dict[str, int]]:
    """Say `ready` as process `name` (with `ready`'s fields) to the starter until its go arrives:
    (the epoch, counts of what was refused). Raises NotReady if no go comes within bound_ns, or a
    go comes too late to start on time."""
    counts = {"foreign": 0, "refused": 0}
    poller = select.poll()
    poller.register(sock, select.POLLIN)
    give_up = clock() + bound_ns
    while True:
        now = clock()
        if now >= give_up:
            raise NotReady(f"no go from the starter at {starter[0]}:{starter[1]} within "
                           f"{bound_ns / 1e9:g} s of being ready")
        send({"p": name, "event": READY, **ready})
        next_send = now + RESEND_NS
        while (now := clock()) < min(next_send, give_up):
            if not poller.poll(max(1, math.ceil((min(next_send, give_up) - now) / 1e6))):
                continue
            data = receive_from(sock, starter, MAX_GO_BYTES, counts)
            if data is None:
                continue
            epoch = read_go(data, key, run_id)
            if epoch is None or epoch - clock() > MAX_AHEAD_NS:
                counts["refused"] += 1
                continue
            ahead = epoch - clock()
            if ahead < READY_MARGIN_NS:
                raise NotReady(f"the go came {ahead / 1e6:.0f} ms before the epoch, less than the "
                               f"{READY_MARGIN_NS / 1e6:.0f} ms a start on time needs")
            send({"p": name, "event": ARMED})
            return epoch, counts


def check_ahead(epoch_ns: int, now_ns: int) -> None:
    """A given epoch (--epoch-ns) must still lie READY_MARGIN_NS ahead once the process is ready."""
    ahead = epoch_ns - now_ns
    if ahead < READY_MARGIN_NS:
        when = f"{-ahead / 1e9:.3f} s after" if ahead < 0 else f"only {ahead / 1e6:.0f} ms before"
        raise NotReady(f"ready {when} the epoch given by --epoch-ns: give an epoch further ahead "
                       f"(at least {READY_MARGIN_NS / 1e6:.0f} ms after every process is ready)")


@dataclass
class Progress:
    """What the starter knows of one process before the epoch."""

    doing: str = "starting Python"
    """What it is doing now, as it said (or what the starter assumes)."""
    ready_ns: int | None = None
    """When it said ready (the starter's clock)."""
    loop: str = ""
    """The loop it will run, as it said: "compiled", or "Python: <why>"."""
    armed: bool = False
    """It confirmed the go."""
    note: str = ""
    """What it could not do as configured (a scheduling setting not permitted)."""


@dataclass
class StartGate:
    """The starter's side: who is ready, the epoch once all are, and who has confirmed it."""

    names: tuple[str, ...]
    run_id: str
    launched_ns: int
    """When the processes were started (the starter's clock)."""
    progress: dict[str, Progress] = field(default_factory=dict)
    epoch_ns: int | None = None
    go_sent_ns: int | None = None

    def __post_init__(self) -> None:
        self.progress = {name: Progress() for name in self.names}

    def heard(self, name: str, message: dict[str, Any], now_ns: int) -> None:
        """A checked telemetry message of `name` (telemu/telemetry.py); only its start events count."""
        p = self.progress.get(name)
        event = message.get("event")
        if p is None:
            return
        if event == PREPARING and p.ready_ns is None:
            p.doing = str(message.get("what", p.doing))
        elif event == READY and p.ready_ns is None:
            p.ready_ns, p.doing, p.loop = now_ns, "ready", str(message.get("loop", ""))
            p.note = str(message.get("note", ""))
        elif event == ARMED and self.epoch_ns is not None:
            p.armed = True

    @property
    def all_ready(self) -> bool:
        return all(p.ready_ns is not None for p in self.progress.values())

    def fix_epoch(self, now_ns: int) -> int:
        """The epoch, START_MARGIN_NS from now (call once all are ready)."""
        if self.epoch_ns is None:
            self.epoch_ns = now_ns + START_MARGIN_NS
        return self.epoch_ns

    def to_send(self, now_ns: int) -> list[str]:
        """Whom to send the go now: everyone at first, then every GO_RESEND_NS those not armed."""
        if self.epoch_ns is None or (self.go_sent_ns is not None and now_ns - self.go_sent_ns < GO_RESEND_NS):
            return []
        self.go_sent_ns = now_ns
        return [name for name, p in self.progress.items() if not p.armed]

    def waiting_for(self) -> list[tuple[str, str]]:
        """(name, what it is doing) of each process not ready yet."""
        return [(name, p.doing) for name, p in self.progress.items() if p.ready_ns is None]

    def ready_after_s(self) -> dict[str, float]:
        """How long each process took to be ready, s from launch."""
        return {name: (p.ready_ns - self.launched_ns) / 1e9 for name, p in self.progress.items()
                if p.ready_ns is not None}

    def describe(self, now_ns: int) -> str:
        """One line: who is ready, who is not, and what each is doing."""
        parts = []
        for name, p in self.progress.items():
            if p.ready_ns is not None:
                parts.append(f"{name} ready ({(p.ready_ns - self.launched_ns) / 1e9:.1f} s)")
            else:
                parts.append(f"{name} {p.doing}")
        return f"{(now_ns - self.launched_ns) / 1e9:4.1f} s: " + ", ".join(parts)


def receive_from(sock: socket.socket, peer: Any, limit: int, counts: dict[str, int]) -> bytes | None:
    """The waiting datagram, if `peer` sent it, read as at most limit + 1 bytes (so that its reader
    refuses a longer one); None if none was waiting, the socket failed ("refused" counted) or a
    stranger sent it ("foreign" counted)."""
    try:
        data, addr = sock.recvfrom(limit + 1)
    except (BlockingIOError, InterruptedError):
        return None
    except OSError:
        counts["refused"] += 1
        return None
    if addr != peer:
        counts["foreign"] += 1
        return None
    return data
