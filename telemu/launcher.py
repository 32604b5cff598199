"""`telemu run`: netem, slave and master as three OS processes on 127.0.0.1 (docs/realtime.md).

The launcher binds every socket of the run itself and hands each child its
own (as `fd:N`), so no other local process can take a port in between, and
it knows every address it must hear from: telemetry is accepted only from
the three sockets it gave its children (docs/security.md). It starts the
processes with the resolved config of the run directory, waits until each
says it is ready, then fixes a shared monotonic epoch and sends it to them
(common/readiness.py); it shows the live dashboard, and when the run ends
(its duration, `q`, Ctrl-C or SIGTERM) stops them cleanly and writes the
summary.

Each child's output goes to `<name>.log` and through the launcher, which
keeps the last lines: if a child dies, even on a full disk, its last words
are printed. Each child asks the kernel for SIGTERM if the launcher dies,
and also checks for it itself, so no process outlives a run.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from rich.console import Console, Group
from rich.live import Live
from rich.spinner import Spinner
from rich.text import Text

from telemu import manifest, offset
from telemu.common import auth
from telemu.common import recording as rec
from telemu.common.directions import DIRECTIONS
from telemu.common.readiness import START_MARGIN_NS, StartGate, go_message
from telemu.config import Config
from telemu.dashboard import Board, plain_line, render
from telemu.keyboard import Keyboard
from telemu.metrics import MASTER_COLUMNS, slave_columns
from telemu.report import StdoutConsole
from telemu.rundir import meta, write_config
from telemu.summary import summarize
from telemu.telemetry import decode as decode_telemetry

STOP_GRACE_S = 5.0
DEVICE_PERIOD_S = 0.01
"""How often the operator's device's r goes to the master."""
GO_CONFIRM_NS = 1_000_000_000
"""A child that has not confirmed the go this long after the epoch failed to start."""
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


def commands(run_dir: Path, s: Sockets, run_id: str, telemetry_port: int, key_file: Path | None = None,
             clock_offsets: dict[str, float] | None = None) -> dict[str, tuple[list[str], tuple[int, ...]]]:
    """Each child's command line, and the fds it inherits. Each says when it is ready and waits
    for the launcher's go, which gives the epoch (common/readiness.py)."""
    def common(name: str) -> list[str]:
        offset = (clock_offsets or {}).get(name, 0.0)
        return ["--config", str(run_dir / rec.CONFIG_TOML), "--clock", "monotonic",
                *(["--clock-offset-ms", repr(offset)] if offset else []),
                "--wait-for-go", "--run-id", run_id, "--out", str(run_dir),
                "--telemetry", f"127.0.0.1:{telemetry_port}", "--telemetry-from", s.fd(f"telemetry_{name}"),
                "--parent-pid", str(os.getpid())]

    py = [sys.executable, "-m"]
    keyed = ["--key-file", str(key_file.resolve())] if key_file is not None else []
    return {
        "netem": (py + ["telemu.netem", "--bind", s.fd("netem_master"), "--peer", s.at("master"),
                        "--slave-bind", s.fd("netem_slave"), "--slave-peer", s.at("slave"),
                        "--control", s.fd("netem_control")] + keyed + common("netem"),
                  s.fds("netem_master", "netem_slave", "netem_control", "telemetry_netem")),
        "slave": (py + ["telemu.slave", "--bind", s.fd("slave"), "--peer", s.at("netem_slave")]
                  + keyed + common("slave"), s.fds("slave", "telemetry_slave")),
        "master": (py + ["telemu.master", "--bind", s.fd("master"), "--peer", s.at("netem_master"),
                         "--operator", s.fd("operator"), "--operator-peer", s.at("keyboard")]
                   + keyed + common("master"), s.fds("master", "operator", "telemetry_master")),
    }


