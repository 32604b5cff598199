"""`telemu run`: netem, slave and master as three OS processes on 127.0.0.1 (SPEC §9).

The launcher picks free ports and a shared monotonic epoch, starts the three
processes with the resolved config of the run directory, shows the live
dashboard from their telemetry, and when the run ends (its duration,
Ctrl-C or SIGTERM) stops them cleanly and writes the summary. Each child
asks the kernel for SIGTERM if the launcher dies, and also checks for it
itself, so no process outlives a run.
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
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import msgpack
from rich.console import Console
from rich.live import Live

from common import recording as rec
from common.config import Config
from telemu.dashboard import Board, plain_line, render
from telemu.keyboard import Keyboard
from telemu.metrics import direction_counts, trajectory_metrics

STARTUP_S = 2.0
"""Time from launch to the epoch: three interpreters import numpy on two cores meanwhile."""
STOP_GRACE_S = 5.0
PROCESSES = ("netem", "slave", "master")


def free_udp_ports(n: int) -> list[int]:
    """n distinct free UDP ports on 127.0.0.1 (held open together so none repeats)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def commands(run_dir: Path, ports: dict[str, int], epoch_ns: int, telemetry_port: int,
             key_file: Path | None = None) -> dict[str, list[str]]:
    def at(name: str) -> str:
        return f"127.0.0.1:{ports[name]}"

    common = ["--config", str(run_dir / rec.CONFIG_TOML), "--clock", "monotonic",
              "--epoch-ns", str(epoch_ns), "--out", str(run_dir),
              "--telemetry", f"127.0.0.1:{telemetry_port}", "--parent-pid", str(os.getpid())]
    py = [sys.executable, "-m"]
    # netem forwards bytes it need not understand: only the endpoints hold the key.
    keyed = ["--key-file", str(key_file.resolve())] if key_file is not None else []
    return {
        "netem": py + ["netem", "--bind", at("netem_master"), "--peer", at("master"),
                       "--slave-bind", at("netem_slave"), "--slave-peer", at("slave"),
                       "--control", at("netem_control")] + common,
        "slave": py + ["slave", "--bind", at("slave"), "--peer", at("netem_slave")] + keyed + common,
        "master": py + ["master", "--bind", at("master"), "--peer", at("netem_master"),
                        "--operator", at("operator")] + keyed + common,
    }


class _TelemetryProtocol(asyncio.DatagramProtocol):
    def __init__(self, board: Board):
        self.board = board
        self.bad = 0
        """Datagrams on the telemetry port that were not telemetry."""

    def datagram_received(self, data: bytes, addr: Any) -> None:
        try:
            message = msgpack.unpackb(data, raw=False)
        except Exception:  # telemetry is advisory: junk is counted, never fatal
            self.bad += 1
            return
        if isinstance(message, dict):
            self.board.update(message)


def dashboard_text(board: Board, width: int = 80, height: int = 24) -> str:
    """One frame of the dashboard as a user's 80x24 terminal shows it."""
    console = Console(file=io.StringIO(), width=width, height=height, force_terminal=True,
                      color_system=None, record=True, legacy_windows=False)
    console.print(render(board))
    return console.export_text()


