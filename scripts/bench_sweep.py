"""Speed of a sweep on the batch engine (telemu/batch.py) against its target, in one run
(docs/performance.md: sweeps).

Runs 1000 scenarios of 20 s: 4 configurations x 50 seeds x 5 loss rates, through the batch engine
on every core, then a quarter of them on one core, and a few on the cores engine alone, which
is what a sweep cost before the compiled kernel. Prints the wall time (target: under 2 minutes),
runs per second against cores used, and checks a random sample of the scenarios against
single runs on the cores engine: summaries equal, arm angles within 1e-12 rad.

    python scripts/bench_sweep.py [--runs-per-config 250] [--duration 20] [--sample 20] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from telemu import batch
from telemu.config import load_config
from telemu.virtual_driver import simulate

CONFIGURATIONS = ("paper-asp-noload", "paper-asp-gravity", "paper-smo-gravity", "baseline-sp")
LOSSES = (0.0, 0.1, 0.3, 0.5, 0.9)
TARGET_S = 120.0


def scenarios(per_config: int, duration: float) -> list[tuple[str, list[str]]]:
    out = []
    for name in CONFIGURATIONS:
        for i in range(per_config):
            p = LOSSES[i % len(LOSSES)]
            out.append((name, [f"run.duration_s={duration}", f"run.seed={i // len(LOSSES)}",
                               f"netem.master_to_slave.loss.p={p}", f"netem.slave_to_master.loss.p={p}"]))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs-per-config", type=int, default=250)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--sample", type=int, default=20, help="scenarios checked against single runs")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    cores = os.cpu_count() or 1
    grid = scenarios(args.runs_per_config, args.duration)

    start = time.perf_counter()
    configs = [load_config(name, overrides) for name, overrides in grid]
    building = time.perf_counter() - start
    everything = batch.run_batch(configs, workers=cores)
    total = building + everything.elapsed_s
    quarter = configs[::4]
    one = batch.run_batch(quarter, workers=1)
    few = configs[::len(configs) // 8][:8]
    start = time.perf_counter()
    for config in few:
        simulate(config).summary()
    cores_rate = len(few) / (time.perf_counter() - start)

    rng = random.Random(1)
    checked = rng.sample(range(len(configs)), min(args.sample, len(configs)))
    sampled = batch.run_batch([configs[i] for i in checked], workers=cores, trajectories=True)
    equal, gap = 0, 0.0
    for result, i in zip(sampled.results, checked, strict=True):
        run = simulate(configs[i])
        theta = np.array([row.theta_act for row in run.slave_rows])
        gap = max(gap, float(np.max(np.abs(result.theta_act - theta))))
        equal += json.dumps(result.summary, sort_keys=True) == json.dumps(run.summary(), sort_keys=True)

    n = len(configs)
    print(f"sweep: {n} scenarios of {args.duration:g} s ({len(CONFIGURATIONS)} configurations x "
          f"{args.runs_per_config // len(LOSSES)} seeds x {len(LOSSES)} loss rates), measured in this run\n")
    print(f"  {'':34s} {'runs/s':>8s} {'cores':>6s} {'wall s':>8s}")
    print(f"  {'batch engine, every core':34s} {everything.runs_per_s:8.1f} {everything.workers:6d} "
          f"{everything.elapsed_s:8.1f}   (+ {building:.1f} s building the configs)")
    print(f"  {'batch engine, one core':34s} {one.runs_per_s:8.1f} {1:6d} {one.elapsed_s:8.1f}   "
          f"({len(quarter)} of them)")
    print(f"  {'cores engine, one core':34s} {cores_rate:8.2f} {1:6d} {n / cores_rate:8.1f}   "
          f"(extrapolated from {len(few)})")
    if everything.note():
        print(f"  note: {everything.note()}")
    print("\ntargets")
    print(f"  {n} runs of {args.duration:g} s, whole       {total:6.1f} s   target < {TARGET_S:g} s   "
          f"{'met' if total < TARGET_S else 'NOT MET'}")
    print(f"  scaling over {everything.workers} cores          {everything.runs_per_s / one.runs_per_s:6.2f}x")
    print(f"  batch vs the cores engine        {everything.runs_per_s / cores_rate:6.1f}x")
    print(f"  sample equal to single runs      {equal}/{len(checked)} summaries, max |dtheta| {gap:.1e} rad"
          f"   {'met' if equal == len(checked) and gap <= 1e-12 else 'NOT MET'}")
    if args.json:
        args.json.write_text(json.dumps({
            "scenarios": n, "duration_s": args.duration, "cores": cores, "building_s": building,
            "batch_all_cores": {"runs_per_s": everything.runs_per_s, "wall_s": everything.elapsed_s,
                                "workers": everything.workers},
            "batch_one_core": {"runs_per_s": one.runs_per_s, "wall_s": one.elapsed_s, "runs": len(quarter)},
            "cores_engine_runs_per_s": cores_rate, "total_s": total, "sample_equal": equal,
            "sample": len(checked), "sample_max_gap_rad": gap}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