def restart_command(command: list[str], s: Sockets, epoch_ns: int) -> list[str]:
    """A child's command line to start it again by hand after it died: its sockets by address
    (the launcher's handed-down ones are gone with it), not tied to the launcher, and rejoining
    the run under way at its epoch (the run id, which its keys are bound to, stays)."""
    by_fd = {s.fd(name): s.at(name) for name in Sockets.CHILD}
    out, skip = [], False
    for arg in command:
        if skip:
            skip = False
            continue
        if arg in ("--parent-pid", "--telemetry-from", "--telemetry"):
            skip = True
            continue
        if arg == "--wait-for-go":
            out += ["--epoch-ns", str(epoch_ns), "--rejoin"]
            continue
        out.append(by_fd.get(arg, arg))
    return out


class _TelemetryProtocol(asyncio.DatagramProtocol):
    def __init__(self, board: Board, gate: StartGate, sources: dict[tuple[str, int], str], key: bytes | None):
        self.board = board
        self.gate = gate
        self.sources = sources
        """The children's telemetry addresses, and whose each is."""
        self.key = key
        self.bad = 0
        """Datagrams on the telemetry port that were not telemetry from a child."""
        self.transport: Any = None

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        sender = self.sources.get(addr)
        message = decode_telemetry(data, self.key) if sender is not None else None
        if sender is None or message is None or message["p"] != sender:
            self.bad += 1
            return
        if "event" in message:
            self.gate.heard(sender, message, time.monotonic_ns())
        self.board.update(message)

    def send(self, message: dict[str, Any], to: tuple[str, int]) -> None:
        self.transport.sendto(auth.seal(self.key, msgpack.packb(message, use_bin_type=True)), to)


class ChildOutput:
    """A child's stdout and stderr: copied to its log, its last lines kept in memory."""

    def __init__(self, name: str, pipe: Any, log_path: Path):
        self.name = name
        self.pipe = pipe
        self.tail: deque[str] = deque(maxlen=TAIL_LINES)
        self._partial = b""
        try:
            self._log: Any = rec.create_new(log_path, binary=True)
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


class StartFailed(Exception):
    """The run could not start: one line naming the process and what it was waiting for."""

    def __init__(self, message: str, stopped_by: str = ""):
        super().__init__(message)
        self.stopped_by = stopped_by
        """The signal or key that stopped it, if it was stopped rather than failed."""


