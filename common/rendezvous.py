"""A rendezvous: processes on several hosts find each other and agree on the epoch (docs/realtime.md).

Started with `--rendezvous`, in any order, each process first gets ready
(common/readiness.py: its config, sockets, files and loop), then sends hellos
every HELLO_EVERY_NS to its peers, over the same sockets and addresses the
run's datagrams use: the master and the slave to their `--peer`, netem to
both of its sides. A hello says who sends it, its nonce (fresh at every
start), the nonce it last heard from the receiver (`echo`), which
processes it knows are ready, the epoch once it has one, and which
processes it knows hold that epoch (`armed`). The master leads: once it
knows the master and the slave are ready (and with them every process
between), it fixes the epoch MARGIN_NS ahead; the epoch travels back hop by
hop, and each process enters its loop once everyone holds it.

What a hello says counts only when it echoes the receiver's own nonce of
this start: a hello replayed from an earlier run, or sent before the
receiver (re)started, can neither make a process ready nor give or shift
an epoch. A hello from another address is counted as foreign and dropped,
as any datagram is; one that fails its seal (keyed runs: the rendezvous key,
bound to --run-id), does not parse, or says anything out of range is
counted as refused. `Rendezvous` is the sans-I/O state; `meet` the blocking
exchange a process runs before its loop.
"""

from __future__ import annotations

import math
import re
import secrets
import select
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack

from telemu.common import auth
from telemu.common.readiness import receive_from

MAGIC = b"TMH1"
"""A hello's first bytes: never a run datagram's (whose first byte is the protocol version, 2), so a
hello that arrives after its receiver's loop began is refused there as `bad_version`."""
MAX_HELLO_BYTES = 512
HELLO_EVERY_NS = 100_000_000
MARGIN_NS = 1_000_000_000
"""The epoch is this long after the master knows every process is ready: a few resends of the hello
across the hops, with room for a slow network."""
ENTER_BEFORE_NS = 50_000_000
"""A process stops the exchange this long before the epoch, to enter its loop."""
MAX_AHEAD_NS = 600_000_000_000
PROCESSES = ("master", "netem", "slave")
NONCE = re.compile(r"[0-9a-f]{32}")
PEERS = {"master": ("netem", "slave"), "slave": ("netem", "master"), "netem-master": ("master",),
         "netem-slave": ("slave",)}
"""Who may answer on each link: a master's or a slave's peer, netem's two sides."""


class NoRendezvous(Exception):
    """The processes could not agree on an epoch in time; the message says why, in one line."""


@dataclass
class Link:
    """What a process knows of the peer on one of its links."""

    kind: str
    """A key of PEERS."""
    name: str = ""
    """The peer's name, once heard."""
    nonce: str = ""
    """The peer's nonce, as last heard: echoed in every hello to it."""
    ready: frozenset[str] = frozenset()
    armed: frozenset[str] = frozenset()
    epoch_ns: int | None = None
    """What the peer last said, in a hello that echoed this process's nonce."""


@dataclass
class Rendezvous:
    """One process's side of the rendezvous, sans-I/O."""

    name: str
    run_id: str
    links: list[Link]
    nonce: str = field(default_factory=lambda: secrets.token_hex(16))
    epoch_ns: int | None = None

    @property
    def ready(self) -> frozenset[str]:
        """Who is ready, as far as this process knows (itself included: it is ready)."""
        return frozenset({self.name}).union(*(link.ready for link in self.links))

    @property
    def armed(self) -> frozenset[str]:
        return frozenset({self.name} if self.epoch_ns is not None else ()).union(*(link.armed for link in self.links))

    @property
    def everyone_ready(self) -> bool:
        # A process sends hellos only once ready, so with the master and the slave ready, every
        # process on the path between them is too.
        return {"master", "slave"} <= self.ready

    @property
    def done(self) -> bool:
        """The epoch is known, everyone holds it, and each peer knows this process does."""
        return (self.epoch_ns is not None and {"master", "slave"} <= self.armed
                and all(self.name in link.armed for link in self.links))

    def hello(self, link: Link) -> dict[str, Any]:
        return {"event": "hello", "run": self.run_id, "p": self.name, "nonce": self.nonce, "echo": link.nonce,
                "ready": sorted(self.ready), "epoch_ns": self.epoch_ns, "armed": sorted(self.armed)}

    def lead(self, now_ns: int) -> None:
        """The master fixes the epoch once everyone is ready."""
        if self.name == "master" and self.epoch_ns is None and self.everyone_ready:
            self.epoch_ns = now_ns + MARGIN_NS

    def heard(self, link: Link, message: dict[str, Any], now_ns: int) -> bool:
        """A decoded hello on `link` (`read_hello`); False if it is refused. What it says counts
        only if it echoes this start's nonce. Raises NoRendezvous if a fresh hello gives an epoch
        other than the one this process holds, or one too close to start on."""
        if message["p"] not in PEERS[link.kind] or (link.name and message["p"] != link.name):
            return False
        link.name, link.nonce = message["p"], message["nonce"]
        if message["echo"] != self.nonce:
            return True  # heard, nothing it says counts yet: it has not heard this start
        link.ready, link.armed = frozenset(message["ready"]), frozenset(message["armed"])
        link.epoch_ns = epoch = message["epoch_ns"]
        if epoch is not None and self.name != "master":
            if self.epoch_ns is None:
                if epoch - now_ns < ENTER_BEFORE_NS + HELLO_EVERY_NS:
                    raise NoRendezvous(f"the epoch came from {link.name} only {(epoch - now_ns) / 1e6:.0f} ms "
                                       "before it: too late to start on time")
                self.epoch_ns = epoch
            elif epoch != self.epoch_ns:
                raise NoRendezvous(f"{link.name} gave the epoch {epoch}, not the {self.epoch_ns} this process "
                                   "holds: did the master start again?")
        return True

    def waiting_for(self) -> str:
        """Whom this process waits for, in a few words."""
        unheard = [link for link in self.links if not link.name]
        if unheard:
            return "a hello from " + " and ".join("/".join(PEERS[link.kind]) for link in unheard)
        missing = sorted({"master", "slave"} - self.ready)
        if missing:
            return " and ".join(missing) + " to be ready"
        if self.epoch_ns is None:
            return "the master's epoch"
        return "every process to hold the epoch"