async def launch(config: Config, run_dir: Path, headless: bool, argv: list[str],
                 key_file: Path | None = None) -> dict[str, Any]:
    run_dir.mkdir(parents=True, exist_ok=True)
    rec.write_config(run_dir, config)
    loop = asyncio.get_running_loop()
    board = Board(config.description or "run", config.master.configuration, config.run.duration_s)
    transport, protocol = await loop.create_datagram_endpoint(
        lambda: _TelemetryProtocol(board), local_addr=("127.0.0.1", 0))
    telemetry_port = transport.get_extra_info("sockname")[1]
    names = ("master", "slave", "netem_master", "netem_slave", "operator", "netem_control")
    ports = dict(zip(names, free_udp_ports(len(names))))
    epoch_ns = time.monotonic_ns() + round(STARTUP_S * 1e9)
    board.control = f"127.0.0.1:{ports['netem_control']}"
    cmds = commands(run_dir, ports, epoch_ns, telemetry_port, key_file)
    stop = asyncio.Event()
    stop_reason = {"why": "duration"}

    def request_stop(why: str) -> None:
        stop_reason["why"] = why
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, request_stop, signal.Signals(sig).name)

    procs: dict[str, subprocess.Popen] = {}
    for name in PROCESSES:
        log = open(run_dir / f"{name}.log", "w")
        procs[name] = subprocess.Popen(cmds[name], stdout=log, stderr=subprocess.STDOUT,
                                       stdin=subprocess.DEVNULL, cwd=os.getcwd())
        log.close()
    rec.write_json(run_dir / "processes.json", {
        "launcher": os.getpid(), **{n: p.pid for n, p in procs.items()},
        "ports": ports, "telemetry_port": telemetry_port, "commands": cmds})

    interactive = not headless and sys.stdout.isatty()
    console = Console()
    keyboard = Keyboard(board, ("127.0.0.1", ports["operator"]), request_stop)
    endpoints = (procs["master"], procs["slave"])

    async def watch() -> None:
        last_line = 0.0
        while not stop.is_set():
            if all(p.poll() is not None for p in endpoints):
                return
            if not interactive and time.monotonic() - last_line >= 1.0:
                last_line = time.monotonic()
                print(plain_line(board), flush=True)
            await asyncio.sleep(0.1)

    try:
        if interactive:
            with Live(render(board), console=console, refresh_per_second=4, transient=False) as live, \
                    keyboard.attached(loop):
                task = asyncio.ensure_future(watch())
                while not task.done():
                    keyboard.resend()
                    live.update(render(board))
                    await asyncio.sleep(0.25)
                live.update(render(board))
        else:
            await watch()
    finally:
        if stop.is_set():
            for p in endpoints:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
        await _wait_all(endpoints, STOP_GRACE_S + (0 if stop.is_set() else 2 * STARTUP_S))
        procs["netem"].send_signal(signal.SIGTERM)
        await _wait_all((procs["netem"],), STOP_GRACE_S)
        transport.close()

    (run_dir / "dashboard.txt").write_text(dashboard_text(board))
    exit_codes = {n: p.returncode for n, p in procs.items()}
    summary = realtime_summary(config, run_dir)
    summary["stopped_by"] = stop_reason["why"]
    summary["exit_codes"] = exit_codes
    summary["telemetry_rejected"] = protocol.bad
    rec.write_json(run_dir / rec.SUMMARY_JSON, summary)
    stats = _stats(run_dir)
    rec.write_json(run_dir / rec.META_JSON, rec.meta(
        config, "realtime", stats.get("netem", {}).get("seeds", {}),
        {n: stats.get(n, {}).get("session") for n in ("master", "slave")},
        {"kind": "monotonic", "t0_ns": epoch_ns, "startup_s": STARTUP_S}, argv))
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
    out = {}
    for name in PROCESSES:
        path = run_dir / f"{name}_stats.json"
        if path.is_file():
            out[name] = json.loads(path.read_text())
    return out


def realtime_summary(config: Config, run_dir: Path) -> dict[str, Any]:
    """summary.json of a real-time run: metrics from the CSVs, counts from each process's stats."""
    summary = trajectory_metrics(config, rec.read_csv_columns(run_dir / rec.MASTER_CSV),
                                 rec.read_csv_columns(run_dir / rec.SLAVE_CSV))
    stats = _stats(run_dir)
    netem = stats.get("netem", {})
    links = netem.get("links", {})
    directions = {}
    for d, sender, receiver in (("master_to_slave", "master", "slave"),
                                ("slave_to_master", "slave", "master")):
        tx, rx = stats.get(sender, {}), stats.get(receiver, {})
        link = links.get(d)
        link_ns = None
        if link is not None:
            link_ns = SimpleNamespace(**link)
        directions[d] = direction_counts(tx.get("sent", 0), link_ns,
                                         SimpleNamespace(**rx.get("regulator", {})) if rx else
                                         _empty_regulator(), rx.get("rejected", {}))
        directions[d]["foreign"] = rx.get("foreign", 0)
    summary["directions"] = directions
    summary["lateness_us"] = {n: stats[n]["lateness_us"] for n in ("master", "slave") if n in stats}
    summary["overruns"] = {n: stats[n]["overruns"] for n in ("master", "slave") if n in stats}
    summary["ticks_executed"] = {n: stats[n]["ticks"] for n in ("master", "slave") if n in stats}
    summary["cpu_fraction"] = {n: s["cpu_s"] / s["wall_s"] for n, s in stats.items() if s.get("wall_s")}
    if netem:
        summary["netem_release_lateness_us"] = netem["release_lateness_us"]
        summary["netem_early_releases"] = netem["early"]
    summary["configuration"] = config.master.configuration
    summary["ticks"] = summary["ticks_executed"].get("slave", 0)
    summary["duration_s"] = summary["ticks"] * config.T
    summary["settle_s"] = config.run.settle_s
    return summary


def _empty_regulator() -> SimpleNamespace:
    from common.regulator import RegulatorStats

    return SimpleNamespace(**RegulatorStats().__dict__)


def run(config: Config, run_dir: Path, headless: bool, argv: list[str],
        key_file: Path | None = None) -> dict[str, Any]:
    import uvloop

    return uvloop.run(launch(config, run_dir, headless, argv, key_file))
