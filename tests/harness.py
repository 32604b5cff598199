"""Real sessions to attack (tests/test_attacks.py, scripts/chaos.py).

`Session` starts master, slave and netem as separate processes on loopback,
by hand, with an on-path relay between netem and the slave: the position of
an attacker on the network (docs/security.md). The relay forwards both ways,
records what it saw, and can inject datagrams towards the slave, or towards
netem (which forwards them to the master), from the address they trust.

Under P1 conditions the slave's trajectory is fully determined by the
config, so an attacked run can be compared with the virtual-time run of the
same config bit for bit (`unattacked`).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from telemu.common import codec
from telemu.common.config import RunConfig
from telemu.common.realtime_os import apply
from telemu.common.recording import read_columns
from telemu.config import load_config
from telemu.starter import Starter, StartFailed
from telemu.virtual_driver import simulate

# The relay adds a hop: keep the drawn delays clear of the 400 ms regulated delay.
P1_MARGIN = ["netem.master_to_slave.delay.max_ms=350.0", "netem.slave_to_master.delay.max_ms=350.0"]


def telemu_here(*args: str) -> SimpleNamespace:
    """`telemu ARGS` through its own entry point, in this process: its exit status and what it
    printed, as a process would give them. A command that ends when it is done costs about 2 s of
    CPU less this way (no imports, numba's functions already loaded), which the suite's 2 cores
    spend on its real-time tests instead. The processes of a run (master, slave, netem) are
    started as processes."""
    from telemu import cli

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = cli.main(list(args))
        except SystemExit as stop:  # argparse: --help, --version, a usage error
            status = stop.code if isinstance(stop.code, int) else int(stop.code is not None)
    return SimpleNamespace(returncode=status, stdout=out.getvalue(), stderr=err.getvalue())


def free_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def unattacked(config_path: Path) -> np.ndarray:
    """theta_act of the same config run in virtual time, without any attack."""
    run = simulate(load_config(config_path))
    return np.array([row.theta_act for row in run.slave_rows])


def rss_kib(pid: int) -> int:
    """A live process's resident set, KiB (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


class Relay(threading.Thread):
    """Forwards datagrams between netem's slave side and the slave, and injects on demand."""

    def __init__(self, sock: socket.socket, netem: tuple[str, int], slave: tuple[str, int], keep: int = 64):
        super().__init__(daemon=True)
        self.sock, self.netem, self.slave = sock, netem, slave
        self.to_slave: list[bytes] = []
        """The first `keep` datagrams netem sent the slave (genuine control datagrams)."""
        self.to_netem: list[bytes] = []
        self.keep = keep
        self._stop = threading.Event()

    def run(self) -> None:
        # The relay is the network between netem and the slave: as real-time as netem itself
        # (run.realtime_priority's default; this thread only, where the system permits it).
        apply(RunConfig().realtime_priority)
        while not self._stop.is_set():
            readable, _, _ = select.select([self.sock], [], [], 0.05)
            if not readable:
                continue
            try:
                data, addr = self.sock.recvfrom(4096)
            except OSError:
                continue
            if addr == self.netem:
                if len(self.to_slave) < self.keep:
                    self.to_slave.append(data)
                self._send(data, self.slave)
            elif addr == self.slave:
                if len(self.to_netem) < self.keep:
                    self.to_netem.append(data)
                self._send(data, self.netem)

    def _send(self, data: bytes, to: tuple[str, int]) -> None:
        try:
            self.sock.sendto(data, to)
        except OSError:
            pass

    def inject_to_slave(self, data: bytes) -> None:
        self._send(data, self.slave)

    def inject_to_master(self, data: bytes) -> None:
        """Through netem, which takes it for the slave's and forwards it to the master."""
        self._send(data, self.netem)

    def stop(self) -> None:
        self._stop.set()


class Session:
    """One run of master, slave and netem by hand, with the relay on the slave's side."""

    def __init__(self, out: Path, config: str, duration_s: float, key_file: Path | None = None,
                 overrides: tuple[str, ...] = ()):
        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        socks = {n: free_socket() for n in ("master", "slave", "netem_master", "netem_slave", "relay",
                                            "control")}
        self.ports = {n: s.getsockname()[1] for n, s in socks.items()}
        for name, s in socks.items():
            if name != "relay":
                s.close()  # the processes bind these themselves, by address
        self.relay = Relay(socks["relay"], self.at("netem_slave"), self.at("slave"))
        self.starter = Starter(("netem", "slave", "master"), key_file)
        self.epoch_ns = 0
        """Fixed by `start`, once every process is ready."""
        common = ["--config", config, "--duration", str(duration_s), "--clock", "monotonic",
                  *[a for o in overrides for a in ("--set", o)]]
        keyed = ["--key-file", str(key_file)] if key_file is not None else []
        port = lambda n: f"127.0.0.1:{self.ports[n]}"  # noqa: E731
        self.commands = {
            "netem": ["telemu.netem", "--bind", port("netem_master"), "--peer", port("master"),
                      "--slave-bind", port("netem_slave"), "--slave-peer", port("relay"),
                      "--control", port("control"), "--duration", str(duration_s + 1)],
            "slave": ["telemu.slave", "--bind", port("slave"), "--peer", port("relay")],
            "master": ["telemu.master", "--bind", port("master"), "--peer", port("netem_master")],
        }
        for name, command in self.commands.items():
            command[1:1] = common if name != "netem" else common[:2] + common[4:]
            command.extend(keyed + ["--out", str(out / name)] + self.starter.arguments(name))
        self.procs: dict[str, subprocess.Popen] = {}

    def at(self, name: str) -> tuple[str, int]:
        return "127.0.0.1", self.ports[name]

    def start(self) -> Session:
        """Start the three and return once each is ready and has its go (telemu/starter.py)."""
        # The codec's verdict is compiled: its first call in this process loads numba (0.35 s and
        # more, holding the GIL). Made mid-run, by a test reading the datagrams, it stalled the
        # relay's thread until its socket's buffer overflowed and it lost feedback.
        codec.decode(codec.encode(codec.Kind.CONTROL, 1, 0, 0, [0.0]))
        self.relay.start()
        for name in ("netem", "slave", "master"):
            self.procs[name] = subprocess.Popen(
                [sys.executable, "-m", *self.commands[name]], stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True)
        try:
            self.epoch_ns = self.starter.go(self.procs)
        except StartFailed:
            self.kill()
            raise
        return self

    def seconds_in(self) -> float:
        return (time.monotonic_ns() - self.epoch_ns) / 1e9

    def wait_until(self, t_s: float) -> None:
        """Sleep until t_s seconds after the epoch."""
        delay = t_s - self.seconds_in()
        if delay > 0:
            time.sleep(delay)

    def finish(self, timeout_s: float = 60.0) -> dict[str, int]:
        """Wait for master and slave to end, stop netem; the exit codes."""
        codes = {}
        for name in ("master", "slave"):
            codes[name] = self.procs[name].wait(timeout=timeout_s)
        netem = self.procs["netem"]
        if netem.poll() is None:
            netem.send_signal(signal.SIGTERM)
        codes["netem"] = netem.wait(timeout=timeout_s)
        self.relay.stop()
        self.starter.close()
        return codes

    def output(self, name: str) -> str:
        return self.procs[name].stdout.read() if self.procs[name].stdout else ""

    def slave_columns(self, *names: str):
        return read_columns(self.out / "slave" / "slave.csv", names or None)

    def pid(self, name: str) -> int:
        return self.procs[name].pid

    def kill(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
        self.relay.stop()


def write_config(session_dir: Path, name: str, overrides: list[str]) -> Path:
    """The resolved config of a session, as the sim will read it."""
    from telemu.common.config_files import to_toml

    config = load_config(name, overrides)
    path = session_dir / "config.toml"
    session_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(to_toml(config.table()))
    return path


def check_netem_records(netem_dir: Path) -> None:
    """netem.csv held to netem_stats.json, whichever loop wrote them: each direction's packets
    numbered 0 .. received-1, one fate each and one more per extra copy, the counts by outcome
    the stats' counts, and nothing released before its time."""
    links = json.loads((netem_dir / "netem_stats.json").read_text())["links"]
    fates = read_columns(netem_dir / "netem.csv", ("direction", "index", "scheduled_ns", "released_ns", "outcome"))
    for direction, stats in links.items():
        mine = fates["direction"] == direction
        index, outcome = fates["index"][mine], fates["outcome"][mine]
        assert np.array_equal(np.unique(index), np.arange(stats["received"])), direction
        assert len(index) == stats["received"] + stats["duplicated"], direction
        counts = Counter(outcome)
        assert counts["delivered"] + counts["duplicate"] + counts["corrupted"] == stats["delivered"], direction
        assert (counts["lost"], counts["dropped"]) == (stats["lost"], stats["dropped"]), direction
        released = fates["released_ns"][mine] >= 0
        assert np.all(fates["released_ns"][mine][released] >= fates["scheduled_ns"][mine][released]), direction


def control(address: tuple[str, int], *words: str) -> tuple[int, dict]:
    """`telemu ctl ADDRESS stats | set DIRECTION KEY=VALUE...`, asked from this process: a new
    `telemu ctl` process takes seconds to start on a busy machine, which a short run cannot wait for.
    (exit status as the command's, the reply; {"error": why} if there was none)."""
    from telemu.common.config_files import apply_overrides
    from telemu.ctl import ask

    if words[0] == "stats":
        request: dict = {"op": "stats"}
    else:
        request = {"op": "set", "direction": words[1], "config": apply_overrides({}, list(words[2:]))}
    reply = ask(address, request, None, 5.0)
    if isinstance(reply, str):
        return 1, {"error": reply}
    return (0 if reply.get("ok") else 1), reply


def pause(pid: int, seconds: float) -> None:
    """SIGSTOP a process for `seconds`, then let it go on."""
    os.kill(pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(pid, signal.SIGCONT)
