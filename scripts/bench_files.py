"""Run files in CSV and in Parquet (docs/recording.md): bytes per hour, and how long reading them
back takes, for docs/performance.md. Both formats are measured in the same run.

1. Bytes per hour of real time: a headless `telemu run` of --realtime seconds
   in each format; the per-tick and per-packet files' sizes, scaled to an hour.
2. Reading back: a virtual run of --virtual seconds in each format (the same
   run: the files hold the same values), then `telemu report` and
   `telemu sim --replay` on it, each as its own process: wall time and peak
   memory (max RSS), with the time scaled to an hour of run.

    python scripts/bench_files.py [--realtime 30] [--virtual 600] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FORMATS = ("csv", "parquet")
RUN_FILES = ("master", "slave", "netem", "master_arrivals", "slave_arrivals")


def telemu(*args: str) -> tuple[float, float]:
    """Run `telemu ARGS` as a child; its wall time (s) and peak RSS (MiB)."""
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "telemu.cli", *args], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"telemu {' '.join(args)} failed: {proc.stderr.read().decode()}")
    proc.stderr.close()
    return wall, usage.ru_maxrss / 1024


def file_bytes(run: Path, file_format: str) -> int:
    return sum((run / f"{stem}.{file_format}").stat().st_size for stem in RUN_FILES)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--realtime", type=float, default=30.0, metavar="S")
    p.add_argument("--virtual", type=float, default=600.0, metavar="S")
    p.add_argument("--preset", default="paper-asp-noload")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    report: dict = {"realtime_s": args.realtime, "virtual_s": args.virtual, "formats": {}}
    with tempfile.TemporaryDirectory(dir=ROOT) as tmp:
        for fmt in FORMATS:
            run = Path(tmp) / f"rt-{fmt}"
            telemu("run", args.preset, "--headless", "--duration", str(args.realtime), "--file-format", fmt,
                   "--out", str(run))
            per_hour = file_bytes(run, fmt) * 3600 / args.realtime
            sim = Path(tmp) / f"sim-{fmt}"
            sim_s, _ = telemu("sim", args.preset, "--duration", str(args.virtual), "--file-format", fmt,
                              "--out", str(sim))
            report_s, report_mib = telemu("report", str(sim))
            replay_s, replay_mib = telemu("sim", "--replay", str(sim), "--out", str(Path(tmp) / f"re-{fmt}"))
            report["formats"][fmt] = {
                "bytes_per_hour": per_hour, "sim_s": sim_s, "virtual_bytes": file_bytes(sim, fmt),
                "report_s": report_s, "report_max_rss_mib": report_mib,
                "replay_s": replay_s, "replay_max_rss_mib": replay_mib}
    scale = 3600 / args.virtual
    print(f"run files of {args.preset}: CSV and Parquet (zstd), measured in this run\n")
    print(f"{'':8s} {'GB per hour':>12s} | {'report s':>9s} {'per hour':>9s} {'MiB':>6s} | "
          f"{'replay s':>9s} {'per hour':>9s} {'MiB':>6s}   (of a {args.virtual:g} s run)")
    for fmt, r in report["formats"].items():
        print(f"{fmt:8s} {r['bytes_per_hour'] / 1e9:12.2f} | {r['report_s']:9.2f} {r['report_s'] * scale:9.1f} "
              f"{r['report_max_rss_mib']:6.0f} | {r['replay_s']:9.2f} {r['replay_s'] * scale:9.1f} "
              f"{r['replay_max_rss_mib']:6.0f}")
    c, q = report["formats"]["csv"], report["formats"]["parquet"]
    print(f"\nParquet against CSV: {c['bytes_per_hour'] / q['bytes_per_hour']:.1f}x fewer bytes, report "
          f"{c['report_s'] / q['report_s']:.1f}x faster, replay {c['replay_s'] / q['replay_s']:.1f}x faster "
          "(the times include each command's start-up)")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
