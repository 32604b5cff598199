"""Run the paper presets, the baselines and the tuned variants in virtual time and print
their metrics as a markdown table (the source of docs/results.md).

    python scripts/paper_results.py [--duration S] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from telemu.config import load_config  # noqa: E402
from telemu.virtual_driver import simulate  # noqa: E402

CASES = [
    ("P1 asp, no load", "paper-asp-noload", []),
    ("P1 smo, no load", "paper-smo-noload", []),
    ("P1 sp, no load", "baseline-sp", []),
    ("P4 pid, no load", "baseline-pid", []),
    ("P2 asp, gravity, J x1.3, B x0.7", "paper-asp-gravity", []),
    ("P2 smo, gravity, J x1.3, B x0.7", "paper-smo-gravity", []),
    ("P2 sp, gravity, J x1.3, B x0.7", "paper-asp-gravity", ["master.configuration='sp'"]),
    ("P2 pid, gravity, J x1.3, B x0.7", "paper-asp-gravity", ["master.configuration='pid'"]),
    ("P2 asp, gravity, MTC k=1000, eq. 11 M (tuned)", "tuned-asp-gravity", []),
    ("P2 smo, gravity, MTC k=1000, c=5 (tuned)", "tuned-smo-gravity", []),
    ("P2 asp, gravity, MTC off", "paper-asp-gravity", ["slave.mtc.law='off'"]),
    ("P2 asp, gravity, literal eq. 57", "paper-asp-gravity", ["slave.mtc.law='paper-eq57'"]),
    ("ablation asp, gravity, actual-state feedback", "paper-asp-gravity", ["slave.feedback='actual'"]),
    ("ablation smo, gravity, actual-state feedback", "paper-smo-gravity", ["slave.feedback='actual'"]),
    ("ablation asp, gravity, actual fb, eq. 11 M gains", "paper-asp-gravity",
     ["slave.feedback='actual'", "master.asp.kpm=0.058", "master.asp.kdm=0.0033"]),
    ("P3 smo 0.5 rad off, paper c=1e-4", "paper-smo-noload", ["master.smo.initial_offset_rad=0.5"]),
    ("P3 smo 0.5 rad off, tuned c=5", "tuned-smo-noload", ["master.smo.initial_offset_rad=0.5"]),
    ("loss 90% m→s, asp paper M gains, 60 s", "paper-asp-noload",
     ["netem.master_to_slave.loss.p=0.9", "run.duration_s=60.0"]),
    ("loss 90% m→s, asp eq. 11 M gains, 60 s", "tuned-asp-noload",
     ["netem.master_to_slave.loss.p=0.9", "run.duration_s=60.0"]),
    ("loss 20% both ways, asp, gravity", "paper-asp-gravity",
     ["netem.master_to_slave.loss.p=0.2", "netem.slave_to_master.loss.p=0.2"]),
    ("loss 90% both ways, asp, gravity", "paper-asp-gravity",
     ["netem.master_to_slave.loss.p=0.9", "netem.slave_to_master.loss.p=0.9"]),
]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    rows = []
    print(f"duration {args.duration:g} s per case, settle 1 s, seed 1\n")
    print("| case | transparency RMS / max (rad) | tracking RMS (rad) | MTC RMS / max (rad) "
          "| underruns m→s / s→m | rescued m→s |")
    print("|---|---|---|---|---|---|")
    for label, name, overrides in CASES:
        config = load_config(name, [f"run.duration_s={args.duration}", *overrides])
        start = time.perf_counter()
        s = simulate(config).summary()
        elapsed = time.perf_counter() - start
        d = s["directions"]
        rows.append({"case": label, "preset": name, "overrides": overrides, "elapsed_s": elapsed, **s})
        print(f"| {label} | {s['transparency_rms_rad']:.3g} / {s['transparency_max_rad']:.3g} "
              f"| {s['tracking_rms_rad']:.3g} | {s['mtc_rms_rad']:.3g} / {s['mtc_max_rad']:.3g} "
              f"| {d['master_to_slave']['underruns']} / {d['slave_to_master']['underruns']} "
              f"| {d['master_to_slave']['rescued']} |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
