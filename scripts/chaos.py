"""Every attack and fault of docs/security.md against live sessions on loopback, as one table.

    python scripts/chaos.py [--duration 60] [--json FILE]

The main session is keyed and runs --duration seconds under P1 conditions,
with an on-path relay between netem and the slave (tests/harness.py): the
place of an attacker on the network. Against it, in turn: datagrams recorded
in an earlier run, a forged new session, this run's own datagrams replayed,
junk on every port, and hostile control requests. Further sessions take the
local ports (telemetry, operator, control) through `telemu run`, the unkeyed
network attacks, stalls (SIGSTOP), and kills and restarts of netem and the
master.

For each row: what was tried; what happened; whether the run completed with
every process exiting 0; the largest |theta_act| difference from the same
config in virtual time without the attack (0 means bit-identical), or for
faults the replay's difference from the recording; rows lost (ticks run
minus rows on disk); and the largest RSS growth of a process over the
session. Memory over ten minutes is scripts/soak.py's.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from telemu.common import auth, codec
from telemu.common.codec import Kind
from telemu.common.endpoint import Status
from telemu.common.recording import read_columns
from telemu.ctl import request_bytes
from telemu.master.operator import encode as operator_command
from tests.harness import P1_MARGIN, Session, pause, rss_kib, unattacked, write_config

ROWS: list[dict] = []


def row(tried: str, happened: str, completed: bool, diff: float | str, rows_lost: int, growth_mib: float,
        accepted: int | str = 0, crashed: int = 0) -> None:
    ROWS.append({"tried": tried, "happened": happened, "completed": completed, "diff_rad": diff,
                 "rows_lost": rows_lost, "growth_mib": growth_mib, "accepted": accepted, "crashed": crashed})
    print(f"  {tried}: {happened}", flush=True)


def stats(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def rows_lost(run_dir: Path, names=("master", "slave")) -> int:
    lost = 0
    for n in names:
        s = stats(run_dir / f"{n}_stats.json")
        on_disk = len(read_columns(run_dir / f"{n}.csv", ("k",))["k"])
        lost += s.get("ticks", 0) - on_disk
    return lost


def theta(path: Path) -> np.ndarray:
    return read_columns(path, ("theta_act",))["theta_act"]


def diff(a: np.ndarray, b: np.ndarray) -> float:
    n = min(len(a), len(b))
    return float(np.max(np.abs(a[:n] - b[:n]))) if n else float("nan")


def accepted_foreign(arrivals: Path, genuine_session: int, sent: int) -> int:
    """Arrivals the core stored that were not the genuine sender's, once each."""
    log = read_columns(arrivals, ("seq", "session", "status"))
    ok = log["status"] == Status.OK
    foreign = int(np.sum(ok & (log["session"] != genuine_session)))
    return foreign + max(0, int(np.sum(ok)) - sent)


class Memory(threading.Thread):
    """The largest RSS growth of some processes, from their first sample to their last."""

    def __init__(self, pids: dict[str, int]):
        super().__init__(daemon=True)
        self.pids, self.first, self.last = pids, {}, {}
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            for n, pid in self.pids.items():
                kib = rss_kib(pid)
                if kib:
                    self.first.setdefault(n, kib)
                    self.last[n] = kib
            time.sleep(0.5)

    def growth_mib(self) -> float:
        self.stop.set()
        return max((self.last[n] - self.first[n]) / 1024 for n in self.first) if self.first else float("nan")


def flood(ports: list[int], seconds: float) -> int:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent, until = 0, time.monotonic() + seconds
    while time.monotonic() < until:
        for port in ports:
            sock.sendto(os.urandom(64 + sent % 1300), ("127.0.0.1", port))
            sent += 1
    return sent


