"""The compiled engine's CSV writer against the cores' (docs/design.md, "One implementation"),
measured in the same run on the same records.

One compiled virtual run of --duration seconds; its files written by
telemu/rundir.py's `write_columns_into` (telemu/compiled_csv.py's formatter)
and by the cores' writer (common/recording.py's CsvLog, Python's repr), each
--repeat times into a fresh directory. Checks that both write the same
bytes, then prints the kernel's time and each writer's median and range.

    python scripts/bench_csv.py [--preset paper-asp-noload] [--duration 60] [--repeat 5]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from telemu.common import recording as rec
from telemu.compiled_driver import simulate
from telemu.config import load_config
from telemu.rundir import COMPILED_FILES, write_columns_into


def write_as_the_cores(run_dir: Path, run) -> None:
    columns = run.record_columns()
    for stem, record, parts in COMPILED_FILES:
        log = rec.open_log(run_dir, stem, record, "csv")
        for part in parts:
            log.write_columns(columns[part])
        log.close()


def timed(write, run) -> float:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        write(Path(out), run)
        return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="paper-asp-noload")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args()
    config = load_config(args.preset, [f"run.duration_s={args.duration}"])
    simulate(config)  # loads the kernel from numba's cache (or compiles it)
    start = time.perf_counter()
    run = simulate(config)
    kernel_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
        write_columns_into(Path(a), run)
        write_as_the_cores(Path(b), run)
        for stem, _, _ in COMPILED_FILES:
            if (Path(a) / f"{stem}.csv").read_bytes() != (Path(b) / f"{stem}.csv").read_bytes():
                raise SystemExit(f"{stem}.csv differs between the two writers")
    print(f"{args.preset}, {args.duration:g} s: both writers write the same bytes; the kernel ran in {kernel_s:.3f} s")
    for name, write in (("compiled writer", write_columns_into), ("cores' writer", write_as_the_cores)):
        times = sorted(timed(write, run) for _ in range(args.repeat))
        print(f"  {name:16} median {statistics.median(times):.3f} s  [{times[0]:.3f}-{times[-1]:.3f}]")


if __name__ == "__main__":
    main()
