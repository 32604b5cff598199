"""What the operating system offers a soft real-time process: `run.realtime_priority` (docs/realtime.md).

Each process applies it to itself while it prepares, before it says it is
ready (common/readiness.py): SCHED_FIFO at this priority (1-99; 0 leaves
the normal scheduler). A FIFO process preempts every normal one the moment
its timer fires, so a CPU-bound neighbour cannot delay a tick. It needs
root, CAP_SYS_NICE or an RLIMIT_RTPRIO that allows it; where it is not
permitted the process says so in one line and runs on at normal priority,
never a traceback, never a failed run because of it. The kernel's RT
throttling (sched_rt_runtime_us, 95 % by default) still leaves normal
processes their share even if a FIFO process never slept.

Of what else the OS offers, measured beside a busy process on 2 cores
(scripts/bench_load.py, docs/performance.md), nice -10 helped little, CPU
affinity and mlockall not at all, and the collector already stays out of
the ticks (gc.freeze() at start, then one gen-0 pass in 20 s of the Python
loop); the timer slack is set to 1 ns for every process (common/ticker.py).
So this is the one setting kept.
"""

from __future__ import annotations

import errno
import os


def apply(realtime_priority: int) -> list[str]:
    """Put this process under SCHED_FIFO at `realtime_priority` (0: leave it); one line if that
    was not possible."""
    if not realtime_priority:
        return []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
    except (OSError, AttributeError) as e:  # AttributeError: no sched_setscheduler on this OS
        why = ("not permitted (it needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO that allows it)"
               if isinstance(e, OSError) and e.errno == errno.EPERM else str(e))
        return [f"run.realtime_priority = {realtime_priority}: SCHED_FIFO {why}; running at normal "
                "priority (set run.realtime_priority = 0 to not ask)"]
    return []
