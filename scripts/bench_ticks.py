"""The cores' tick from Python, as the Python loop and the cores engine call it: µs a tick of the
master and of the slave, with no datagram in or out (docs/performance-log.md).

Each core runs 200 ticks to load what it calls, then --ticks ticks timed; --repeat such blocks,
each with a fresh core. Prints each side's median and range over the blocks. To compare two
versions of the code, run it from each checkout in the same session (PYTHONPATH=the other one).

    python scripts/bench_ticks.py [--preset paper-asp-noload] [--ticks 20000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import statistics
import time

from telemu.config import load_config
from telemu.master.core import MasterCore
from telemu.slave.core import SlaveCore

WARM_UP_TICKS = 200


def us_a_tick(core, T_ns: int, ticks: int) -> float:
    for k in range(WARM_UP_TICKS):
        core.tick(k, k * T_ns)
    start = time.perf_counter()
    for k in range(WARM_UP_TICKS, WARM_UP_TICKS + ticks):
        core.tick(k, k * T_ns)
    return (time.perf_counter() - start) / ticks * 1e6


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="paper-asp-noload")
    p.add_argument("--ticks", type=int, default=20_000)
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args()
    config = load_config(args.preset)
    T_ns = config.timing.T_ns
    print(f"{args.preset}: µs a tick, {args.ticks} ticks, {args.repeat} blocks")
    for name, make in (("master", lambda: MasterCore(config.master_setup, 1)),
                       ("slave", lambda: SlaveCore(config.slave_setup, 2))):
        times = sorted(us_a_tick(make(), T_ns, args.ticks) for _ in range(args.repeat))
        print(f"  {name:6} median {statistics.median(times):6.2f}  [{times[0]:.2f}-{times[-1]:.2f}]")


if __name__ == "__main__":
    main()