class Launch:
    """One `telemu run`: its sockets, keys and children, their start, and their end."""

    def __init__(self, config: Config, run_dir: Path, key_file: Path | None,
                 clock_offsets: dict[str, float] | None = None):
        self.config = config
        self.device: Any = None
        """The operator's input device (telemu/device_input.py), if the config names one."""
        self.run_dir = run_dir
        self.key_file = key_file
        self.clock_offsets = clock_offsets or {}
        """--clock-offset-ms: how far each process's clock is told to run ahead (a drill)."""
        self.run_id = secrets.token_hex(16)
        """What the run's keys are bound to (common/auth.py), drawn afresh for every run."""
        self.local_key = auth.derive(auth.read_key(key_file), "local", run_id=self.run_id)
        self.board = Board(config.description or "run", config.master.configuration, config.run.duration_s,
                           config.control_ticks, config.feedback_ticks, config.run.tick_ms,
                           round(config.run.settle_s / config.T))
        self.sockets = Sockets()
        self.gate = StartGate(PROCESSES, self.run_id, time.monotonic_ns())
        self.procs: dict[str, subprocess.Popen] = {}
        self.outputs: dict[str, ChildOutput] = {}
        self.stop = asyncio.Event()
        self.stop_reason = "duration"
        self.protocol = _TelemetryProtocol(self.board, self.gate, {
            ("127.0.0.1", self.sockets.port[f"telemetry_{n}"]): n for n in PROCESSES}, self.local_key)
        self._transport: Any = None
        self._processes: dict[str, Any] = {}

    def request_stop(self, why: str) -> None:
        if not self.stop.is_set():
            self.stop_reason = why
        self.stop.set()

    async def listen(self) -> None:
        """The launcher's telemetry socket: it hears only the three sockets it hands down."""
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(lambda: self.protocol,
                                                                 local_addr=("127.0.0.1", 0))
        self.board.control = self.sockets.at("netem_control")
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)

    def spawn(self) -> None:
        """Start the three children, each told to say when it is ready and wait for the go."""
        loop = asyncio.get_running_loop()
        telemetry_port = self._transport.get_extra_info("sockname")[1]
        cmds = commands(self.run_dir, self.sockets, self.run_id, telemetry_port, self.key_file, self.clock_offsets)
        self.gate.launched_ns = time.monotonic_ns()
        for name in PROCESSES:
            command, fds = cmds[name]
            proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, cwd=os.getcwd(), pass_fds=fds)
            self.procs[name] = proc
            pipe = proc.stdout
            assert pipe is not None  # stdout=PIPE
            self.outputs[name] = ChildOutput(name, pipe, self.run_dir / f"{name}.log")
            loop.add_reader(pipe.fileno(), self.outputs[name].read)
        self.sockets.close_children()
        self._processes = {
            "launcher": os.getpid(), **{n: p.pid for n, p in self.procs.items()},
            "ports": self.sockets.port, "telemetry_port": telemetry_port, "run_id": self.run_id,
            "commands": {n: c for n, (c, _) in cmds.items()}}
        rec.write_json(self.run_dir / "processes.json", self._processes)

    async def start(self, on_progress: Any) -> int:
        """Wait until all three are ready, fix the epoch and send the go until each confirms it;
        the epoch. Raises StartFailed if a child exits first, or is not ready in time."""
        bound_ns = round(self.config.run.ready_timeout_s * 1e9)
        gate = self.gate
        while not gate.all_ready:
            now = time.monotonic_ns()
            for name, proc in self.procs.items():
                if proc.poll() is not None and gate.progress[name].ready_ns is None:
                    raise StartFailed(f"{name} exited with {proc.returncode} before it was ready "
                                      f"(it was {gate.progress[name].doing})")
            if now - gate.launched_ns > bound_ns:
                late = ", ".join(f"{n} ({doing})" for n, doing in gate.waiting_for())
                raise StartFailed(f"not ready within {bound_ns / 1e9:g} s (run.ready_timeout_s): {late}")
            if self.stop.is_set():
                raise StartFailed(f"stopped by {self.stop_reason} before the run started",
                                  stopped_by=self.stop_reason)
            on_progress()
            await asyncio.sleep(0.05)
        epoch = gate.fix_epoch(time.monotonic_ns())
        self.board.loops = {n: p.loop for n, p in gate.progress.items()}
        self._processes["epoch_ns"] = epoch
        self._processes["ready_after_s"] = gate.ready_after_s()
        self._processes["restart_commands"] = {n: restart_command(c, self.sockets, epoch)
                                               for n, c in self._processes["commands"].items()}
        rec.write_json(self.run_dir / "processes.json", self._processes)
        on_progress()
        while not all(p.armed for p in gate.progress.values()):
            now = time.monotonic_ns()
            if now > epoch + GO_CONFIRM_NS:
                silent = [n for n, p in gate.progress.items() if not p.armed]
                raise StartFailed(f"{', '.join(silent)} never confirmed the go")
            for name in gate.to_send(now):
                self.protocol.send(go_message(self.run_id, epoch),
                                   ("127.0.0.1", self.sockets.port[f"telemetry_{name}"]))
            await asyncio.sleep(0.005)
        return epoch

    def endpoints_done(self) -> bool:
        return all(self.procs[n].poll() is not None for n in ("master", "slave"))

    async def end(self, started: bool) -> None:
        """Stop the children: master and slave first (at the end of their duration they stop
        themselves), then netem; whatever does not stop is killed."""
        endpoints = (self.procs["master"], self.procs["slave"])
        if self.stop.is_set() or not started:
            for p in endpoints:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
        await _wait_all(endpoints, STOP_GRACE_S)
        if self.procs["netem"].poll() is None:
            self.procs["netem"].send_signal(signal.SIGTERM)
        await _wait_all((self.procs["netem"],), STOP_GRACE_S)
        for out in self.outputs.values():
            out.read()
            out.close()
        self._transport.close()
        self.sockets.keyboard.close()

    def last_words(self) -> list[str]:
        """For each child that exited abnormally, its last lines."""
        return [f"{name} exited with {p.returncode}; its last words:\n  " + "\n  ".join(self.outputs[name].tail)
                for name, p in self.procs.items() if p.returncode != 0 and self.outputs[name].tail]

    def summary(self, argv: list[str]) -> dict[str, Any]:
        """summary.json, dashboard.txt and meta.json, written; the summary."""
        exit_codes = {n: p.returncode for n, p in self.procs.items()}
        summary = realtime_summary(self.config, self.run_dir, exit_codes)
        ended_early = any(exit_codes[n] != 0 for n in ("master", "slave"))
        summary["stopped_by"] = self.stop_reason if self.stop.is_set() or not ended_early else "process failure"
        summary["telemetry_rejected"] = self.protocol.bad
        summary["clock_offset"] = self._clock_offset()
        summary["start"] = {"ready_after_s": self.gate.ready_after_s(),
                            "loops": {n: p.loop for n, p in self.gate.progress.items()},
                            "notes": {n: p.note for n, p in self.gate.progress.items() if p.note}}
        if self.device is not None:
            summary["operator_device"] = {"name": self.device.name, "lost": self.device.lost,
                                          **self.device.axis.counts()}
        try:
            # The frame as of the last telemetry heard, not of now: the children have stopped
            # sending by the time this is written, which is the end of the run, not a silence.
            last_heard = max(self.board.heard.values(), default=None)
            rec.write_atomic(self.run_dir / "dashboard.txt", dashboard_text(self.board, now=last_heard).encode())
            rec.write_json(self.run_dir / rec.SUMMARY_JSON, summary)
            stats = _stats(self.run_dir)
            rec.write_json(self.run_dir / rec.META_JSON, meta(
                self.config, "realtime", stats.get("netem", {}).get("seeds", {}),
                {n: stats.get(n, {}).get("session") for n in ("master", "slave")},
                {"kind": "monotonic", "t0_ns": self.gate.epoch_ns, "run_id": self.run_id,
                 "ready_after_s": self.gate.ready_after_s(), "start_margin_s": START_MARGIN_NS / 1e9}, argv))
            manifest.close_run(self.run_dir)
        except OSError as e:
            summary.setdefault("warnings", []).append(
                f"cannot write the summary into {self.run_dir}: {e.strerror or e}")
        return summary


    def _clock_offset(self) -> dict[str, Any] | None:
        """summary.json's clock offset, from the arrival logs, and clock_offset.csv (telemu/offset.py)."""
        c = self.config
        try:
            rows, record = offset.analyse(self.run_dir, self.run_dir, c.T, c.control_ticks * c.run.tick_ms,
                                          c.feedback_ticks * c.run.tick_ms)
            offset.write_csv(self.run_dir, rows)
        except (rec.BadRunFile, OSError) as e:
            return {"error": f"not estimated: {e}"}
        if record is not None and self.clock_offsets:
            record["applied_ms"] = self.clock_offsets.get("slave", 0.0) - self.clock_offsets.get("master", 0.0)
        return record