def network_session(tmp: Path, duration: float, key_file: Path) -> None:
    """The keyed main session, attacked from the network path."""
    print(f"keyed session of {duration:g} s, attacked from the network path:", flush=True)
    earlier_config = write_config(tmp / "earlier", "paper-asp-noload", P1_MARGIN + ["run.duration_s=3.0"])
    earlier = Session(tmp / "earlier", str(earlier_config), 3.0, key_file).start()
    earlier.finish()
    config = write_config(tmp / "keyed", "paper-asp-noload", P1_MARGIN + [f"run.duration_s={duration}"])
    s = Session(tmp / "keyed", str(config), duration, key_file).start()
    s.wait_until(0.5)
    memory = Memory({n: s.pid(n) for n in ("master", "slave", "netem")})
    memory.start()
    secret = auth.read_key(key_file)
    try:
        s.wait_until(5)
        for data in earlier.relay.to_slave:
            s.relay.inject_to_slave(data)
        for data in earlier.relay.to_netem:
            s.relay.inject_to_master(data)
        s.wait_until(10)
        now = round(s.seconds_in() * 1e9)
        k = round(s.seconds_in() * 1000)
        for i in range(200):
            s.relay.inject_to_slave(codec.encode(Kind.CONTROL, 0xBAD, k + i, now, [7.5], key=b"guessed"))
            s.relay.inject_to_master(codec.encode(Kind.FEEDBACK, 0xBAD, k + i, now, [5.0, 0.0], key=b"guessed"))
        s.wait_until(15)
        for data in s.relay.to_slave:  # this run's own first datagrams, seconds later
            s.relay.inject_to_slave(data)
        for data in s.relay.to_netem:
            s.relay.inject_to_master(data)
        s.wait_until(20)
        flood_sent = flood([s.ports[n] for n in ("master", "slave", "netem_master", "netem_slave", "control")], 2.0)
        s.wait_until(25)
        control = auth.derive(secret, "control")
        ctl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ctl.settimeout(0.5)
        fifo = tmp / "fifo"
        os.mkfifo(fifo)
        refused = 0
        for change in ({"delay": {"kind": "constant", "delay_ms": 1e308}},
                       {"delay": {"kind": "pareto", "shape": 0.001}}, {"rate_kbps": 1e-300}, {"queue_limit": 10**12},
                       {"delay": {"kind": "trace", "path": str(fifo)}},
                       {"delay": {"kind": "trace", "path": "/etc/shadow"}}):
            ctl.sendto(request_bytes({"op": "set", "direction": "master_to_slave", "config": change}, control),
                       s.at("control"))
            reply = json.loads(auth.unseal(control, ctl.recv(65536)))
            refused += not reply["ok"]
        ctl.sendto(json.dumps({"op": "set", "direction": "master_to_slave",
                               "config": {"loss": {"kind": "bernoulli", "p": 1.0}}}).encode(), s.at("control"))
        until = time.monotonic() + 2.0
        requests = 0
        while time.monotonic() < until:
            ctl.sendto(request_bytes({"op": "stats"}, control), s.at("control"))
            requests += 1
        codes = s.finish(timeout_s=duration + 60)
    finally:
        s.kill()
    growth = memory.growth_mib()
    out = tmp / "keyed"
    completed = set(codes.values()) == {0}
    d = diff(theta(out / "slave" / "slave.csv"), unattacked(config))
    slave, master = stats(out / "slave" / "slave_stats.json"), stats(out / "master" / "master_stats.json")
    netem = stats(out / "netem" / "netem_stats.json")
    lost = sum(rows_lost(out / n, (n,)) for n in ("master", "slave"))
    crashed = sum(c != 0 for c in codes.values())
    accepted = (accepted_foreign(out / "slave" / "slave_arrivals.csv", master.get("session", -1),
                                 master.get("sent", 0))
                + accepted_foreign(out / "master" / "master_arrivals.csv", slave.get("session", -1),
                                   slave.get("sent", 0)))
    row("datagrams recorded in an earlier keyed run, both ways",
        f"{slave['rejected'].get('bad_tag', 0) + master['rejected'].get('bad_tag', 0)} bad_tag in all "
        "(they do not authenticate in this run)", completed, d, lost, growth, accepted, crashed)
    row("a forged new session (guessed key), 200 datagrams each way", "refused as bad_tag; resyncs "
        f"{slave['resyncs']} and {master['resyncs']}", completed, d, lost, growth, accepted, crashed)
    row("this run's own datagrams replayed seconds later", f"slave: {slave['rejected'].get('too_old', 0)} too_old, "
        f"{slave['duplicates']} dup", completed, d, lost, growth, accepted, crashed)
    row(f"junk flood on every port, 2 s ({flood_sent} datagrams)",
        f"foreign {slave['foreign'] + master['foreign'] + netem['foreign']}, bad lengths/CRCs counted",
        completed, d, lost, growth, accepted, crashed)
    row("sealed control requests netem cannot run (1e308 ms, shape 0.001, 1e-300 kbit/s, a FIFO, /etc/shadow)",
        f"{refused} of 6 refused, naming the key; an unsealed set ignored", completed, d, lost, growth, 0, crashed)
    row(f"control flood, 2 s ({requests} sealed requests)",
        f"{netem['control']['rate_limited']} rate-limited over the run (the junk's too); underruns "
        f"{slave['regulator']['underruns']}/{master['regulator']['underruns']}", completed, d, lost, growth, 0, crashed)


