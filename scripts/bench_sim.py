"""Speed of `telemu sim` as a multiple of real time, on a 60 s paper preset (docs/performance.md).

Prints, from one invocation, the median over --repeat runs of:
- the engine alone (cores, codec, netem, all in memory);
- the engine plus writing the run directory (what `telemu sim` does);
- the whole `telemu sim` command in a fresh interpreter (imports included).
--profile adds the top functions by own time.

    python scripts/bench_sim.py [--preset paper-asp-noload] [--duration 60] [--repeat 5]
                                [--json FILE] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from telemu.config import load_config  # noqa: E402
from telemu.virtual_driver import simulate  # noqa: E402
from telemu.rundir import simulate_into  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="paper-asp-noload")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    config = load_config(args.preset, [f"run.duration_s={args.duration}"])

    engine, total, command = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            start = time.perf_counter()
            simulate(config)
            engine.append(time.perf_counter() - start)
            (Path(tmp) / f"run{i}").mkdir()
            start = time.perf_counter()
            simulate_into(Path(tmp) / f"run{i}", config)
            total.append(time.perf_counter() - start)
            start = time.perf_counter()
            subprocess.run([sys.executable, "-m", "telemu.cli", "sim", args.preset, "--duration",
                            str(args.duration), "--out", str(Path(tmp) / f"cli{i}")],
                           check=True, capture_output=True)
            command.append(time.perf_counter() - start)

    figures = {}
    print(f"telemu sim {args.preset}, {args.duration:g} s simulated, median of {args.repeat}")
    for name, times in (("engine", engine), ("engine + run directory", total),
                        ("telemu sim command", command)):
        median = statistics.median(times)
        figures[name] = {"median_s": median, "min_s": min(times), "max_s": max(times),
                         "x_real_time": args.duration / median}
        print(f"  {name:24s} {median:6.3f} s  ({args.duration / median:6.1f}x real time; "
              f"min {min(times):.3f} s, max {max(times):.3f} s)")
    target = args.duration / 100
    print(f"  target: >= 100x real time ({target:.2f} s)")

    if args.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        simulate(config)
        profiler.disable()
        out = io.StringIO()
        pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(15)
        print(out.getvalue())
    if args.json:
        args.json.write_text(json.dumps({"preset": args.preset, "duration_s": args.duration,
                                         "repeat": args.repeat, "figures": figures}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
