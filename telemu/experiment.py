"""Sweeps and comparisons in virtual time (docs/experiments.md): a grid of config values ×
seeds, for one configuration (`telemu sweep`) or several on identical network traces
(`telemu compare`), run on local cores or a Dask cluster, resumable, into results.csv.

Every scenario is a config table, resolved and validated before anything
runs: a bad key stops the whole sweep in one line. Scenarios run through
telemu/batch.py, exactly as `telemu sim` would run each alone. Results are
appended to results.csv as they come, so an interrupted sweep resumes where
it stopped, and rewritten in grid order at the end, so the file is the same
whichever executor ran it and in whatever order.

The same cell and seed give every configuration the same network trace:
netem's draws depend on its seeds and on the packets' arrivals, one per
tick each way, and not on what the packets carry. Each row records the
trace's digest (telemu/verdict.py) so that this can be checked.
"""

from __future__ import annotations

import csv
import itertools
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from telemu.common.config_files import apply_overrides, check_sections, load_table, parse_override
from telemu.common.process import StartupError
from telemu.common.recording import BadRunFile, read_json, write_json
from telemu.common.schema import build
from telemu.config import Config

RESULTS_CSV = "results.csv"
MANIFEST_JSON = "sweep.json"
MAX_SCENARIOS = 1_000_000


@dataclass(frozen=True)
class Axis:
    key: str
    values: tuple[str, ...]
    """As typed (TOML values), for the tables and file names."""


@dataclass(frozen=True)
class Scenario:
    index: int
    configuration: str
    cell: tuple[str, ...]
    """One value per axis, as typed."""
    seed: int
    table: dict[str, Any] = field(compare=False, repr=False)
    """The resolved config table: what a Dask worker is sent."""
    config: Config | None = field(default=None, compare=False, repr=False)

    @property
    def key(self) -> tuple[str, ...]:
        return (self.configuration, *self.cell, str(self.seed))


def parse_vary(items: Sequence[str]) -> list[Axis]:
    """`--vary KEY=V1,V2,...` as axes; each value must parse as a --set value would."""
    axes: list[Axis] = []
    for item in items:
        key, _, values = item.partition("=")
        key = key.strip()
        parts = [v.strip() for v in values.split(",")] if values else []
        if not key or not parts or not all(parts):
            raise StartupError("--vary", f"{item!r}: needs KEY=V1,V2,...")
        if key in (a.key for a in axes):
            raise StartupError("--vary", f"{key} is varied twice")
        for v in parts:
            parse_override(f"{key}={v}")
        axes.append(Axis(key, tuple(parts)))
    return axes


def plan(configurations: Sequence[str], axes: Sequence[Axis], seeds: int,
         overrides: Sequence[str] = ()) -> list[Scenario]:
    """Every configuration × cell × seed, each resolved and validated."""
    if not 1 <= seeds <= 10_000:
        raise StartupError("--seeds", "must be in [1, 10000]")
    cells = list(itertools.product(*(a.values for a in axes)))
    total = len(configurations) * len(cells) * seeds
    if total > MAX_SCENARIOS:
        raise StartupError("--vary", f"{total} scenarios; at most {MAX_SCENARIOS}")
    out: list[Scenario] = []
    for name in configurations:
        base = load_table(name, list(overrides))
        for cell in cells:
            for seed in range(1, seeds + 1):
                sets = [*(f"{a.key}={v}" for a, v in zip(axes, cell, strict=True)), f"run.seed={seed}"]
                table = apply_overrides(base, sets)
                check_sections(table)
                config = build(Config, table, "")  # every scenario checked before any runs
                out.append(Scenario(len(out), name, cell, seed, table, config))
    return out


def check_same_network(scenarios: Sequence[Scenario]) -> None:
    """A comparison is fair only if, cell by cell, every configuration has the same network and
    timing; else the traces would differ, and the comparison is refused."""
    first: dict[tuple[str, ...], Scenario] = {}
    for s in scenarios:
        key = (*s.cell, str(s.seed))
        ref = first.setdefault(key, s)
        for section in ("netem", "run"):
            if s.table.get(section) != ref.table.get(section):
                raise StartupError("CONFIG", f"{s.configuration} and {ref.configuration} differ in [{section}]: "
                                             "compare needs one network and timing for all (use --set)")


