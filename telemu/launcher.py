"""`telemu run`: netem, slave and master as three OS processes on 127.0.0.1 (docs/realtime.md).

The launcher binds every socket of the run itself and hands each child its
own (as `fd:N`), so no other local process can take a port in between, and
it knows every address it must hear from: telemetry is accepted only from
the three sockets it gave its children (docs/security.md). It picks a shared
monotonic epoch, starts the processes with the resolved config of the run
directory, shows the live dashboard, and when the run ends (its duration,
`q`, Ctrl-C or SIGTERM) stops them cleanly and writes the summary.

Each child's output goes to `<name>.log` and through the launcher, which
keeps the last lines: if a child dies, even on a full disk, its last words
are printed. Each child asks the kernel for SIGTERM if the launcher dies,
and also checks for it itself, so no process outlives a run.
"""

from __future__ import annotations

import asyncio
import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.live import Live

from common import auth
from common import recording as rec
from common.directions import DIRECTIONS
from telemu.config import Config
from telemu.dashboard import Board, plain_line, render
from telemu.keyboard import Keyboard
from telemu.report import StdoutConsole
from telemu.rundir import meta, write_config
from telemu.summary import summarize
from telemu.metrics import MASTER_COLUMNS, SLAVE_COLUMNS
from telemu.telemetry import decode as decode_telemetry

STARTUP_S = 2.0
"""Time from launch to the epoch: three interpreters import numpy on two cores meanwhile."""
STOP_GRACE_S = 5.0
PROCESSES = ("netem", "slave", "master")
TAIL_LINES = 20


def _udp(host: str = "127.0.0.1") -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    s.bind((host, 0))
    return s


class Sockets:
    """Every socket of a run, bound by the launcher: the children's, handed down, and its own."""

    CHILD = ("master", "slave", "netem_master", "netem_slave", "netem_control", "operator",
             "telemetry_master", "telemetry_slave", "telemetry_netem")

    def __init__(self) -> None:
        self.child = {name: _udp() for name in self.CHILD}
        self.keyboard = _udp()
        self.port = {name: s.getsockname()[1] for name, s in self.child.items()}
        self.port["keyboard"] = self.keyboard.getsockname()[1]
        self._fd = {name: s.fileno() for name, s in self.child.items()}
        """Each child socket's fd, as its child inherits it (kept after the launcher closes its copy)."""

    def at(self, name: str) -> str:
        return f"127.0.0.1:{self.port[name]}"

    def fd(self, name: str) -> str:
        return f"fd:{self._fd[name]}"

    def fds(self, *names: str) -> tuple[int, ...]:
        return tuple(self._fd[n] for n in names)

    def close_children(self) -> None:
        """The launcher's copies of what it handed down."""
        for s in self.child.values():
            s.close()


def commands(run_dir: Path, s: Sockets, epoch_ns: int, telemetry_port: int,
             key_file: Path | None = None) -> dict[str, tuple[list[str], tuple[int, ...]]]:
    """Each child's command line, and the fds it inherits."""
    def common(name: str) -> list[str]:
        return ["--config", str(run_dir / rec.CONFIG_TOML), "--clock", "monotonic",
                "--epoch-ns", str(epoch_ns), "--out", str(run_dir),
                "--telemetry", f"127.0.0.1:{telemetry_port}", "--telemetry-from", s.fd(f"telemetry_{name}"),
                "--parent-pid", str(os.getpid())]

    py = [sys.executable, "-m"]
    keyed = ["--key-file", str(key_file.resolve())] if key_file is not None else []
    return {
        "netem": (py + ["netem", "--bind", s.fd("netem_master"), "--peer", s.at("master"),
                        "--slave-bind", s.fd("netem_slave"), "--slave-peer", s.at("slave"),
                        "--control", s.fd("netem_control")] + keyed + common("netem"),
                  s.fds("netem_master", "netem_slave", "netem_control", "telemetry_netem")),
        "slave": (py + ["slave", "--bind", s.fd("slave"), "--peer", s.at("netem_slave")]
                  + keyed + common("slave"), s.fds("slave", "telemetry_slave")),
        "master": (py + ["master", "--bind", s.fd("master"), "--peer", s.at("netem_master"),
                         "--operator", s.fd("operator"), "--operator-peer", s.at("keyboard")]
                   + keyed + common("master"), s.fds("master", "operator", "telemetry_master")),
    }


