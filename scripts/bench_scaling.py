"""How real time scales, for docs/performance.md's scaling table, with references in the same run.

1. Tick period. A headless `telemu run` at tick periods of 4, 2, 1 and 0.5 ms,
   each beside the time.sleep floor ticker at the same period: CPU of master,
   slave and netem, and tick lateness p50/p99 against the floor's. (The
   preset's gains stay as they are; the loop is what is measured, not the
   tracking.)
2. Datagram rate. netem alone (`python -m telemu.netem`, the preset's 100-400 ms
   delay), fed by a load generator in this process that sends half the rate
   each way from the two peers' sockets and drains what netem sends back:
   netem's CPU, its release lateness p50/p99 and its early releases at each
   rate, and the highest rate at which release p99 stays within 1 ms.

    python scripts/bench_scaling.py [--duration 15] [--ticks 4,2,1,0.5]
                                    [--rates 2000,5000,10000,20000,40000,60000] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_realtime import ROOT, measure

from telemu.starter import Starter

RELEASE_P99_LIMIT_US = 1000.0
BURSTS_PER_S = 1000
"""The generator sends in bursts, one per millisecond, as a 1 kHz pair would."""
LOAD_DATAGRAM = bytes(range(48))
"""About the size of a control datagram; netem does not decode what it carries."""


def tick_scaling(preset: str, duration: float, tick_ms: float) -> dict:
    # Measured, not judged: a period this machine cannot hold shows in the figures, not as a failure.
    summary, ref = measure(preset, duration, (f"run.tick_ms={tick_ms:g}", "run.late_tick_limit=1"), ("floor",),
                           round(tick_ms * 1e6))
    floor = ref["floor"]
    row = {"tick_ms": tick_ms, "floor": floor, "netem_early": summary["netem_early_releases"]}
    for name in ("master", "slave"):
        f = summary["lateness_us"][name]
        row[name] = {"cpu": summary["cpu_fraction"][name], "p50_us": f["p50"], "p99_us": f["p99"],
                     "p50_vs_floor": f["p50"] / floor["p50"], "p99_vs_floor": f["p99"] / floor["p99"],
                     "overruns": summary["overruns"][name]}
    nf = summary["netem_release_lateness_us"]
    row["netem"] = {"cpu": summary["cpu_fraction"]["netem"], "p50_us": nf["p50"], "p99_us": nf["p99"]}
    return row


def loopback() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    s.setblocking(False)
    return s


def address(s: socket.socket) -> str:
    host, port = s.getsockname()
    return f"{host}:{port}"


def netem_under_load(preset: str, duration: float, rate: int) -> dict:
    """netem alone at `rate` datagrams/s in all (half each way)."""
    master, slave = loopback(), loopback()  # the generator's two peers
    bind, slave_bind = loopback(), loopback()  # netem's sockets, handed down
    per_burst = rate / 2 / BURSTS_PER_S
    targets = (bind.getsockname(), slave_bind.getsockname())
    starter = Starter(("netem",))  # netem starts when it is ready (docs/realtime.md)
    with tempfile.TemporaryDirectory() as tmp:
        netem = subprocess.Popen(
            [sys.executable, "-m", "telemu.netem", "--bind", f"fd:{bind.fileno()}", "--peer", address(master),
             "--slave-bind", f"fd:{slave_bind.fileno()}", "--slave-peer", address(slave),
             "--config", preset, "--clock", "monotonic", *starter.arguments("netem"),
             "--duration", str(duration), "--out", tmp],
            pass_fds=(bind.fileno(), slave_bind.fileno()), cwd=ROOT, stderr=subprocess.PIPE)
        bind.close(), slave_bind.close()
        epoch = starter.go({"netem": netem})
        starter.close()
        sent = received = 0
        owed = 0.0
        k = 0
        stop = epoch + round(duration * 1e9)
        while time.monotonic_ns() < epoch:
            time.sleep(0.01)
        while (now := time.monotonic_ns()) < stop:
            deadline = epoch + k * 1_000_000_000 // BURSTS_PER_S
            if now < deadline:
                readable, _, _ = select.select([master, slave], [], [], (deadline - now) / 1e9)
                for s in readable:
                    received += drain(s)
                continue
            owed += per_burst
            n, owed = int(owed), owed - int(owed)
            for _ in range(n):
                master.sendto(LOAD_DATAGRAM, targets[0])
                slave.sendto(LOAD_DATAGRAM, targets[1])
            sent += 2 * n
            k += 1
        netem.wait()
        if netem.returncode != 0:
            raise SystemExit(f"netem failed: {netem.stderr.read().decode()}")
        stats = json.loads((Path(tmp) / "netem_stats.json").read_text())
    for s in (master, slave):
        received += drain(s)
        s.close()
    release = stats["release_lateness_us"]
    return {"rate": rate, "sent": sent, "received": received, "cpu": stats["cpu_s"] / stats["wall_s"],
            "p50_us": release["p50"], "p99_us": release["p99"], "early": stats["early"]}


def drain(s: socket.socket) -> int:
    n = 0
    while True:
        try:
            s.recv(2048)
        except BlockingIOError:
            return n
        n += 1


def print_ticks(preset: str, duration: float, ticks: list[dict]) -> None:
    print(f"telemu run {preset}, {duration:g} s per tick period, headless; "
          "the time.sleep floor at the same period in the same run\n")
    print(f"{'tick':>6s} | {'CPU % of a core':^23s} | {'master lateness µs':^24s} | "
          f"{'slave lateness µs':^24s} | {'floor µs':^13s} | netem p99")
    print(f"{'ms':>6s} | {'master':>7s} {'slave':>7s} {'netem':>7s} | {'p50':>6s} {'p99':>6s} {'p99/fl':>10s} | "
          f"{'p50':>6s} {'p99':>6s} {'p99/fl':>10s} | {'p50':>6s} {'p99':>6s} | µs")
    for r in ticks:
        m, s, n, f = r["master"], r["slave"], r["netem"], r["floor"]
        print(f"{r['tick_ms']:6g} | {100 * m['cpu']:7.1f} {100 * s['cpu']:7.1f} {100 * n['cpu']:7.1f} | "
              f"{m['p50_us']:6.1f} {m['p99_us']:6.1f} {m['p99_vs_floor']:9.2f}x | "
              f"{s['p50_us']:6.1f} {s['p99_us']:6.1f} {s['p99_vs_floor']:9.2f}x | "
              f"{f['p50']:6.1f} {f['p99']:6.1f} | {n['p99_us']:.0f}")


def print_rates(preset: str, duration: float, rates: list[dict]) -> None:
    print(f"\nnetem alone under load ({preset}'s delays), {duration:g} s per rate\n")
    print(f"{'datagrams/s':>12s} {'CPU %':>7s} {'release p50 µs':>15s} {'p99 µs':>8s} {'early':>6s} "
          f"{'sent':>8s} {'back':>8s}")
    for r in rates:
        print(f"{r['rate']:12d} {100 * r['cpu']:7.1f} {r['p50_us']:15.1f} {r['p99_us']:8.1f} {r['early']:6d} "
              f"{r['sent']:8d} {r['received']:8d}")
    within = [r["rate"] for r in rates if r["p99_us"] <= RELEASE_P99_LIMIT_US]
    print(f"\nhighest rate tried with release p99 <= {RELEASE_P99_LIMIT_US:g} µs: "
          + (f"{max(within)} datagrams/s" if within else "none of these"))
    print("(the generator shares the machine: on 2 cores, netem and it together use both)")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument("--preset", default="paper-asp-noload")
    p.add_argument("--ticks", default="4,2,1,0.5", help="tick periods, ms")
    p.add_argument("--rates", default="2000,5000,10000,20000,40000,60000", help="datagrams/s through netem")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    ticks = [tick_scaling(args.preset, args.duration, float(t)) for t in args.ticks.split(",") if t]
    if ticks:
        print_ticks(args.preset, args.duration, ticks)
    rates = [netem_under_load(args.preset, args.duration, int(r)) for r in args.rates.split(",") if r]
    if rates:
        print_rates(args.preset, args.duration, rates)
    if args.json:
        args.json.write_text(json.dumps({"ticks": ticks, "rates": rates}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