def result_row(scenario: Scenario, axes: Sequence[Axis], result: Any) -> dict[str, Any]:
    row: dict[str, Any] = {"config": scenario.configuration}
    row.update({a.key: v for a, v in zip(axes, scenario.cell, strict=True)})
    row.update({"seed": scenario.seed, "engine": result.engine, "stable": not result.unstable,
                "why_unstable": result.unstable, "trace_sha256": result.trace_sha256})
    row.update({k: v for k, v in flatten(result.summary).items() if k not in row})
    return row


def design_columns(scenarios: Sequence[Scenario], results: Results) -> None:
    """`telemu sweep --design`: each cell's `telemu design` figures, once per configuration and
    cell, added to its rows as design.* columns (per loop: verdict, max |pole|, the margins where
    defined; the mismatch range): docs/experiments.md."""
    from telemu import design

    figures: dict[tuple[str, ...], dict[str, Any]] = {}
    for s in scenarios:
        if s.key not in results.rows:
            continue
        cell = (s.configuration, *s.cell)
        if cell not in figures:
            config = s.config or build(Config, s.table, "")
            report = design.report(config, s.configuration, 1.5)
            row: dict[str, Any] = {}
            for loop in (m.table() for m in report.loops):
                for key in ("verdict", "max_pole", "gain_margin", "phase_margin_deg", "delay_margin_s",
                            "peak_sensitivity"):
                    row[f"design.{loop['name']}.{key}"] = "" if loop[key] is None else loop[key]
            if report.mismatch is not None:
                row["design.mismatch.low_ticks"] = report.mismatch.low
                row["design.mismatch.high_ticks"] = report.mismatch.high
                row["design.mismatch.configured_ticks"] = report.mismatch.configured
            figures[cell] = row
        results.rows[s.key].update(figures[cell])


def flatten(summary: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A summary's scalars under dotted names (directions.master_to_slave.underruns, ...)."""
    out: dict[str, Any] = {}
    for key, value in summary.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        elif isinstance(value, (int, float, str, bool)) or value is None:
            out[name] = value
    return out


class Results:
    """results.csv in a sweep's directory: what is done, appended as it comes."""

    def __init__(self, out: Path, axes: Sequence[Axis]):
        self.path = out / RESULTS_CSV
        self.axes = list(axes)
        self.rows: dict[tuple[str, ...], dict[str, Any]] = {}
        if self.path.is_file():
            try:
                with open(self.path, newline="") as f:
                    for row in csv.DictReader(f):
                        key = (row["config"], *(row[a.key] for a in self.axes), row["seed"])
                        self.rows[key] = row
            except (KeyError, TypeError, csv.Error, UnicodeDecodeError, OSError):
                raise StartupError("--out", f"{self.path} is not a results file this sweep wrote; "
                                            "add --force to start again") from None

    def done(self, scenario: Scenario) -> bool:
        return scenario.key in self.rows

    def add(self, scenario: Scenario, row: dict[str, Any]) -> None:
        self.rows[scenario.key] = row
        new = not self.path.is_file()
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row), extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)

    def rewrite(self, scenarios: Sequence[Scenario]) -> list[dict[str, Any]]:
        """results.csv in grid order, every column, with the values as the CSV holds them."""
        rows = [self.rows[s.key] for s in scenarios if s.key in self.rows]
        columns: list[str] = []
        for row in rows:
            columns.extend(c for c in row if c not in columns)
        tmp = self.path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=columns, restval="")
            writer.writeheader()
            writer.writerows(rows)
        tmp.replace(self.path)
        with open(self.path, newline="") as f:
            return list(csv.DictReader(f))


def check_manifest(out: Path, manifest: dict[str, Any], force: bool) -> None:
    """A sweep directory holds one sweep: the same arguments resume it; others are refused, and so
    is a directory holding anything but a sweep (nothing of a user's is written over or removed)."""
    path = out / MANIFEST_JSON
    if out.is_dir() and not path.is_file() and any(out.iterdir()):
        held = sorted(p.name for p in out.iterdir())
        raise StartupError("--out", f"{out} is not empty and is not a telemu sweep (it holds "
                                    f"{', '.join(held[:4])}{' and more' if len(held) > 4 else ''}); "
                                    "choose a new or empty directory")
    if path.is_file() and not force:
        try:
            old = read_json(path)
        except BadRunFile:
            old = None
        if old != manifest:
            raise StartupError("--out", f"{out} holds a different sweep; choose another directory "
                                        "or add --force to start it again")
    if force:
        for name in (RESULTS_CSV, MANIFEST_JSON):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    write_json(path, manifest)