class View:
    """What the operator sees: the start's progress, then the dashboard (or plain lines)."""

    def __init__(self, launch: Launch, interactive: bool):
        self.launch = launch
        self.interactive = interactive
        self.console = StdoutConsole()
        self._said: set[str] = set()
        self._last_line = 0.0

    def frame(self) -> Any:
        gate = self.launch.gate
        if gate.epoch_ns is None:
            return Group(Spinner("dots", text=Text("getting ready: " + gate.describe(time.monotonic_ns()))),
                         Text("the run starts once all three are ready; q or Ctrl-C stops it", style="dim"))
        return render(self.launch.board, width=self.console.width)

    def progress(self) -> None:
        """In plain mode, one line for each thing that changed in the start."""
        if self.interactive:
            return
        gate = self.launch.gate
        lines = []
        if "waiting" not in self._said:
            lines.append(("waiting", f"telemu: getting ready: waiting for {', '.join(gate.names)} "
                                     "to be ready (imports, sockets, files, compiled loops)"))
        for name, p in gate.progress.items():
            if p.ready_ns is not None:
                lines.append((f"ready {name}", f"telemu: {name} ready after "
                              f"{(p.ready_ns - gate.launched_ns) / 1e9:.1f} s ({p.loop or 'its loop'})"
                              + (f"; {p.note}" if p.note else "")))
        if gate.epoch_ns is not None:
            lines.append(("epoch", f"telemu: all ready; the run starts in {START_MARGIN_NS / 1e9:g} s"))
        for key, line in lines:
            if key not in self._said:
                self._said.add(key)
                print(line, flush=True)

    def tick(self) -> None:
        """In plain mode, a line a second once the processes report."""
        if self.interactive or time.monotonic() - self._last_line < 1.0:
            return
        self._last_line = time.monotonic()
        if self.launch.board.processes:
            print(plain_line(self.launch.board), flush=True)