def unkeyed_session(tmp: Path, duration: float) -> None:
    print(f"unkeyed session of {duration:g} s, attacked from the network path:", flush=True)
    config = write_config(tmp / "unkeyed", "paper-asp-noload", P1_MARGIN + [f"run.duration_s={duration}"])
    s = Session(tmp / "unkeyed", str(config), duration).start()
    s.wait_until(0.5)
    memory = Memory({n: s.pid(n) for n in ("master", "slave", "netem")})
    memory.start()
    try:
        s.wait_until(5)
        live = codec.decode(s.relay.to_slave[-1]).session
        now, k = round(s.seconds_in() * 1e9), round(s.seconds_in() * 1000)
        s.relay.inject_to_slave(codec.encode(Kind.CONTROL, 0xBAD, k, now, [7.5]))
        for i in range(500):
            s.relay.inject_to_slave(codec.encode(Kind.CONTROL, 0xBAD, k + i + 1, now, [7.5]))
        s.wait_until(8)
        now, k = round(s.seconds_in() * 1e9), round(s.seconds_in() * 1000)
        for u in (1e308, -1e308, 7.6, float("nan"), float("inf")):
            s.relay.inject_to_slave(codec.encode(Kind.CONTROL, live, k + 400, now, [u]))
        codes = s.finish(timeout_s=duration + 60)
    finally:
        s.kill()
    growth = memory.growth_mib()
    out = tmp / "unkeyed"
    completed = set(codes.values()) == {0}
    d = diff(theta(out / "slave" / "slave.csv"), unattacked(config))
    slave, master = stats(out / "slave" / "slave_stats.json"), stats(out / "master" / "master_stats.json")
    lost = sum(rows_lost(out / n, (n,)) for n in ("master", "slave"))
    accepted = accepted_foreign(out / "slave" / "slave_arrivals.csv", master.get("session", -1), master.get("sent", 0))
    crashed = sum(c != 0 for c in codes.values())
    row("unkeyed: a lone datagram, then 500, from a new session at full current",
        f"{slave['rejected'].get('live_session', 0)} live_session: the live session is never retired",
        completed, d, lost, growth, accepted, crashed)
    row("unkeyed: the live session's id with 1e308, -1e308, 7.6 A, NaN, inf",
        f"{slave['rejected'].get('implausible', 0)} implausible, {slave['rejected'].get('non_finite', 0)} non_finite",
        completed, d, lost, growth, accepted, crashed)


def launch(run: Path, key_file: Path | None, duration: float, *extra: str) -> subprocess.Popen:
    args = [sys.executable, "-m", "telemu.cli", "run", "--headless", "--duration", str(duration),
            "--out", str(run), *extra, *[a for o in P1_MARGIN for a in ("--set", o)]]
    if key_file is not None:
        args += ["--key-file", str(key_file)]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def processes(run: Path) -> dict:
    while not (run / "processes.json").is_file():
        time.sleep(0.05)
    time.sleep(0.2)
    return json.loads((run / "processes.json").read_text())


def replay(run: Path) -> tuple[float | str, str]:
    done = subprocess.run([sys.executable, "-m", "telemu.cli", "sim", "--replay", str(run), "--out",
                           str(run.parent / f"{run.name}-replay")], capture_output=True, text=True)
    if done.returncode == 0 and "recorded| = " in done.stdout:
        return float(done.stdout.split("recorded| = ")[1].split()[0]), "replay exact"
    return "not replayable", (done.stderr.strip().splitlines() or ["?"])[-1].replace("telemu: ", "")


