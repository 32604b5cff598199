"""Real-time figures of `telemu run` against reference tickers measured in the same run (docs/performance.md).

Starts a headless `telemu run` and, on the same epoch and for the same time,
reference tickers in their own processes (scripts/tickers.py): the blocking
time.sleep floor, asyncio's call_at, uvloop's call_at, a pair of bare I/O
loops (telemu's wait, read what waits, send a full datagram to each other, and
nothing else: the CPU an endpoint costs before it does any work), and the bare
relay they send through (read each datagram, send it on 250 ms later, and
nothing else: the CPU netem costs before it does any work). Prints
for master and slave the tick lateness p50/p99/p99.9/max and overruns, CPU
per process, netem's release lateness and early releases, each beside the
references, with ratios.

    python scripts/bench_realtime.py [--duration 30] [--preset paper-asp-noload] [--repeat 3]
                                     [--loops auto,python] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
REFERENCES = ("floor", "naive", "uvloop", "io-a", "io-b", "relay")
"""io-a and io-b are one pair of the `io` ticker, sending to each other through the `relay`: an
endpoint's bare I/O, and netem's."""
CPU_TARGETS = {"master": 0.08, "slave": 0.08, "netem": 0.10}
"""Of one core, at 1 kHz and 2000 datagrams/s (docs/performance.md)."""
REFERENCE_LAG_NS = 1_000_000_000
"""The reference tickers start this long after the run's epoch and stop as long before its end."""


def free_ports(n: int) -> list[int]:
    import socket

    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for sock in socks:
        sock.bind(("127.0.0.1", 0))
    ports = [sock.getsockname()[1] for sock in socks]
    for sock in socks:
        sock.close()
    return ports


def run_epoch(run: Path, launcher: subprocess.Popen) -> int:
    """The epoch of a `telemu run`, once it has fixed it (processes.json says so): the run starts
    only when its processes are ready (docs/realtime.md)."""
    while True:
        if launcher.poll() is not None:
            raise SystemExit(f"telemu run failed: {launcher.stderr.read()}")
        try:
            info = json.loads((run / "processes.json").read_text())
        except (OSError, ValueError):  # not written yet, or being written
            info = {}
        if "epoch_ns" in info:
            return int(info["epoch_ns"])
        time.sleep(0.02)


def measure(preset: str, duration: float, overrides: tuple[str, ...] = (),
            references: tuple[str, ...] = REFERENCES, period_ns: int = 1_000_000) -> tuple[dict, dict]:
    """A headless `telemu run` and, on its epoch and for as long, each reference ticker in its own
    process: (the run's summary.json, {reference: its figures})."""
    sets = [a for o in overrides for a in ("--set", o)]
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        launcher = subprocess.Popen([sys.executable, "-m", "telemu.cli", "run", preset, *sets,
                                     "--headless", "--duration", str(duration), "--out", str(run)],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT)
        epoch = run_epoch(run, launcher)
        ports = dict(zip(("io-a", "io-b", "relay-a", "relay-b"), free_ports(4), strict=True))
        # io-a -> the relay's a side -> io-b, and io-b -> its b side -> io-a.
        wiring = {"io-a": ["--port", ports["io-a"], "--peer-port", ports["relay-a"]],
                  "io-b": ["--port", ports["io-b"], "--peer-port", ports["relay-b"]],
                  "relay": ["--port", ports["relay-a"], "--peer-port", ports["io-a"],
                            "--port-b", ports["relay-b"], "--peer-port-b", ports["io-b"]]}
        # The references tick beside the run from 1 s after its epoch (time for their own
        # interpreters to start) to 1 s before its end.
        refs = {kind: subprocess.Popen([sys.executable, str(ROOT / "scripts" / "tickers.py"), kind.split("-")[0],
                                        "--epoch-ns", str(epoch + REFERENCE_LAG_NS),
                                        "--duration", str(duration - 2 * REFERENCE_LAG_NS / 1e9),
                                        "--period-ns", str(period_ns),
                                        "--json", str(Path(tmp) / f"{kind}.json"),
                                        *map(str, wiring.get(kind, ()))])
                for kind in references}
        launcher.wait()
        for proc in refs.values():
            proc.wait()
        if launcher.returncode != 0:
            raise SystemExit(f"telemu run failed: {launcher.stderr.read()}")
        ref = {k: json.loads((Path(tmp) / f"{k}.json").read_text()) for k in references}
        return json.loads((run / "summary.json").read_text()), ref


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--preset", default="paper-asp-noload")
    p.add_argument("--repeat", type=int, default=1, help="runs per loop; the targets are judged on medians")
    p.add_argument("--loops", default="auto",
                   help="run.loop values to measure, comma-separated: auto (compiled where it can), python")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    runs: dict[str, list[dict]] = {}
    for mode in args.loops.split(","):
        for i in range(args.repeat):
            summary, ref = measure(args.preset, args.duration, (f"run.loop='{mode}'",))
            print(f"--- run.loop = {mode!r}, run {i + 1} of {args.repeat}")
            runs.setdefault(mode, []).append(report_one(args, summary, ref))
    print(f"\nmedians over {args.repeat} run(s) of {args.duration:g} s each")
    medians = {}
    for mode, reports in runs.items():
        medians[mode] = m = {key: statistics.median(r[key] for r in reports) for key in reports[0]}
        print(f"  run.loop = {mode!r}: CPU master {100 * m['master_cpu']:.1f}%, slave {100 * m['slave_cpu']:.1f}%, "
              f"netem {100 * m['netem_cpu']:.1f}% (the I/O floor {100 * m['io_floor_cpu']:.1f}%, "
              f"netem's {100 * m['relay_floor_cpu']:.1f}%); "
              f"lateness p50/p99 vs the floor: master {m['master_p50_ratio']:.2f}x/{m['master_p99_ratio']:.2f}x, "
              f"slave {m['slave_p50_ratio']:.2f}x/{m['slave_p99_ratio']:.2f}x, "
              f"netem {m['netem_p50_ratio']:.2f}x/{m['netem_p99_ratio']:.2f}x")
        for name, target in CPU_TARGETS.items():
            cpu = m[f"{name}_cpu"]
            print(f"    {name:7s} CPU {100 * cpu:5.1f}%   target <= {100 * target:.0f}%   "
                  f"{'met' if cpu <= target else 'NOT MET'}")
    if args.json:
        args.json.write_text(json.dumps({"duration_s": args.duration, "preset": args.preset, "runs": runs,
                                         "medians": medians}, indent=2))
    return 0