async def launch(config: Config, run_dir: Path, headless: bool, argv: list[str],
                 key_file: Path | None = None, clock_offsets: dict[str, float] | None = None,
                 device: Any = None) -> dict[str, Any]:
    """Run the three processes: start them, wait until all are ready, fix the epoch, show the
    run, stop them and write the summary. Raises StartFailed if the run could not start.
    `device`: the operator's input device, opened (`open_device`), which drives r."""
    write_config(run_dir, config)
    run = Launch(config, run_dir, key_file, clock_offsets)
    run.device = device
    await run.listen()
    run.spawn()
    view = View(run, interactive=not headless and sys.stdout.isatty())
    keyboard = Keyboard(run.board, run.sockets.keyboard, ("127.0.0.1", run.sockets.port["operator"]),
                        run.request_stop, run.local_key, device)
    epoch = None

    async def drive() -> None:
        """The device's r to the master at 100 Hz (the keyboard's own resends are a few a second)."""
        while True:
            keyboard.resend()
            await asyncio.sleep(DEVICE_PERIOD_S)

    async def until_done() -> None:
        nonlocal epoch
        epoch = await run.start(view.progress)
        while not run.stop.is_set() and not run.endpoints_done():
            view.tick()
            await asyncio.sleep(0.1)

    loop = asyncio.get_running_loop()
    devices = contextlib.ExitStack()
    if device is not None:
        devices.enter_context(device.attached(loop))
        devices.callback(asyncio.ensure_future(drive()).cancel)
    try:
        if view.interactive:
            with Live(view.frame(), console=view.console, refresh_per_second=4, transient=False) as live, \
                    keyboard.attached(loop):
                task = asyncio.ensure_future(until_done())
                while not task.done():
                    keyboard.resend()
                    live.update(view.frame())
                    await asyncio.sleep(0.25)
                if epoch is not None:
                    live.update(view.frame())
                task.result()
        else:
            await until_done()
    finally:
        devices.close()
        await run.end(started=epoch is not None)
    for words in run.last_words():
        print(f"telemu: {words}", file=sys.stderr)
    return run.summary(argv)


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
            out[name] = rec.read_json(path)
        except rec.BadRunFile:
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
        slave = rec.read_columns(rec.run_file(run_dir, rec.SLAVE), slave_columns(config))
    except rec.BadRunFile as e:  # e.g. a process died before writing its header
        warnings.append(f"no trajectory metrics: {e}")
        master = {"r": np.zeros(0), "state": np.zeros(0, dtype=object)}
        slave = {c: np.zeros(0, dtype=object if c == "state" else float) for c in slave_columns(config)}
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
    warnings += [f"{n} left no stats ({summary['processes'][n]['stopped_by']}): its counts are missing "
                 "from this summary" for n in PROCESSES if n not in stats]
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
        key_file: Path | None = None, clock_offsets: dict[str, float] | None = None,
        device: Any = None) -> dict[str, Any]:
    import uvloop

    return uvloop.run(launch(config, run_dir, headless, argv, key_file, clock_offsets, device))


def open_device(config: Config) -> Any:
    """The operator's input device the config names, opened (StartupError naming the key if it
    cannot be), or None."""
    if config.operator is None:
        return None
    from telemu.device_input import DeviceInput

    return DeviceInput(config.operator, lambda text: print(f"telemu: {text}", file=sys.stderr, flush=True))