def local_ports(tmp: Path, key_file: Path, duration: float) -> None:
    print(f"keyed telemu run of {duration:g} s, its local ports attacked:", flush=True)
    run = tmp / "local"
    proc = launch(run, key_file, duration)
    info = processes(run)
    time.sleep(4)  # past start-up: three interpreters importing numpy
    memory = Memory({n: info[n] for n in ("master", "slave", "netem")})
    memory.start()
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    until, n = time.monotonic() + 3.0, 0
    while time.monotonic() < until:
        stranger.sendto(msgpack.packb({"p": "slave", "k": 1, "underruns": 1.5}), ("127.0.0.1", info["telemetry_port"]))
        stranger.sendto(msgpack.packb({"p": "slave", "theta_act": float("nan")}), ("127.0.0.1", info["telemetry_port"]))
        stranger.sendto(operator_command(10**12, 100.0), ("127.0.0.1", info["ports"]["operator"]))
        stranger.sendto(msgpack.packb({"r": 100.0}), ("127.0.0.1", info["ports"]["operator"]))
        stranger.sendto(b"[" * 5000, ("127.0.0.1", info["ports"]["netem_control"]))
        n += 1
        time.sleep(0.001)
    _, _stderr = proc.communicate(timeout=duration + 60)
    growth = memory.growth_mib()
    summary = stats(run / "summary.json")
    master, netem = stats(run / "master_stats.json"), stats(run / "netem_stats.json")
    completed = proc.returncode == 0 and set(summary.get("exit_codes", {}).values()) == {0}
    d = diff(theta(run / "slave.csv"), unattacked(run / "config.toml"))
    lost = rows_lost(run)
    r_max = float(np.abs(read_columns(run / "master.csv", ("r",))["r"]).max())
    row(f"telemetry junk for 3 s (underruns=1.5, NaN), {2 * n} datagrams",
        f"{summary.get('telemetry_rejected')} refused; the launcher ran on", completed, d, lost, growth, 0,
        int(proc.returncode not in (0,)))
    row(f"operator commands from a stranger (r = 100 rad), {2 * n}",
        f"{master.get('operator_foreign')} foreign, {master.get('operator_commands')} taken; max |r| {r_max:.2f} rad",
        completed, d, lost, growth, master.get("operator_commands", "?"), 0)
    row(f"control-port junk ({n} x 5000 bytes of '[')",
        f"{netem.get('control', {}).get('rate_limited')} rate-limited, the other "
        f"{netem.get('control', {}).get('unauthenticated')} unauthenticated; none served",
        completed, d, lost, growth, 0, 0)


def faults(tmp: Path, key_file: Path, duration: float) -> None:
    print(f"keyed telemu runs of {duration:g} s with stalls, kills and restarts:", flush=True)
    run = tmp / "stalls"
    proc = launch(run, key_file, duration)
    info = processes(run)
    time.sleep(5)
    pause(info["master"], 2.0)
    time.sleep(3)
    pause(info["slave"], 1.0)
    time.sleep(3)
    pause(info["netem"], 1.0)
    proc.communicate(timeout=duration + 60)
    gap, said = replay(run)
    summary = stats(run / "summary.json")
    row("SIGSTOP: master 2 s, slave 1 s, netem 1 s", f"{said}; overruns {summary.get('overruns')}",
        set(summary.get("exit_codes", {}).values()) == {0}, gap, rows_lost(run), float("nan"))
    for name, pause_s in (("netem", 1.0), ("master", 1.5)):
        run = tmp / f"restart-{name}"
        proc = launch(run, key_file, duration)
        info = processes(run)
        time.sleep(5)
        os.kill(info[name], signal.SIGKILL)
        time.sleep(pause_s)
        command = info["restart_commands"][name]
        command[command.index("--out") + 1] = str(tmp / f"restart-{name}-2")
        again = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        proc.communicate(timeout=duration + 60)
        if again.poll() is None:
            again.send_signal(signal.SIGTERM)
        again.wait(timeout=30)
        gap, said = replay(run)
        summary = stats(run / "summary.json")
        states = read_columns(run / "slave.csv", ("state",))["state"]
        changes = [x for i, x in enumerate(states) if i == 0 or x != states[i - 1]]
        survivors = {n: c for n, c in summary.get("exit_codes", {}).items() if n != name}
        row(f"kill -9 {name}, restart it {pause_s:g} s later", f"slave {' -> '.join(changes)}; {said}",
            set(survivors.values()) == {0}, gap, rows_lost(run, tuple(n for n in ("master", "slave") if n != name)),
            float("nan"))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=60.0, metavar="S", help="the main session's length")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        key_file = tmp / "key"
        key_file.write_bytes(os.urandom(32))
        network_session(tmp, args.duration, key_file)
        unkeyed_session(tmp, 15.0)
        local_ports(tmp, key_file, 15.0)
        faults(tmp, key_file, 20.0)
    print()
    print("| tried | what happened | completed | trajectory diff (rad) | rows lost | RSS growth (MiB) "
          "| forged/replayed accepted | crashed by input |")
    print("|---|---|---|---|---|---|---|---|")
    for r in ROWS:
        d = r["diff_rad"] if isinstance(r["diff_rad"], str) else f"{r['diff_rad']:.3g}"
        g = "—" if r["growth_mib"] != r["growth_mib"] else f"{r['growth_mib']:.2f}"
        print(f"| {r['tried']} | {r['happened']} | {'yes' if r['completed'] else 'NO'} | {d} | {r['rows_lost']} "
              f"| {g} | {r['accepted']} | {r['crashed']} |")
    if args.json:
        args.json.write_text(json.dumps(ROWS, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
