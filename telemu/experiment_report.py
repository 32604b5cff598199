"""A sweep's results.md and figures, from its results.csv rows (docs/experiments.md).

Per configuration and cell: the runs, the fraction that were unstable, and
for each metric the mean, the standard deviation and a 95 % confidence
interval over the stable runs' seeds (Student's t). Unstable runs are
counted, never averaged in.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from telemu.common.recording import write_figure
from telemu.experiment import Axis

METRICS = ("transparency_rms_rad", "tracking_rms_rad", "mtc_rms_rad", "underruns")
"""What the tables and figures show; `underruns` is both directions' together."""
CONTACT_METRICS = ("contact.peak_Nm", "contact.rms_in_contact_Nm", "contact.max_penetration_rad", "contact.bounces",
                   "contact.energy_J")
"""What the tables add for runs at a wall (docs/contact.md)."""


def shown(rows: Sequence[dict[str, Any]]) -> tuple[str, ...]:
    """The metrics of these rows' tables: the contact ones too where a run had a wall."""
    at_wall = any(row.get("contact.peak_Nm") not in (None, "") for row in rows)
    return METRICS + (CONTACT_METRICS if at_wall else ())
T_975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
         2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
         2.052, 2.048, 2.045, 2.042)
"""Student's t, 97.5 % quantile, for 1 to 30 degrees of freedom; 1.96 beyond."""


def metric(row: dict[str, Any], name: str) -> float:
    if name == "underruns":
        return sum(float(row.get(f"directions.{d}.underruns") or 0) for d in ("master_to_slave", "slave_to_master"))
    value = row.get(name)
    return float(value) if value not in (None, "") else math.nan


def interval(values: Sequence[float]) -> tuple[float, float, float]:
    """Mean, standard deviation and the 95 % half-width of the mean."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan, math.nan
    mean = sum(values) / n
    if n == 1:
        return mean, math.nan, math.nan
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    t = T_975[n - 2] if n - 1 <= len(T_975) else 1.96
    return mean, sd, t * sd / math.sqrt(n)


def is_stable(row: dict[str, Any]) -> bool:
    return str(row["stable"]) == "True"


def cells(rows: Sequence[dict[str, Any]], axes: Sequence[Axis]) -> list[tuple[str, ...]]:
    seen: list[tuple[str, ...]] = []
    for row in rows:
        cell = tuple(row[a.key] for a in axes)
        if cell not in seen:
            seen.append(cell)
    return seen


def _fmt(mean: float, half: float) -> str:
    if math.isnan(mean):
        return "—"
    return f"{mean:.3g}" if math.isnan(half) else f"{mean:.3g} ± {half:.2g}"


def markdown(rows: Sequence[dict[str, Any]], axes: Sequence[Axis], configurations: Sequence[str]) -> str:
    """results.md: one table per metric; a row per cell, a column per configuration."""
    lines = ["# Results", "",
             f"{len(rows)} runs. Each entry is the mean over the stable runs' seeds ± the 95 % "
             "confidence interval of the mean (Student's t); `unstable` is the fraction of runs "
             "judged unstable (telemu/verdict.py), which are not averaged in.", ""]
    by_cell: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for row in rows:
        by_cell.setdefault((row["config"], *(row[a.key] for a in axes)), []).append(row)
    head = [a.key for a in axes] or ["cell"]
    for name in ("unstable", *shown(rows)):
        lines += [f"## {name}", "", "| " + " | ".join(head + list(configurations)) + " |",
                  "|" + "---|" * (len(head) + len(configurations))]
        for cell in cells(rows, axes):
            entries = []
            for configuration in configurations:
                group = by_cell.get((configuration, *cell), [])
                stable = [r for r in group if is_stable(r)]
                if name == "unstable":
                    entries.append(f"{(len(group) - len(stable))}/{len(group)}" if group else "—")
                else:
                    mean, _, half = interval([metric(r, name) for r in stable])
                    entries.append(_fmt(mean, half))
            lines.append("| " + " | ".join(list(cell or ("all",)) + entries) + " |")
        lines.append("")
    return "\n".join(lines)


def figures(rows: Sequence[dict[str, Any]], axes: Sequence[Axis], configurations: Sequence[str],
            out: Path) -> list[Path]:
    """One PNG per varied key: each metric against the key's values (mean ± 95 % over the
    stable runs of every other cell and seed), a line per configuration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for axis in axes:
        fig, panels = plt.subplots(1, len(METRICS), figsize=(4 * len(METRICS), 3.6), squeeze=False)
        positions = range(len(axis.values))
        for panel, name in zip(panels[0], METRICS, strict=True):
            plotted: list[float] = []
            for configuration in configurations:
                means, halves = [], []
                for value in axis.values:
                    stable = [metric(r, name) for r in rows if r["config"] == configuration
                              and r[axis.key] == value and is_stable(r)]
                    mean, _, half = interval(stable)
                    means.append(mean)
                    halves.append(0.0 if math.isnan(half) else half)
                panel.errorbar(list(positions), means, yerr=halves, marker="o", capsize=3, label=configuration)
                plotted += [m for m in means if not math.isnan(m)]
            panel.set_xticks(list(positions), axis.values, rotation=30)
            panel.set_xlabel(axis.key)
            panel.set_title(name, fontsize=9)
            if name != "underruns" and plotted and min(plotted) > 0:
                panel.set_yscale("log")
        panels[0][0].legend(fontsize=8)
        fig.suptitle(f"against {axis.key}: mean ± 95 % over the stable runs of the other cells and seeds",
                     fontsize=9)
        fig.tight_layout()
        path = out / f"vs-{axis.key.replace('.', '_')}.png"
        written.append(write_figure(fig, path))
    return written


def overlay(runs: dict[str, Any], title: str, path: Path) -> Path:
    """Each configuration's arm angle in one cell and seed, over the reference (cf. figs. 9-12)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    first = next(iter(runs.values()))
    top.plot(first["t"], first["r"], color="0.6", lw=2, label="r (master)")
    for i, (name, run) in enumerate(runs.items()):
        style = ("-", "--", ":", "-.")[i % 4]
        top.plot(run["t"], run["theta_act"], style, lw=1.2, label=f"θ_act, {name}")
        bottom.plot(run["t"], run["error"], style, lw=1.0, label=name)
    top.set_ylabel("angle (rad)")
    top.legend(fontsize=8, loc="upper right")
    bottom.set_ylabel("θ_act(k) − r(k − L_c) (rad)")
    bottom.set_xlabel("t (s)")
    bottom.legend(fontsize=8, loc="upper right")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    return write_figure(fig, path)
