"""Cost of a tick of the slave's arm pressing on its wall, MuJoCo's against telemu's RK4, measured
in the same run (docs/performance.md, docs/contact.md). Target: MuJoCo <= 50 us a tick, so that a
slave with that arm holds 1 kHz on its Python loop.

Each arm is stepped as the slave steps it, a tick at a time from Python (contact(), then step(u)),
over a creep into the wall at 0.8 rad and a press; per-tick times are taken in blocks of 100
ticks (a clock read per tick would be much of what is measured). Prints medians and p99 of the
per-tick time over the blocks, for each integrator asked for.

    python scripts/bench_contact.py [--ticks 20000] [--integrators RK4,Euler] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from telemu.common.contact import Wall, wall_numbers
from telemu.common.loads import NoLoad
from telemu.common.plant import Arm, ArmParams

BLOCK = 100
TABLE1 = ArmParams(Kt=2.0, J=0.012, B=0.207)
T = 1e-3


def current(k: int) -> float:
    """Creep into the wall at 0.1 A, then press up to 3.1 A over a second, then hold."""
    t = k * T
    return 0.1 + (0.0 if t < 1.0 else min(3.0, 3.0 * (t - 1.0)))


def per_tick_us(arm, ticks: int) -> list[float]:
    out = []
    for start in range(0, ticks, BLOCK):
        t0 = time.perf_counter_ns()
        for k in range(start, start + BLOCK):
            arm.contact()
            arm.step(current(k), k * T)
        out.append((time.perf_counter_ns() - t0) / BLOCK / 1e3)
    return out


def figures(samples: list[float]) -> dict[str, float]:
    ordered = sorted(samples)
    return {"median_us": statistics.median(ordered), "p99_us": ordered[int(0.99 * (len(ordered) - 1))]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ticks", type=int, default=20000)
    p.add_argument("--integrators", default="RK4,Euler")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    from telemu.slave.mujoco_arm import MujocoArm

    wall = wall_numbers(Wall())
    results = {}
    arms = {"telemu RK4 (reference)": lambda: Arm(TABLE1, NoLoad(), T, 4, theta=0.7, wall=wall)}
    for name in args.integrators.split(","):
        arms[f"MuJoCo {name}"] = lambda name=name: MujocoArm(TABLE1, NoLoad(), T, 4, theta=0.7, wall=wall,
                                                            integrator=name)
    for label, make in arms.items():
        per_tick_us(make(), 1000)  # warm up: numba's cache, MuJoCo's first calls
        results[label] = figures(per_tick_us(make(), args.ticks))
        print(f"{label:26s} median {results[label]['median_us']:6.1f} us/tick   "
              f"p99 {results[label]['p99_us']:6.1f} us/tick", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