def report_one(args: argparse.Namespace, summary: dict, ref: dict) -> dict:
    """Print one run's table beside its references; its headline figures."""
    floor, naive = ref["floor"], ref["naive"]
    report = {"project": {}, "ratios": {}}
    print(f"telemu run {args.preset}, {args.duration:g} s at 1 kHz, headless; references in the same run\n")
    print(f"{'tick lateness (µs)':28s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>8s} {'overruns':>8s} {'CPU':>6s}")

    def line(label: str, f: dict, overruns, cpu) -> None:
        over = f"{overruns}" if overruns is not None else "—"
        print(f"{label:28s} {f['p50']:8.1f} {f['p99']:8.1f} {f['p999']:8.1f} {f['max']:8.1f} "
              f"{over:>8s} {100 * cpu:5.1f}%")

    for name in ("master", "slave"):
        f = summary["lateness_us"][name]
        cpu = summary["cpu_fraction"][name]
        line(f"telemu {name}", f, summary["overruns"][name], cpu)
        report["project"][name] = {**f, "overruns": summary["overruns"][name], "cpu_fraction": cpu}
        report["ratios"][name] = {
            "p50_vs_floor": f["p50"] / floor["p50"], "p99_vs_floor": f["p99"] / floor["p99"],
            "naive_p50_vs_ours": naive["p50"] / f["p50"]}
    for kind, label in (("floor", "floor: time.sleep"), ("naive", "naive: asyncio call_at"),
                        ("uvloop", "uvloop call_at"), ("io-a", "I/O floor: wait+recv+send"),
                        ("io-b", "I/O floor, its peer"), ("relay", "netem's I/O floor: relay")):
        line(label, ref[kind], None, ref[kind]["cpu_fraction"])
    io_cpu = (ref["io-a"]["cpu_fraction"] + ref["io-b"]["cpu_fraction"]) / 2

    nf = summary["netem_release_lateness_us"]
    cpu = summary["cpu_fraction"]["netem"]
    print(f"\n{'netem release lateness (µs)':28s} {nf['p50']:8.1f} {nf['p99']:8.1f} {nf['p999']:8.1f} "
          f"{nf['max']:8.1f}   early {summary['netem_early_releases']}  CPU {100 * cpu:.1f}%")
    report["project"]["netem"] = {**nf, "early": summary["netem_early_releases"], "cpu_fraction": cpu}
    report["ratios"]["netem"] = {"p50_vs_floor": nf["p50"] / floor["p50"],
                                 "p99_vs_floor": nf["p99"] / floor["p99"]}

    print("\nratios (target: within 1.3x of the floor at p50 and p99; naive/ours >= 5 at p50)")
    for name, r in report["ratios"].items():
        extra = f"   naive/ours p50 {r['naive_p50_vs_ours']:5.1f}x" if "naive_p50_vs_ours" in r else ""
        print(f"  {name:7s} p50 {r['p50_vs_floor']:5.2f}x floor   p99 {r['p99_vs_floor']:5.2f}x floor{extra}")
    print("\ntargets")
    for name, target in CPU_TARGETS.items():
        cpu = summary["cpu_fraction"][name]
        floor_cpu = io_cpu if name != "netem" else ref["relay"]["cpu_fraction"]
        whose = "the" if name != "netem" else "its"
        beside = f"   ({whose} I/O floor alone {100 * floor_cpu:.1f}%, {cpu / floor_cpu:.2f}x)"
        print(f"  {name:7s} CPU {100 * cpu:5.1f}%   target <= {100 * target:.0f}%   "
              f"{'met' if cpu <= target else 'NOT MET'}{beside}")
    for name, r in report["ratios"].items():
        ok = r["p50_vs_floor"] <= 1.3 and r["p99_vs_floor"] <= 1.3 and r.get("naive_p50_vs_ours", 5) >= 5
        print(f"  {name:7s} lateness within 1.3x of the floor{' and 5x under naive' if name != 'netem' else ''}"
              f"   {'met' if ok else 'NOT MET'}")
    early = summary["netem_early_releases"]
    print(f"  netem   early releases {early}   target 0   {'met' if early == 0 else 'NOT MET'}")
    d = summary["directions"]
    print(f"\nunderruns m→s {d['master_to_slave']['underruns']}, s→m {d['slave_to_master']['underruns']}; "
          f"transparency max {summary['transparency_max_rad']:.2e} rad\n")
    out = {"io_floor_cpu": io_cpu, "relay_floor_cpu": ref["relay"]["cpu_fraction"], "early": early}
    for name in ("master", "slave", "netem"):
        out[f"{name}_cpu"] = report["project"][name]["cpu_fraction"]
        out[f"{name}_p50_ratio"] = report["ratios"][name]["p50_vs_floor"]
        out[f"{name}_p99_ratio"] = report["ratios"][name]["p99_vs_floor"]
    return out


if __name__ == "__main__":
    sys.exit(main())