def restart_command(command: list[str], s: Sockets) -> list[str]:
    """A child's command line to start it again by hand after it died: its sockets by address
    (the launcher's handed-down ones are gone with it), and not tied to the launcher."""
    by_fd = {s.fd(name): s.at(name) for name in Sockets.CHILD}
    out, skip = [], False
    for arg in command:
        if skip:
            skip = False
            continue
        if arg in ("--parent-pid", "--telemetry-from", "--telemetry"):
            skip = True
            continue
        out.append(by_fd.get(arg, arg))
    return out


class _TelemetryProtocol(asyncio.DatagramProtocol):
    def __init__(self, board: Board, sources: dict[tuple[str, int], str], key: bytes | None):
        self.board = board
        self.sources = sources
        """The children's telemetry addresses, and whose each is."""
        self.key = key
        self.bad = 0
        """Datagrams on the telemetry port that were not telemetry from a child."""

    def datagram_received(self, data: bytes, addr: Any) -> None:
        sender = self.sources.get(addr)
        message = decode_telemetry(data, self.key) if sender is not None else None
        if message is None or message["p"] != sender:
            self.bad += 1
            return
        self.board.update(message)


class ChildOutput:
    """A child's stdout and stderr: copied to its log, its last lines kept in memory."""

    def __init__(self, name: str, pipe: Any, log_path: Path):
        self.name = name
        self.pipe = pipe
        self.tail: deque[str] = deque(maxlen=TAIL_LINES)
        self._partial = b""
        try:
            self._log: Any = open(log_path, "ab")
        except OSError:
            self._log = None
        os.set_blocking(pipe.fileno(), False)

    def read(self) -> None:
        try:
            data = os.read(self.pipe.fileno(), 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            asyncio.get_running_loop().remove_reader(self.pipe.fileno())
            return
        if self._log is not None:
            try:
                self._log.write(data)
                self._log.flush()
            except OSError:  # a full disk: the lines are still kept here
                self._log = None
        *lines, self._partial = (self._partial + data).split(b"\n")
        self.tail.extend(line.decode(errors="replace") for line in lines if line.strip())

    def close(self) -> None:
        if self._partial.strip():
            self.tail.append(self._partial.decode(errors="replace"))
            self._partial = b""
        if self._log is not None:
            try:
                self._log.close()
            except OSError:
                pass


def dashboard_text(board: Board, width: int = 80, height: int = 24, now: float | None = None,
                   styles: bool = False) -> str:
    """One frame of the dashboard as a user's 80x24 terminal shows it (with its colours as
    escape codes if `styles`)."""
    console = Console(file=io.StringIO(), width=width, height=height, force_terminal=True,
                      color_system="standard" if styles else None, record=True, legacy_windows=False)
    console.print(render(board, width=width, now=now))
    return console.export_text(styles=styles)


async def launch(config: Config, run_dir: Path, headless: bool, argv: list[str],
                 key_file: Path | None = None) -> dict[str, Any]:
    write_config(run_dir, config)
    loop = asyncio.get_running_loop()
    secret = auth.read_key(key_file)
    epoch_ns = time.monotonic_ns() + round(STARTUP_S * 1e9)
    local_key = auth.derive(secret, "local", epoch_ns)
    board = Board(config.description or "run", config.master.configuration, config.run.duration_s,
                  config.control_ticks, config.feedback_ticks, config.run.tick_ms,
                  round(config.run.settle_s / config.T))
    sockets = Sockets()
    sources = {("127.0.0.1", sockets.port[f"telemetry_{n}"]): n for n in PROCESSES}
    transport, protocol = await loop.create_datagram_endpoint(
        lambda: _TelemetryProtocol(board, sources, local_key), local_addr=("127.0.0.1", 0))
    telemetry_port = transport.get_extra_info("sockname")[1]
    board.control = sockets.at("netem_control")
    cmds = commands(run_dir, sockets, epoch_ns, telemetry_port, key_file)
    stop = asyncio.Event()
    stop_reason = {"why": "duration"}

    def request_stop(why: str) -> None:
        stop_reason["why"] = stop_reason["why"] if stop.is_set() else why
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, request_stop, signal.Signals(sig).name)

    procs: dict[str, subprocess.Popen] = {}
    outputs: dict[str, ChildOutput] = {}
    for name in PROCESSES:
        command, fds = cmds[name]
        procs[name] = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, cwd=os.getcwd(), pass_fds=fds)
        outputs[name] = ChildOutput(name, procs[name].stdout, run_dir / f"{name}.log")
        loop.add_reader(procs[name].stdout.fileno(), outputs[name].read)
    sockets.close_children()
    rec.write_json(run_dir / "processes.json", {
        "launcher": os.getpid(), **{n: p.pid for n, p in procs.items()},
        "ports": sockets.port, "telemetry_port": telemetry_port,
        "commands": {n: c for n, (c, _) in cmds.items()},
        "restart_commands": {n: restart_command(c, sockets) for n, (c, _) in cmds.items()}})

    interactive = not headless and sys.stdout.isatty()
    console = StdoutConsole()
    keyboard = Keyboard(board, sockets.keyboard, ("127.0.0.1", sockets.port["operator"]),
                        request_stop, local_key)
    endpoints = (procs["master"], procs["slave"])

    async def watch() -> None:
        last_line = 0.0
        waiting_said = False
        while not stop.is_set():
            if all(p.poll() is not None for p in endpoints):
                return
            if not interactive and time.monotonic() - last_line >= 1.0:
                last_line = time.monotonic()
                if board.processes:
                    print(plain_line(board), flush=True)
                elif not waiting_said:
                    waiting_said = True
                    print("waiting for the processes to report (the run starts "
                          f"{STARTUP_S:g} s after launch)", flush=True)
            await asyncio.sleep(0.1)

    def frame():
        return render(board, width=console.width)

    try:
        if interactive:
            with Live(frame(), console=console, refresh_per_second=4, transient=False) as live, \
                    keyboard.attached(loop):
                task = asyncio.ensure_future(watch())
                while not task.done():
                    keyboard.resend()
                    live.update(frame())
                    await asyncio.sleep(0.25)
                live.update(frame())
        else:
            await watch()
    finally:
        if stop.is_set():
            for p in endpoints:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
        await _wait_all(endpoints, STOP_GRACE_S + (0 if stop.is_set() else 2 * STARTUP_S))
        if procs["netem"].poll() is None:
            procs["netem"].send_signal(signal.SIGTERM)
        await _wait_all((procs["netem"],), STOP_GRACE_S)
        for out in outputs.values():
            out.read()
            out.close()
        transport.close()
        sockets.keyboard.close()

    exit_codes = {n: p.returncode for n, p in procs.items()}
    for name, code in exit_codes.items():
        if code != 0 and outputs[name].tail:
            print(f"telemu: {name} exited with {code}; its last words:\n  "
                  + "\n  ".join(outputs[name].tail), file=sys.stderr)
    summary = realtime_summary(config, run_dir, exit_codes)
    ended_early = any(exit_codes[n] != 0 for n in ("master", "slave"))
    summary["stopped_by"] = stop_reason["why"] if stop.is_set() or not ended_early else "process failure"
    summary["telemetry_rejected"] = protocol.bad
    summary["dashboard"] = dashboard_text(board)
    try:
        (run_dir / "dashboard.txt").write_text(summary.pop("dashboard"))
        rec.write_json(run_dir / rec.SUMMARY_JSON, summary)
        stats = _stats(run_dir)
        rec.write_json(run_dir / rec.META_JSON, meta(
            config, "realtime", stats.get("netem", {}).get("seeds", {}),
            {n: stats.get(n, {}).get("session") for n in ("master", "slave")},
            {"kind": "monotonic", "t0_ns": epoch_ns, "startup_s": STARTUP_S}, argv))
    except OSError as e:
        summary.setdefault("warnings", []).append(
            f"cannot write the summary into {run_dir}: {e.strerror or e}")
    return summary


