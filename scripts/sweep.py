"""Sweep config values in virtual time and tabulate the metrics, one process per core.

    python scripts/sweep.py paper-asp-gravity --vary slave.mtc.k=100,200,500,1000 \\
        --vary netem.master_to_slave.loss.p=0,0.5,0.9 [--duration 20] [--json FILE]

Every combination of the --vary values runs once (seeded by run.seed, so a
rerun prints the same table). Values are parsed as TOML, like --set.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from telemu.config import load_config  # noqa: E402
from common.schema import ConfigError  # noqa: E402
from telemu.virtual_driver import simulate  # noqa: E402

COLUMNS = ("transparency_rms_rad", "transparency_max_rad", "tracking_rms_rad", "mtc_max_rad")


def run_one(preset: str, overrides: list[str]) -> dict:
    s = simulate(load_config(preset, overrides)).summary()
    d = s["directions"]
    return {**{c: s[c] for c in COLUMNS},
            "underruns": d["master_to_slave"]["underruns"] + d["slave_to_master"]["underruns"]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("preset")
    p.add_argument("--vary", action="append", required=True, metavar="KEY=V1,V2,...")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    axes = []
    for item in args.vary:
        key, _, values = item.partition("=")
        if not values:
            p.error(f"--vary needs KEY=V1,V2,...: {item!r}")
        axes.append([f"{key}={v}" for v in values.split(",")])
    base = list(args.overrides) + ([f"run.duration_s={args.duration}"] if args.duration else [])
    grid = [list(combo) for combo in itertools.product(*axes)]
    try:
        for combo in grid:  # every combination is validated before any runs
            load_config(args.preset, base + combo)
    except ConfigError as e:
        print(f"sweep: {e}", file=sys.stderr)
        return 2
    with ProcessPoolExecutor(max_workers=os.cpu_count()) as pool:
        results = list(pool.map(run_one, [args.preset] * len(grid), [base + c for c in grid]))
    keys = [a[0].partition("=")[0] for a in axes]
    print("| " + " | ".join(keys + list(COLUMNS) + ["underruns"]) + " |")
    print("|" + "---|" * (len(keys) + len(COLUMNS) + 1))
    for combo, r in zip(grid, results):
        values = [c.partition("=")[2] for c in combo]
        print("| " + " | ".join(values + [f"{r[c]:.3g}" for c in COLUMNS] + [str(r["underruns"])]) + " |")
    if args.json:
        args.json.write_text(json.dumps([{"overrides": c, **r} for c, r in zip(grid, results)], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
