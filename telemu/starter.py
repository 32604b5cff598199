"""Starting processes launched by hand together: ready, then go, without `telemu run`.

A test's harness or a benchmark starts master, slave and netem (or any of
them) itself, each with `--wait-for-go --run-id ID --telemetry ADDRESS` and
its telemetry from a socket it names (`--telemetry-from HOST:PORT`), so that
the starter knows whom it hears. `Starter.go` then waits until each says it is
ready and sends the go, as the launcher does (common/readiness.py); nothing
waits a fixed time.
"""

from __future__ import annotations

import secrets
import select
import socket
import subprocess
import time
from typing import Any

import msgpack

from telemu.common import auth
from telemu.common.readiness import StartGate, go_message
from telemu.telemetry import decode as decode_telemetry


class StartFailed(Exception):
    """A process exited, or was not ready in time; one line."""


class Starter:
    """The go for processes started by hand: bind it, hand `arguments(name)` to each, then `go`."""

    def __init__(self, names: tuple[str, ...], key_file: Any = None):
        self.run_id = secrets.token_hex(16)
        self.key = auth.derive(auth.read_key(key_file), "local", run_id=self.run_id)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.names = names
        self._sources: dict[tuple[str, int], str] = {}
        for name in names:  # each child's telemetry socket: chosen here, bound by the child
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            probe.bind(("127.0.0.1", 0))
            self._sources[probe.getsockname()] = name
            probe.close()
        self.gate = StartGate(names, self.run_id, time.monotonic_ns())
        self.refused = 0
        """Datagrams heard that were not a child's telemetry."""

    def arguments(self, name: str) -> list[str]:
        """The command-line arguments that make process `name` wait for this starter's go."""
        address = next(a for a, n in self._sources.items() if n == name)
        return ["--wait-for-go", "--run-id", self.run_id,
                "--telemetry", f"127.0.0.1:{self.sock.getsockname()[1]}",
                "--telemetry-from", f"{address[0]}:{address[1]}"]

    def go(self, procs: dict[str, subprocess.Popen], bound_s: float = 120.0) -> int:
        """Wait until every process is ready, then send the go until each confirms it; the epoch.
        Raises StartFailed if a process exits first or is not ready within bound_s."""
        gate = self.gate
        gate.launched_ns = time.monotonic_ns()
        give_up = gate.launched_ns + round(bound_s * 1e9)
        while not gate.all_ready:
            for name, proc in procs.items():
                if proc.poll() is not None and gate.progress[name].ready_ns is None:
                    raise StartFailed(f"{name} exited with {proc.returncode} before it was ready")
            if time.monotonic_ns() > give_up:
                raise StartFailed(f"not ready within {bound_s:g} s: {gate.describe(time.monotonic_ns())}")
            self._hear(0.05)
        epoch = gate.fix_epoch(time.monotonic_ns())
        while not all(p.armed for p in gate.progress.values()):
            if time.monotonic_ns() > epoch:
                raise StartFailed("not every process confirmed the go before the epoch")
            for name in gate.to_send(time.monotonic_ns()):
                to = next(a for a, n in self._sources.items() if n == name)
                self.sock.sendto(auth.seal(self.key, msgpack.packb(go_message(self.run_id, epoch))), to)
            self._hear(0.005)
        return epoch

    def _hear(self, timeout_s: float) -> None:
        readable, _, _ = select.select([self.sock], [], [], timeout_s)
        while readable:
            data, addr = self.sock.recvfrom(4096)
            sender = self._sources.get(addr)
            message = decode_telemetry(data, self.key) if sender is not None else None
            if sender is None or message is None or message["p"] != sender:
                self.refused += 1
            elif "event" in message:
                self.gate.heard(sender, message, time.monotonic_ns())
            readable, _, _ = select.select([self.sock], [], [], 0)

    def close(self) -> None:
        self.sock.close()
