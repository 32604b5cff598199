"""The ablations of docs/results.md: paper fig. 11 (ASP + MTC, gravity load, J x1.3, B x0.7)
with one part taken away at a time, over seeds, in virtual time. Prints the markdown table.

    python scripts/ablations.py [--seeds 5] [--duration 30]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from telemu import batch  # noqa: E402
from telemu import experiment as ex  # noqa: E402
from telemu import experiment_report as report  # noqa: E402

ABLATIONS = [
    ("paper-asp-gravity", "the full scheme (paper fig. 11)"),
    ("ablation-no-regulator", "no delay regulator: the newest sample, whatever its age"),
    ("ablation-no-mtc", "no MTC on the slave"),
    ("ablation-actual-feedback", "the actual arm fed back, not the slave model"),
    ("ablation-delay-beyond-l", "every delay beyond L: U[420, 700] ms against L = 400 ms"),
    ("ablation-long-bursts", "loss bursts of 50 packets on average, beyond the 31 of history"),
]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--duration", type=float, default=30.0)
    args = p.parse_args()
    names = [name for name, _ in ABLATIONS]
    scenarios = ex.plan(names, [], args.seeds, [f"run.duration_s={args.duration}"])
    done = batch.run_batch([s.config for s in scenarios])
    rows = [ex.flatten(r.summary) | {"config": s.configuration, "stable": not r.unstable}
            for s, r in zip(scenarios, done.results)]
    print(f"| preset | what is taken away | transparency RMS (rad) | MTC RMS (rad) | underruns m→s + s→m | unstable |")
    print("|---|---|---:|---:|---:|---:|")
    for name, what in ABLATIONS:
        group = [r for r in rows if r["config"] == name]
        stable = [r for r in group if r["stable"]]
        cells = []
        for metric in ("transparency_rms_rad", "mtc_rms_rad", "underruns"):
            mean, _, half = report.interval([report.metric(r, metric) for r in stable])
            cells.append(f"{mean:.3g} ± {half:.2g}" if metric != "underruns" else f"{mean:.0f} ± {half:.0f}")
        print(f"| `{name}` | {what} | {' | '.join(cells)} | {len(group) - len(stable)}/{len(group)} |")
    print(f"\n{args.seeds} seeds of {args.duration:g} s each; mean ± 95 % interval over the stable runs. "
          f"{done.note() or 'Every run on the compiled kernel.'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