async def _wait_all(procs, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
        await asyncio.sleep(0.05)
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait()


def _stats(run_dir: Path) -> dict[str, dict[str, Any]]:
    """Each process's own account of the run (<name>_stats.json), where it could write one."""
    out = {}
    for name in PROCESSES:
        path = run_dir / f"{name}_stats.json"
        try:
            out[name] = json.loads(path.read_text())
        except (OSError, ValueError):
            pass
    return out


def _rows(path: Path) -> int:
    """Complete rows on disk (for a process that could not say how many ticks it ran)."""
    try:
        with open(path, "rb") as f:
            return max(0, sum(1 for line in f if line.endswith(b"\n")) - 1)
    except OSError:
        return 0


def realtime_summary(config: Config, run_dir: Path, exit_codes: dict[str, int]) -> dict[str, Any]:
    """summary.json of a real-time run: metrics from the CSVs, counts from each process's stats."""
    stats = _stats(run_dir)
    netem = stats.get("netem")
    warnings = []
    try:
        master = rec.read_columns(rec.run_file(run_dir, rec.MASTER), MASTER_COLUMNS)
        slave = rec.read_columns(rec.run_file(run_dir, rec.SLAVE), SLAVE_COLUMNS)
    except rec.BadRunFile as e:  # e.g. a process died before writing its header
        warnings.append(f"no trajectory metrics: {e}")
        master = {"r": np.zeros(0), "state": np.zeros(0, dtype=object)}
        slave = {"theta_act": np.zeros(0), "theta_model": np.zeros(0), "state": np.zeros(0, dtype=object)}
    ticks = {n: stats[n]["ticks"] if n in stats else _rows(run_dir / f"{n}.csv") for n in ("master", "slave")}
    summary = summarize(config, master, slave, stats, netem.get("links") if netem else None, ticks["slave"])
    for d in DIRECTIONS:
        receiver = "slave" if d == "master_to_slave" else "master"
        summary["directions"][d]["foreign"] = stats.get(receiver, {}).get("foreign", 0)
    summary["processes"] = {
        n: {"exit_code": exit_codes.get(n),
            "stopped_by": stats[n]["stopped_by"] if n in stats else _killed(exit_codes.get(n)),
            **({"ticks": ticks[n]} if n in ticks else {}),
            **({"failure": stats[n]["failure"]} if stats.get(n, {}).get("failure") else {})}
        for n in PROCESSES}
    summary["exit_codes"] = exit_codes
    summary["lateness_us"] = {n: stats[n]["lateness_us"] for n in ("master", "slave") if n in stats}
    summary["overruns"] = {n: stats[n]["overruns"] for n in ("master", "slave") if n in stats}
    summary["ticks_executed"] = ticks
    summary["cpu_fraction"] = {n: s["cpu_s"] / s["wall_s"] for n, s in stats.items() if s.get("wall_s")}
    summary["loops"] = {n: stats[n]["loop"] for n in ("master", "slave", "netem") if "loop" in stats.get(n, {})}
    if netem:
        summary["netem_release_lateness_us"] = netem["release_lateness_us"]
        summary["netem_early_releases"] = netem["early"]
    for n in PROCESSES:
        if n not in stats:
            warnings.append(f"{n} left no stats ({summary['processes'][n]['stopped_by']}): "
                            "its counts are missing from this summary")
    late = []
    for n in ("master", "slave"):
        done, over = ticks[n], summary["overruns"].get(n, 0)
        if done and over > config.run.late_tick_limit * done:
            late.append(f"{n}: {over} of {done} ticks ({100 * over / done:.1f} %) started a whole "
                        f"tick late: this machine could not hold tick_ms = {config.run.tick_ms:g}, "
                        "so the run was not real time")
    summary["realtime_ok"] = not late
    summary["warnings"] = warnings + late
    return summary


def _killed(code: int | None) -> str:
    if code is None:
        return "unknown"
    return f"killed by {signal.Signals(-code).name}" if code < 0 else f"exited {code} without stats"


def run(config: Config, run_dir: Path, headless: bool, argv: list[str],
        key_file: Path | None = None) -> dict[str, Any]:
    import uvloop

    return uvloop.run(launch(config, run_dir, headless, argv, key_file))