def run_scenarios(scenarios: Sequence[Scenario], axes: Sequence[Axis], results: Results,
                  dask: str | None = None, workers: int | None = None, engine: str = "auto",
                  on_done: Callable[[int], None] = lambda n: None) -> int:
    """Run what results.csv does not hold yet, on local worker processes, or on Dask (`dask`:
    "local" for a LocalCluster, else a scheduler's address); the number run now."""
    todo = [s for s in scenarios if not results.done(s)]
    if not todo:
        return 0
    if dask is None:
        from telemu import batch

        configs = [s.config or build(Config, s.table, "") for s in todo]

        def take(result) -> None:
            results.add(todo[result.index], result_row(todo[result.index], axes, result))
            on_done(1)

        batch.run_batch(configs, workers=workers, engine=engine, on_result=take)
    else:
        for i, result in dask_results(dask, todo, engine):
            results.add(todo[i], result_row(todo[i], axes, result))
            on_done(1)
    return len(todo)


def dask_results(address: str, todo: Sequence[Scenario], engine: str) -> Iterable[tuple[int, Any]]:
    """Each scenario run on a Dask cluster: `local` starts a LocalCluster of one single-threaded
    worker process per core; else `address` is a running scheduler (tcp://HOST:PORT)."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise StartupError("--cluster", "needs Dask: pip install -e '.[cluster]'") from None
    cluster = LocalCluster(n_workers=os.cpu_count() or 1, threads_per_worker=1, processes=True,
                           dashboard_address=None) if address == "local" else None
    try:
        with Client(cluster if cluster is not None else address) as client:
            chunk = max(1, len(todo) // (8 * max(1, len(client.scheduler_info()["workers"]))))
            jobs = [[(i, s.table) for i, s in enumerate(todo[start:start + chunk], start)]
                    for start in range(0, len(todo), chunk)]
            futures = client.map(run_chunk, jobs, engine=engine, pure=False)
            for future in as_completed(futures):
                yield from future.result()
    except (OSError, ValueError) as e:  # unreachable, timed out, or not an address Dask reads
        raise StartupError("--scheduler", f"cannot reach the Dask scheduler {address}: {e}") from None
    finally:
        if cluster is not None:
            cluster.close()


def run_chunk(jobs: list[tuple[int, dict[str, Any]]], engine: str) -> list[tuple[int, Any]]:
    """On a Dask worker: build and run each scenario from its resolved table."""
    from telemu import batch

    out = []
    for i, table in jobs:
        config = build(Config, table, "")
        out.append((i, batch.run_one(config, engine)))
    return out


def trajectories(scenario: Scenario) -> dict[str, Any]:
    """One scenario's time, reference, arm angle and tracking error, for the overlay figure."""
    import numpy as np

    from telemu import compiled_driver
    from telemu.metrics import control_delays, delayed
    from telemu.virtual_driver import simulate

    config = scenario.config or build(Config, scenario.table, "")
    run: Any
    if compiled_driver.supports(config) is None:
        run = compiled_driver.simulate(config)
        t, r, theta = run.columns("slave")["t"], run.columns("master")["r"], run.columns("slave")["theta_act"]
    else:
        run = simulate(config)
        t = np.array([row.t for row in run.slave_rows])
        r = np.array([row.r for row in run.master_rows])
        theta = np.array([row.theta_act for row in run.slave_rows])
    L, n = config.control_ticks, len(theta)
    # Against r as delayed at each tick: the adaptive regulator moves L_c.
    delays = control_delays(config, run.summary().get("adaptive"), n) if config.regulator.mode == "adaptive" else None
    error = np.full(n, np.nan)
    error[L:] = theta[L:] - delayed(r, L, n, L, delays)
    return {"t": t, "r": r, "theta_act": theta, "error": error}
