"""Reference tickers for scripts/bench_realtime.py, each run in its own process at 1 kHz.

    floor   a plain blocking time.sleep to each absolute deadline: what the OS gives Python
    naive   asyncio's default loop, loop.call_at for each deadline
    uvloop  the same call_at ticker on uvloop
    io      the floor of an endpoint's I/O: telemu's wait (select to 40 us before the deadline,
            then spin), every waiting datagram read (poll, recvfrom) and one full-size datagram
            sent to --peer-port each tick, and nothing else. Run as a pair, one per endpoint.
    relay   the floor of netem's I/O: two sockets (--port, --port-b), each datagram read from
            one sent out of the other (to --peer-port-b, --peer-port) RELAY_DELAY_NS after it
            came, waking for each arrival and each release as netem does (select to the next
            release, no spin), and nothing else. The io pair sends through it.

    python scripts/tickers.py floor|naive|uvloop|io|relay --epoch-ns N --duration S --json FILE
        [--port P --peer-port Q] [--port-b P2 --peer-port-b Q2]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from collections import deque

import numpy as np


def summarize(lateness_ns: list[int], cpu_s: float, wall_s: float) -> dict:
    v = np.asarray(lateness_ns, dtype=float) / 1e3
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "p999": float(np.percentile(v, 99.9)), "max": float(v.max()), "count": len(v),
            "early": int(np.sum(v < 0)), "cpu_fraction": cpu_s / wall_s if wall_s else 0.0}


def floor(t0: int, period: int, n: int) -> list[int]:
    out = []
    for k in range(n):
        deadline = t0 + k * period
        remaining = deadline - time.monotonic_ns()
        if remaining > 0:
            time.sleep(remaining / 1e9)
        out.append(time.monotonic_ns() - deadline)
    return out


def call_at_ticker(t0: int, period: int, n: int) -> tuple[asyncio.Future, list[int]]:
    """loop.call_at on the loop's own clock (time.monotonic), as a naive user would write it."""
    loop = asyncio.get_running_loop()
    done = loop.create_future()
    out: list[int] = []

    def tick(k: int) -> None:
        deadline = t0 + k * period
        out.append(time.monotonic_ns() - deadline)
        if k + 1 == n:
            done.set_result(None)
            return
        loop.call_at((t0 + (k + 1) * period) / 1e9, tick, k + 1)

    loop.call_at(t0 / 1e9, tick, 0)
    return done, out


def io_loop(t0: int, period: int, n: int, port: int, peer_port: int) -> list[int]:
    import select
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    peer = ("127.0.0.1", peer_port)
    poller = select.poll()
    poller.register(sock, select.POLLIN)
    datagram = bytes(556)  # a full feedback datagram with a tag (docs/protocol.md)
    spin = 40_000
    out = []
    for k in range(n):
        deadline = t0 + k * period
        while True:
            remaining = deadline - time.monotonic_ns()
            if remaining <= spin:
                break
            select.select((), (), (), (remaining - spin) / 1e9)
        while time.monotonic_ns() < deadline:
            pass
        out.append(time.monotonic_ns() - deadline)
        while poller.poll(0):
            sock.recvfrom(2048)
        sock.sendto(datagram, peer)
    return out


RELAY_DELAY_NS = 250_000_000
"""The relay's one delay: the middle of the presets' U[100, 400] ms, so that it holds as many
datagrams as netem does (a fixed delay keeps them in order: a queue, not a heap)."""


def relay_loop(t0: int, duration_ns: int, ports: tuple[int, int], peer_ports: tuple[int, int]) -> list[int]:
    """Forward each datagram from one socket out of the other, RELAY_DELAY_NS after it came:
    the release lateness of each."""
    import select
    import socket

    socks = []
    for port in ports:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", port))
        sock.setblocking(False)
        socks.append(sock)
    # What comes in on the first socket leaves by the second, to the second peer, and back.
    out_of = {socks[0]: (socks[1], ("127.0.0.1", peer_ports[1])),
              socks[1]: (socks[0], ("127.0.0.1", peer_ports[0]))}
    queue: deque[tuple[int, socket.socket, tuple[str, int], bytes]] = deque()
    lateness = []
    end = t0 + duration_ns
    while True:
        now = time.monotonic_ns()
        if now >= end:
            return lateness
        target = min(queue[0][0], end) if queue else end
        readable, _, _ = select.select(socks, (), (), max(0, target - now) / 1e9)
        for sock in readable:
            while True:
                try:
                    data = sock.recv(2048)
                except BlockingIOError:
                    break
                via, to = out_of[sock]
                queue.append((time.monotonic_ns() + RELAY_DELAY_NS, via, to, data))
        now = time.monotonic_ns()
        while queue and queue[0][0] <= now:
            due, via, to, data = queue.popleft()
            via.sendto(data, to)
            lateness.append(now - due)


async def run_call_at(t0: int, period: int, n: int) -> list[int]:
    done, out = call_at_ticker(t0, period, n)
    await done
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=("floor", "naive", "uvloop", "io", "relay"))
    p.add_argument("--epoch-ns", type=int, required=True)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--period-ns", type=int, default=1_000_000)
    p.add_argument("--json", required=True)
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--peer-port", type=int, default=0)
    p.add_argument("--port-b", type=int, default=0)
    p.add_argument("--peer-port-b", type=int, default=0)
    args = p.parse_args()
    n = round(args.duration * 1e9 / args.period_ns)
    while time.monotonic_ns() < args.epoch_ns - 50_000_000:
        time.sleep(0.01)
    cpu0, wall0 = time.process_time(), time.monotonic()
    if args.kind == "floor":
        lateness = floor(args.epoch_ns, args.period_ns, n)
    elif args.kind == "io":
        lateness = io_loop(args.epoch_ns, args.period_ns, n, args.port, args.peer_port)
    elif args.kind == "relay":
        lateness = relay_loop(args.epoch_ns, round(args.duration * 1e9), (args.port, args.port_b),
                              (args.peer_port, args.peer_port_b))
    elif args.kind == "naive":
        lateness = asyncio.run(run_call_at(args.epoch_ns, args.period_ns, n))
    else:
        import uvloop

        lateness = uvloop.run(run_call_at(args.epoch_ns, args.period_ns, n))
    result = summarize(lateness, time.process_time() - cpu0, time.monotonic() - wall0)
    with open(args.json, "w") as f:
        json.dump(result, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