def _names(v: Any) -> bool:
    return isinstance(v, list) and len(v) <= len(PROCESSES) and all(x in PROCESSES for x in v)


def read_hello(data: bytes, key: bytes | None, run_id: str) -> dict[str, Any] | None:
    """The hello in a datagram, checked field by field; None for anything else. Never raises."""
    if len(data) > MAX_HELLO_BYTES or not data.startswith(MAGIC):
        return None
    body = auth.unseal(key, data[len(MAGIC):])
    if body is None:
        return None
    try:
        m = msgpack.unpackb(body, raw=False, strict_map_key=True)
    except Exception:  # whatever msgpack makes of junk: refused, never raised
        return None
    if not isinstance(m, dict) or m.get("event") != "hello" or m.get("run") != run_id:
        return None
    epoch = m.get("epoch_ns")
    if not (m.get("p") in PROCESSES and isinstance(m.get("nonce"), str) and NONCE.fullmatch(m["nonce"])
            and isinstance(m.get("echo"), str) and (m["echo"] == "" or NONCE.fullmatch(m["echo"]))
            and _names(m.get("ready")) and _names(m.get("armed"))
            and (epoch is None or (isinstance(epoch, int) and not isinstance(epoch, bool) and 0 < epoch < 2**63))):
        return None
    return m


def seal_hello(message: dict[str, Any], key: bytes | None) -> bytes:
    return MAGIC + auth.seal(key, msgpack.packb(message, use_bin_type=True))


def meet(name: str, links: list[tuple[str, socket.socket, tuple[str, int]]], key: bytes | None, run_id: str,
         clock: Callable[[], int], bound_ns: int, say: Callable[[str], None]) -> tuple[int, dict[str, int]]:
    """Exchange hellos on `links` ((kind, socket, peer address)) until every process holds the
    epoch: (the epoch, counts of what was refused). Says whom it waits for whenever that changes.
    Raises NoRendezvous after bound_ns without one, or when the epoch comes before everyone
    holds it."""
    state = Rendezvous(name, run_id, [Link(kind) for kind, _, _ in links])
    counts = {"foreign": 0, "refused": 0}
    poller = select.poll()
    by_fd = {}
    for (_, sock, peer), link in zip(links, state.links, strict=True):
        poller.register(sock, select.POLLIN)
        by_fd[sock.fileno()] = (sock, peer, link)
    give_up = clock() + bound_ns
    next_hello, said = clock(), ""
    while True:
        now = clock()
        state.lead(now)
        if state.epoch_ns is not None and now >= state.epoch_ns - ENTER_BEFORE_NS:
            if state.done:
                return state.epoch_ns, counts
            raise NoRendezvous(f"the epoch came before {state.waiting_for()}: "
                               f"ready {', '.join(sorted(state.ready))}; armed {', '.join(sorted(state.armed))}")
        if state.epoch_ns is None and now >= give_up:
            where = ", ".join(f"{peer[0]}:{peer[1]}" for _, _, peer in links)
            raise NoRendezvous(f"no rendezvous within {bound_ns / 1e9:g} s: still waiting for "
                               f"{state.waiting_for()} (peers at {where})")
        waiting = "" if state.done else state.waiting_for()
        if waiting != said and waiting:
            say(f"ready; waiting for {waiting}")
        said = waiting
        if now >= next_hello and not state.done:
            for sock, peer, link in by_fd.values():
                _send(sock, peer, seal_hello(state.hello(link), key))
            next_hello = now + HELLO_EVERY_NS
        until = min(next_hello if not state.done else give_up, state.epoch_ns - ENTER_BEFORE_NS
                    if state.epoch_ns is not None else give_up)
        for fd, _ in poller.poll(max(1, math.ceil((until - clock()) / 1e6))):
            sock, peer, link = by_fd[fd]
            data = receive_from(sock, peer, MAX_HELLO_BYTES, counts)
            if data is None:
                continue
            message = read_hello(data, key, run_id)
            if message is None or not state.heard(link, message, clock()):
                counts["refused"] += 1
                continue
            if state.done or message["echo"] != state.nonce:
                _send(sock, peer, seal_hello(state.hello(link), key))  # answer: the peer still needs ours


def _send(sock: socket.socket, peer: tuple[str, int], data: bytes) -> None:
    try:
        sock.sendto(data, peer)
    except OSError:  # a peer not there yet (ICMP refused): it will hear the next one
        pass
