"""Does the default run hold beside a busy process? Each loop, with and without one, and each OS setting.

For every case a headless `telemu run` of the default preset runs, with the
reference tickers of scripts/bench_realtime.py beside it in the same run (the
time.sleep floor and the bare I/O pair); "busy" cases also run one CPU-bound
process at normal priority (`while True: pass`) for the whole run. One row a
case: master and slave tick lateness p50/p99/max and overruns, underruns both
ways, SAFE_HOLD and DEGRADED ticks, netem's early releases, CPU, and the floors.
The target (docs/performance.md): busy, 0 SAFE_HOLD, 0 DEGRADED, p99 <= 2 ms.

    python scripts/bench_load.py [--duration 30] [--loops auto,python]
                                 [--settings realtime_priority=0,realtime_priority=10]
                                 [--idle] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_realtime import measure

SETTINGS = ("realtime_priority=0", "realtime_priority=10")
"""`run.*` settings measured, one at a time (common/realtime_os.py): SCHED_FIFO off, and at the
default priority; "none" runs the config's own."""


def busy_process() -> subprocess.Popen:
    """One CPU-bound process at normal priority: a neighbour that never sleeps."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def case(duration: float, loop: str, setting: str, busy: bool) -> dict:
    overrides = [f"run.loop='{loop}'"] + ([] if setting == "none" else [f"run.{setting}"])
    hog = busy_process() if busy else None
    try:
        if hog is not None:
            time.sleep(0.5)  # not a wait for readiness: let the neighbour reach full speed first
        summary, ref = measure("paper-asp-noload", duration, tuple(overrides), ("floor", "io-a", "io-b"))
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    d = summary["directions"]
    return {
        "loop": loop, "setting": setting, "busy": busy,
        "lateness_us": {n: summary["lateness_us"][n] for n in ("master", "slave")},
        "overruns": summary["overruns"],
        "underruns": [d["master_to_slave"]["underruns"], d["slave_to_master"]["underruns"]],
        "safe_hold": summary["slave_safe_hold_ticks"], "degraded": summary["master_degraded_ticks"],
        "early": summary["netem_early_releases"], "cpu": summary["cpu_fraction"],
        "loops": summary.get("loops", {}), "exit_ok": all(c == 0 for c in summary["exit_codes"].values()),
        "floor_us": {k: ref["floor"][k] for k in ("p50", "p99", "max")},
        "io_floor_cpu": (ref["io-a"]["cpu_fraction"] + ref["io-b"]["cpu_fraction"]) / 2,
    }


HEADER = ("| loop | setting | busy | master p50/p99/max µs | slave p50/p99/max µs | overruns m/s | underruns m→s/s→m "
          "| SAFE_HOLD | DEGRADED | early | CPU m/s/n % | floor p50/p99/max µs | I/O floor CPU % | held |")


def row(r: dict) -> str:
    lm, ls, f = r["lateness_us"]["master"], r["lateness_us"]["slave"], r["floor_us"]
    held = (r["safe_hold"] == 0 and r["degraded"] == 0 and r["early"] == 0 and r["exit_ok"]
            and max(lm["p99"], ls["p99"]) <= 2000)
    cpu = r["cpu"]
    return (f"| {r['loop']} | {r['setting']} | {'yes' if r['busy'] else 'no'} "
            f"| {lm['p50']:.0f}/{lm['p99']:.0f}/{lm['max']:.0f} | {ls['p50']:.0f}/{ls['p99']:.0f}/{ls['max']:.0f} "
            f"| {r['overruns']['master']}/{r['overruns']['slave']} | {r['underruns'][0]}/{r['underruns'][1]} "
            f"| {r['safe_hold']} | {r['degraded']} | {r['early']} "
            f"| {100 * cpu['master']:.1f}/{100 * cpu['slave']:.1f}/{100 * cpu['netem']:.1f} "
            f"| {f['p50']:.0f}/{f['p99']:.0f}/{f['max']:.0f} | {100 * r['io_floor_cpu']:.1f} "
            f"| {'yes' if held else 'NO'} |")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--loops", default="auto,python", help="run.loop values, comma-separated")
    p.add_argument("--settings", default=",".join(SETTINGS),
                   help="run.* settings, one per case, comma-separated; none: the defaults")
    p.add_argument("--idle", action="store_true", help="also each case without the busy process")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    results = []
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    for loop in args.loops.split(","):
        for setting in args.settings.split(","):
            for busy in ((False, True) if args.idle else (True,)):
                r = case(args.duration, loop, setting, busy)
                results.append(r)
                print(row(r), flush=True)
    if args.json:
        args.json.write_text(json.dumps({"duration_s": args.duration, "cases": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
