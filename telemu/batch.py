"""Many virtual-time runs at once, for sweeps: each on the compiled kernel where it can, in a pool
of worker processes, one per core (docs/performance.md: sweeps).

Scenarios share nothing but their code, so each runs whole in one worker,
exactly as `telemu sim` would run it alone: the compiled kernel's results
are the cores' byte for byte (tests/test_compiled.py), and a scenario the
kernel cannot run (a plugin controller, or no numba) runs on the cores
engine, which `BatchResult.fallbacks` says, with why. Nothing is written to
disk: each scenario comes back as its summary (the summary.json of a run
directory), and, when asked, its arm's angle at every tick.

The workers are forked after the kernel is loaded, so none of them pays
numba's start-up again; where fork is not available they are spawned.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from telemu import compiled_driver
from telemu.common.directions import DIRECTIONS
from telemu.config import Config
from telemu.metrics import control_delays
from telemu.verdict import trace_digest, verdict
from telemu.virtual_driver import simulate

ENGINES = ("auto", "cores")


@dataclass(frozen=True)
class ScenarioResult:
    index: int
    """The scenario's position in the batch."""
    engine: str
    """"compiled" or "cores"."""
    summary: dict[str, Any]
    theta_act: np.ndarray | None = None
    """The actual arm's angle at each tick (rad), when the batch was asked for trajectories."""
    why_cores: str = ""
    """Why the cores engine ran it, when the compiled kernel was wanted."""
    unstable: str = ""
    """Why the run is unstable (telemu/verdict.py), or "" if it is stable."""
    trace_sha256: str = ""
    """The network trace it met (telemu/verdict.py): equal for equal networks and seeds."""


@dataclass
class BatchResult:
    results: list[ScenarioResult]
    workers: int
    elapsed_s: float
    fallbacks: Counter[str] = field(default_factory=Counter)
    """Scenarios run on the cores engine though the compiled kernel was wanted, by reason."""

    @property
    def runs_per_s(self) -> float:
        return len(self.results) / self.elapsed_s if self.elapsed_s > 0 else 0.0

    def note(self) -> str:
        """One line on what did not run on the compiled kernel, or ""."""
        if not self.fallbacks:
            return ""
        parts = [f"{n} because {why}" for why, n in self.fallbacks.most_common()]
        return f"{sum(self.fallbacks.values())} scenario(s) ran on the cores engine: " + "; ".join(parts)


def run_one(config: Config, engine: str = "auto", trajectories: bool = False,
            index: int = 0) -> ScenarioResult:
    """One scenario in this process, as telemu sim would run it."""
    why = compiled_driver.supports(config) if engine == "auto" else ""
    if engine == "auto" and why is None:
        run: Any = compiled_driver.simulate(config)
        name = "compiled"
        theta = run.columns("slave")["theta_act"]
        r = run.columns("master")["r"]
        u = run.columns("master")["u"]
        fates = {d: run.arrays[f"fates:{d}"] for d in DIRECTIONS}
    else:
        run = simulate(config)
        name = "cores"
        theta = np.array([row.theta_act for row in run.slave_rows])
        r = np.array([row.r for row in run.master_rows])
        u = np.array([row.u for row in run.master_rows])
        code = {outcome: i for i, outcome in enumerate(compiled_driver.OUTCOMES)}
        fates = {d: [(f.index, f.seq, f.arrival_ns, f.scheduled_ns, f.released_ns, code[f.outcome])
                     for f in run.fates[d]] for d in DIRECTIONS}
    # With wave variables the master sends waves, not a current: the saturation rule does not apply.
    command = None if config.master.configuration == "wave" else u
    summary = run.summary()
    delays = control_delays(config, summary.get("adaptive"), len(theta))
    return ScenarioResult(index, name, summary, theta if trajectories else None, why or "",
                          verdict(theta, r, config.control_ticks, command, config.plant.i_max_A, delays),
                          trace_digest(fates))


_JOB: tuple[Sequence[Config], str, bool] | None = None
"""The batch a forked worker inherits: configs, engine, trajectories."""


def _run_inherited(index: int) -> ScenarioResult:
    configs, engine, trajectories = _JOB  # type: ignore[misc]
    return run_one(configs[index], engine, trajectories, index)


def _run_sent(job: tuple[int, Config, str, bool]) -> ScenarioResult:
    index, config, engine, trajectories = job
    return run_one(config, engine, trajectories, index)


def run_batch(configs: Sequence[Config], workers: int | None = None, engine: str = "auto",
              trajectories: bool = False,
              on_result: Callable[[ScenarioResult], None] | None = None) -> BatchResult:
    """Run every config in virtual time; results in the configs' order.

    `workers` defaults to one per core; 1 runs them all in this process.
    `on_result` hears each result as it comes (for a progress line)."""
    global _JOB
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, not {engine!r}")
    workers = max(1, min(workers or os.cpu_count() or 1, len(configs) or 1))
    start = time.perf_counter()
    if engine == "auto":
        compiled_driver.warm_up()  # before forking: no worker pays numba's start again
    results: list[ScenarioResult | None] = [None] * len(configs)

    def take(result: ScenarioResult) -> None:
        results[result.index] = result
        if on_result is not None:
            on_result(result)

    if workers == 1:
        for i, config in enumerate(configs):
            take(run_one(config, engine, trajectories, i))
    else:
        chunk = max(1, len(configs) // (workers * 8))
        if "fork" in multiprocessing.get_all_start_methods():
            _JOB = (configs, engine, trajectories)
            try:
                with multiprocessing.get_context("fork").Pool(workers) as pool:
                    for result in pool.imap_unordered(_run_inherited, range(len(configs)), chunk):
                        take(result)
            finally:
                _JOB = None
        else:
            jobs = [(i, c, engine, trajectories) for i, c in enumerate(configs)]
            with multiprocessing.get_context("spawn").Pool(workers) as pool:
                for result in pool.imap_unordered(_run_sent, jobs, chunk):
                    take(result)
    done = [r for r in results if r is not None]
    fallbacks = Counter(r.why_cores for r in done if r.why_cores)
    return BatchResult(done, workers, time.perf_counter() - start, fallbacks)
