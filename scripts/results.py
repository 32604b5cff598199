"""Regenerate docs/results.md from sweeps in virtual time: every table, every figure, every number
in its text, and which of the paper's claims they support.

    python scripts/results.py [--seeds 3] [--duration 30] [--out docs/results.md] [--no-figures]

The sweeps run on all local cores (telemu.batch), on the compiled kernel where it can and on
the cores engine where it cannot (which the file says). The same command writes the same file
on any machine with the same numpy, but for the date and the run time in its first lines.
"""

from __future__ import annotations

import argparse
import datetime
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from telemu import batch  # noqa: E402
from telemu import experiment as ex  # noqa: E402
from telemu import experiment_report as report  # noqa: E402
from telemu.config import load_config  # noqa: E402

GRAVITY = ["slave.load={kind='gravity', amplitude_Nm=10.0}", "slave.mismatch={J=1.3, B=0.7}"]
LOSS_90 = ["netem.master_to_slave.loss.p=0.9", "netem.slave_to_master.loss.p=0.9"]
BURSTS = [f"netem.{d}.loss={{kind='gilbert_elliott', p=0.002, r=0.02, h=0.0, k=1.0}}"
          for d in ("master_to_slave", "slave_to_master")]

# The paper's properties, one seed: (label, preset, overrides).
CASES = [
    ("P1 asp, no load", "paper-asp-noload", []),
    ("P1 smo, no load", "paper-smo-noload", []),
    ("P1 sp, no load", "baseline-sp", []),
    ("P4 pid, no load", "baseline-pid", []),
    ("P2 asp, gravity, J x1.3, B x0.7", "paper-asp-gravity", []),
    ("P2 smo, gravity, J x1.3, B x0.7", "paper-smo-gravity", []),
    ("P2 asp, gravity, MTC k=1000, eq. 11 M (tuned)", "tuned-asp-gravity", []),
    ("P2 smo, gravity, MTC k=1000, c=5 (tuned)", "tuned-smo-gravity", []),
    ("P2 asp, gravity, MTC off", "paper-asp-gravity", ["slave.mtc.law='off'"]),
    ("P2 asp, gravity, literal eq. 57", "paper-asp-gravity", ["slave.mtc.law='paper-eq57'"]),
    ("P3 smo 0.5 rad off, paper c=1e-4", "paper-smo-noload", ["master.smo.initial_offset_rad=0.5"]),
    ("P3 smo 0.5 rad off, tuned c=5", "tuned-smo-noload", ["master.smo.initial_offset_rad=0.5"]),
    ("loss 90% m→s, asp paper M gains, 60 s", "paper-asp-noload",
     ["netem.master_to_slave.loss.p=0.9", "run.duration_s=60.0"]),
    ("loss 90% m→s, asp eq. 11 M gains, 60 s", "tuned-asp-noload",
     ["netem.master_to_slave.loss.p=0.9", "run.duration_s=60.0"]),
    ("loss 20% both ways, asp, gravity", "paper-asp-gravity",
     ["netem.master_to_slave.loss.p=0.2", "netem.slave_to_master.loss.p=0.2"]),
    ("loss 90% both ways, asp, gravity", "paper-asp-gravity", LOSS_90),
]
MTC_GAINS = (100, 200, 500, 1000, 2000)
SCHEMES = [
    ("paper-asp-noload", "asp (paper gains)"),
    ("tuned-asp-noload", "asp (eq. 11 gains)"),
    ("paper-smo-noload", "smo"),
    ("baseline-sp", "sp"),
    ("baseline-pid", "pid"),
    ("baseline-cdob", "cdob"),
    ("baseline-wave", "wave"),
]
CONDITIONS = [
    ("P1: no load, exact model", []),
    ("P2: gravity 10 N m, J ×1.3, B ×0.7", GRAVITY),
    ("loss 90 % both ways, P2", GRAVITY + LOSS_90),
    ("bursts of 50 packets, P2", GRAVITY + BURSTS),
]
ABLATIONS = [
    ("paper-asp-gravity", "the full scheme (paper fig. 11)"),
    ("ablation-no-regulator", "no delay regulator: the newest sample, whatever its age"),
    ("ablation-no-mtc", "no MTC on the slave"),
    ("ablation-actual-feedback", "the actual arm fed back, not the slave model"),
    ("ablation-delay-beyond-l", "every delay beyond L: U[420, 700] ms against L = 400 ms"),
    ("ablation-long-bursts", "loss bursts of 50 packets on average, beyond the 31 of history"),
]
WALL = ["slave.wall={position_rad=0.8, side='above', stiffness_Nm_per_rad=500.0, damping_Nms_per_rad=1.0}"]
"""configs/contact-asp-wall.toml's wall, put in front of every scheme (docs/contact.md)."""
CONTACT = (("contact.peak_Nm", "peak torque (N m)"), ("contact.rms_in_contact_Nm", "RMS in contact (N m)"),
           ("contact.max_penetration_rad", "deepest (rad)"), ("contact.bounces", "bounces"),
           ("contact.energy_J", "work on the wall (J)"), ("tracking_rms_rad", "tracking RMS (rad)"))
DRIFT_S = 80.0
"""The drift presets' length: the drift up, its hold and its return (configs/drift-fixed.toml)."""
FIGURES = ["paper-asp-noload", "paper-smo-gravity", "tuned-smo-gravity", "drift-adaptive"]


def g(x: float | None) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3g}"


class Sweep:
    """Every group of scenarios in one batch on all cores; results by group."""

    def __init__(self) -> None:
        self.groups: dict[str, list[ex.Scenario]] = {}

    def add(self, group: str, presets: list[str], seeds: int, overrides: list[str]) -> None:
        self.groups[group] = ex.plan(presets, [], seeds, overrides)

    def run(self) -> tuple[dict[str, list[dict[str, Any]]], batch.BatchResult]:
        scenarios = [s for group in self.groups.values() for s in group]
        done = batch.run_batch([s.config for s in scenarios])
        rows = iter([ex.flatten(r.summary) | {"config": s.configuration, "unstable": r.unstable}
                     for s, r in zip(scenarios, done.results, strict=True)])
        return {name: [next(rows) for _ in group] for name, group in self.groups.items()}, done


def stats(rows: list[dict[str, Any]], metric: str) -> tuple[float, float, int, int]:
    """Mean and 95 % half-width over the stable rows; unstable count; total."""
    stable = [r for r in rows if not r["unstable"]]
    mean, _, half = report.interval([report.metric(r, metric) for r in stable])
    return mean, half, len(rows) - len(stable), len(rows)


def cell(rows: list[dict[str, Any]], metric: str) -> str:
    mean, half, unstable, n = stats(rows, metric)
    if unstable == n:
        return f"unstable {n}/{n}"
    text = f"{mean:.0f} ± {half:.0f}" if metric == "underruns" else f"{g(mean)} ± {g(half)}"
    return text + (f" ({unstable}/{n} unstable)" if unstable else "")


def by_config(rows: list[dict[str, Any]], name: str) -> list[dict[str, Any]]:
    return [r for r in rows if r["config"] == name]


def wave_parts(duration: float, overrides: list[str]) -> tuple[float, float, float]:
    """baseline-wave: the slave model's own tracking error, the MTC error, and their correlation."""
    import numpy as np

    from telemu.config import load_config
    from telemu.virtual_driver import simulate

    config = load_config("baseline-wave", [f"run.duration_s={duration}", *overrides])
    run = simulate(config)
    L, start = config.control_ticks, config.control_ticks + round(config.run.settle_s / config.T)
    r = np.array([row.r for row in run.master_rows])
    model = np.array([row.theta_model for row in run.slave_rows])
    act = np.array([row.theta_act for row in run.slave_rows])
    own = model[start:] - r[start - L:len(r) - L]
    mtc = act[start:] - model[start:]
    rms = lambda x: float(np.sqrt(np.mean(x * x)))  # noqa: E731
    return rms(own), rms(mtc), float(np.corrcoef(own, mtc)[0, 1]) if rms(mtc) > 0 else 0.0


def disturbance_loop(preset: str, overrides: list[str]):
    """The ASP's disturbance loop M P z^-N as `telemu design` analyses it."""
    from telemu import design
    from telemu.config import load_config

    return next(m for m in design.loops(load_config(preset, overrides)) if m.name == "disturbance")


def figures(out_dir: Path) -> list[str]:
    """20 s runs of FIGURES through `telemu sim` and `telemu plot`, copied into docs/figures."""
    made = []
    for name in FIGURES:
        run = Path("/tmp") / f"telemu-results-{name}"
        duration = "80" if name.startswith("drift") else "20"
        subprocess.run([sys.executable, "-m", "telemu.cli", "sim", name, "--duration", duration, "--out", str(run),
                        "--force"], check=True, capture_output=True)
        subprocess.run([sys.executable, "-m", "telemu.cli", "plot", str(run)], check=True, capture_output=True)
        for kind in ("tracking", "errors", "network"):
            target = out_dir / f"{name}-{kind}.png"
            target.write_bytes((run / f"{kind}.png").read_bytes())
            made.append(target.name)
    return made


def wall_section(results: dict[str, list[dict[str, Any]]], args: argparse.Namespace) -> list[str]:
    """Every scheme driven into the same wall, on the same traces (docs/contact.md), and what that shows."""
    wall, bare = results["wall"], results["wall-no-mtc"]
    lines = ["## At a wall", "",
             "Each scheme's preset with the wall of `contact-asp-wall` (0.8 rad, K = 500 N m/rad, "
             f"D = 1 N m s/rad) in front of the trapezoid's 1 rad, {args.seeds} seeds of the same traces, "
             f"{args.duration:g} s, no load; `asp, MTC off` is `paper-asp-noload` with `slave.mtc.law = 'off'`. "
             "Over the whole run (docs/contact.md):", "",
             "| scheme | " + " | ".join(label for _, label in CONTACT) + " |",
             "|---|" + "---:|" * len(CONTACT)]
    rows = [(label, by_config(wall, preset)) for preset, label in SCHEMES] + [("asp, MTC off", bare)]
    for label, these in rows:
        lines.append(f"| {label} | " + " | ".join(cell(these, metric) for metric, _ in CONTACT) + " |")

    def peak(these: list[dict[str, Any]]) -> float:
        return stats(these, "contact.peak_Nm")[0]

    asp, wave = by_config(wall, "paper-asp-noload"), by_config(wall, "baseline-wave")
    plant = load_config("baseline-wave").plant
    limit = plant.Kt * plant.i_max_A
    harder = peak(asp) / peak(bare)
    wave_unstable = stats(wave, "contact.peak_Nm")[2]
    bounces = {label: stats(these, "contact.bounces")[0] for label, these in rows}
    predictors = [by_config(wall, p) for p in ("paper-asp-noload", "paper-smo-noload", "baseline-sp")]
    same = all(len({r[m] for r in seed}) == 1 for seed in zip(*predictors, strict=True) for m, _ in CONTACT)
    seeds_agree = all(len({r[m] for r in these}) == 1 for _, these in rows[:4] for m, _ in CONTACT)
    lines += ["", "What the table shows, and what it does not:", "",
              f"- **The master never feels the wall.** asp, smo and sp "
              f"{'write the same contact, seed for seed' if same else 'differ at the wall'}, and "
              f"{'every seed the same' if seeds_agree else 'the seeds differ'}: with the slave model fed "
              "back and nothing lost, the regulator makes every delay L and each predictor acts on the "
              "delay-free model alone (as in P1): the wall, which only the slave's arm and its MTC meet, "
              "never reaches the master, and the network's trace never reaches the trajectory. What "
              "differs between schemes at the wall is what they send, not what they learn of it.",
              f"- **Does the MTC make contact worse?** {'Yes' if harder > 1.5 else 'No'}, here: with it the "
              f"asp arm's peak torque on the wall is {harder:.1f} times what it is without "
              f"({g(peak(asp))} against {g(peak(bare))} N m). The push is the MTC's disturbance observer, which "
              "takes the wall for a load to reject and integrates the gap between the free-space model and "
              "the arm held at the wall (docs/contact.md); its stiffness k alone would hold a fixed push.",
              f"- **Wave variables at the wall**: stable in {len(wave) - wave_unstable} of {len(wave)} seeds, "
              f"{g(bounces['wave'])} bounces on average against asp's {g(bounces['asp (paper gains)'])}, "
              f"peak {g(peak(wave))} N m. Passivity is a claim about the energy the channel can create; "
              "telemu measures the work the arm does on the wall and whether the loop stays bounded, not "
              "the energy that flows through the channel, so these runs neither prove nor refute it. The "
              "wave slave here has the MTC too, which pushes on the wall as it does for asp.",
              f"- The wave arm's peak, {peak(wave):.4g} N m, is "
              + (f"at the current limit's K_t i_max = {g(limit)} N m: saturation bounds its push, not the scheme."
                 if abs(peak(wave) / limit - 1) < 0.02 else f"away from the current limit's {g(limit)} N m."),
              "- One wall, one reference, one delay law, no loss: a softer or stiffer wall, another "
              "approach speed, a load or lost packets would change these numbers, and the order of the "
              "schemes at this wall is not a ranking of the schemes in general."]
    return lines


def write(args: argparse.Namespace) -> str:
    start = time.perf_counter()
    sweep = Sweep()
    for i, (_, preset, overrides) in enumerate(CASES):
        sweep.add(f"case{i}", [preset], 1, [f"run.duration_s={args.duration}", *overrides])
    for k in MTC_GAINS:
        sweep.add(f"mtc{k}", ["paper-asp-gravity"], args.seeds, [f"run.duration_s={args.duration}", f"slave.mtc.k={k}"])
    for i, (_, overrides) in enumerate(CONDITIONS):
        sweep.add(f"cond{i}", [p for p, _ in SCHEMES], args.seeds, [f"run.duration_s={args.duration}", *overrides])
    sweep.add("ablations", [p for p, _ in ABLATIONS], args.seeds, [f"run.duration_s={args.duration}"])
    sweep.add("drift", ["drift-fixed", "drift-adaptive"], args.seeds, [f"run.duration_s={args.drift_duration}"])
    sweep.add("wall", [p for p, _ in SCHEMES], args.seeds, [f"run.duration_s={args.duration}", *WALL])
    sweep.add("wall-no-mtc", ["paper-asp-noload"], args.seeds,
              [f"run.duration_s={args.duration}", *WALL, "slave.mtc.law='off'"])
    results, done = sweep.run()
    made = figures(ROOT / "docs" / "figures") if args.figures else []
    elapsed = time.perf_counter() - start

    case = {label: results[f"case{i}"][0] for i, (label, _, _) in enumerate(CASES)}
    lines = ["# Results in virtual time", "",
             f"Every table, figure and number below is written by `python scripts/results.py --seeds "
             f"{args.seeds} --duration {args.duration:g}"
             + (f" --drift-duration {args.drift_duration:g}" if args.drift_duration != DRIFT_S else "")
             + f"` ({datetime.date.today().isoformat()}, "
             f"{len(done.results)} runs in {elapsed:.0f} s on {done.workers} worker(s) of this machine). "
             "Unless a table says otherwise: U[100, 400] ms both ways regulated to 400 ms, the "
             "bidirectional trapezoid of `configs/bases/paper-base.toml`, errors measured after L_c + 1 s, "
             "seeds 1, 2, …; a cell is the mean over its stable seeds ± the 95 % interval of the mean "
             "(Student's t), and a run judged unstable (telemu/verdict.py) is counted apart, not "
             "averaged in. The runs are deterministic: the same command writes the same numbers.", "",
             f"{done.note() or 'Every run ran on the compiled kernel.'}", "",
             "## The paper's properties", "",
             f"One seed, {args.duration:g} s (the loss cases 60 s):", "",
             "| case | transparency RMS / max (rad) | tracking RMS (rad) | MTC RMS / max (rad) "
             "| underruns m→s / s→m | rescued m→s | stable |",
             "|---|---|---|---|---|---|---|"]
    for label, _, _ in CASES:
        s = case[label]
        lines.append(f"| {label} | {g(s['transparency_rms_rad'])} / {g(s['transparency_max_rad'])} "
                     f"| {g(s['tracking_rms_rad'])} | {g(s['mtc_rms_rad'])} / {g(s['mtc_max_rad'])} "
                     f"| {s['directions.master_to_slave.underruns']} / {s['directions.slave_to_master.underruns']} "
                     f"| {s['directions.master_to_slave.rescued']} "
                     f"| {'no: ' + s['unstable'] if s['unstable'] else 'yes'} |")
    p1 = max(case[f"P1 {c}, no load"]["transparency_max_rad"] for c in ("asp", "smo", "sp"))
    pid = case["P4 pid, no load"]["transparency_rms_rad"]
    p2 = case["P2 asp, gravity, J x1.3, B x0.7"]
    tuned = case["P2 asp, gravity, MTC k=1000, eq. 11 M (tuned)"]
    off = case["P2 asp, gravity, MTC off"]
    lit = case["P2 asp, gravity, literal eq. 57"]
    p3, p3t = case["P3 smo 0.5 rad off, paper c=1e-4"], case["P3 smo 0.5 rad off, tuned c=5"]
    l20, l90p, l90t = (case["loss 20% both ways, asp, gravity"], case["loss 90% m→s, asp paper M gains, 60 s"],
                       case["loss 90% m→s, asp eq. 11 M gains, 60 s"])
    lines += ["", "What the table shows:", "",
              f"- **P1.** `asp`, `smo` and `sp` reproduce the delay-free loop delayed by L_c to "
              f"{g(p1)} rad at most, although most packets overtake one another: with the slave *model* fed "
              "back and nothing lost, every predictor's correction term is exactly zero, so the three coincide.",
              f"- **P2.** Under gravity with J ×1.3 and B ×0.7 the master still sees only the model; what "
              f"differs is the MTC. The paper's k = 200 bounds the error at {g(p2['transparency_max_rad'])} rad, "
              f"k = 1000 at {g(tuned['transparency_max_rad'])} rad; without the MTC it is "
              f"{g(off['transparency_max_rad'])} rad, and the literal eq. 57 "
              f"{'diverges' if lit['transparency_max_rad'] > 10 else 'does not diverge'} "
              f"({g(lit['transparency_max_rad'])} rad; docs/paper-notes.md).",
              f"- **P3.** The paper's c = 1e-4 leaves the 0.5 rad observer offset in place "
              f"({g(p3['transparency_rms_rad'])} rad RMS); c = 5 removes it ({g(p3t['transparency_rms_rad'])} rad).",
              f"- **P4.** `pid` on raw delayed feedback: {g(pid)} rad RMS transparency error, "
              f"about 10^{math.log10(pid / max(case['P1 asp, no load']['transparency_rms_rad'], 1e-300)):.0f} "
              "times the predictors', bounded only by the current limit.",
              f"- **Loss.** 20 % loss both ways costs no underrun "
              f"({l20['directions.master_to_slave.underruns']}): {l20['directions.master_to_slave.rescued']} "
              "samples whose own packet was lost were rescued by the 31-sample redundancy. At 90 % loss "
              f"underruns appear, and the paper's ASP M gains turn them into {g(l90p['transparency_rms_rad'])} rad "
              f"RMS over 60 s where the eq. 11 gains stay at {g(l90t['transparency_rms_rad'])} rad.",
              "", "## The MTC gain", "",
              f"`paper-asp-gravity` with k_mtc swept, {args.seeds} seeds:", "",
              "| k_mtc | transparency RMS (rad) | MTC max (rad) |", "|---|---|---|"]
    for k in MTC_GAINS:
        rows = results[f"mtc{k}"]
        lines.append(f"| {k}{' (paper)' if k == 200 else ''} | {cell(rows, 'transparency_rms_rad')} "
                     f"| {cell(rows, 'mtc_max_rad')} |")
    lines += ["", "## Every scheme under the same networks", "",
              f"`telemu compare` in one script: each scheme's preset under each condition, {args.seeds} seeds "
              "of the same network traces (docs/experiments.md). Tracking error θ_act − r(k − L_c) is the "
              "fair yardstick across schemes (wave variables have no PID, so the transparency figure, "
              "against the paper's delay-free PID loop, does not apply to them).", "",
              "Tracking RMS (rad):", "",
              "| scheme | " + " | ".join(c for c, _ in CONDITIONS) + " |",
              "|---|" + "---|" * len(CONDITIONS)]
    for preset, label in SCHEMES:
        lines.append(f"| {label} (`{preset}`) | " + " | ".join(
            cell(by_config(results[f"cond{i}"], preset), "tracking_rms_rad") for i in range(len(CONDITIONS))) + " |")
    lines += ["", "Underruns m→s + s→m:", "", "| scheme | " + " | ".join(c for c, _ in CONDITIONS) + " |",
              "|---|" + "---|" * len(CONDITIONS)]
    for preset, label in SCHEMES:
        lines.append(f"| {label} | " + " | ".join(
            cell(by_config(results[f"cond{i}"], preset), "underruns") for i in range(len(CONDITIONS))) + " |")
    best = []
    for i, (condition, _) in enumerate(CONDITIONS):
        found = [(stats(by_config(results[f"cond{i}"], p), "tracking_rms_rad"), label) for p, label in SCHEMES]
        ranked = sorted((st[0], label) for st, label in found if st[2] == 0)
        unstable = [f"{label} ({st[2]}/{st[3]})" for st, label in found if st[2]]
        best.append(f"- **{condition}**: " + ", ".join(f"{label} {g(v)}" for v, label in ranked)
                    + (f"; unstable: {', '.join(unstable)}" if unstable else "") + ".")
    wave = {name: wave_parts(args.duration, overrides) for name, overrides in (("P1", []), ("P2", GRAVITY))}
    lines += ["", "Stable schemes from best to worst tracking (rad RMS):", ""] + best + [
        "", "While the model is exact the predictors (asp, smo, sp) and the CDOB with its fast filter "
        "track alike: each then acts on the delay-free model. Wave variables need no model and are "
        "stable at any constant delay, but their own loop tracks worse: the slave model's error "
        f"θ_model − r(k − L_c) is {g(wave['P1'][0])} rad RMS in P1 and {g(wave['P2'][0])} rad in P2, "
        f"against {g(case['P1 asp, no load']['tracking_rms_rad'])} rad for the predictors. Their better "
        f"figure under P2 is a coincidence of this load and reference: the arm's gravity lag behind its "
        f"model (MTC error {g(wave['P2'][1])} rad RMS) runs against the wave scheme's overshoot "
        f"(correlation {wave['P2'][2]:.2f}) and cancels part of it. Under bursts their rest positions "
        "drift (docs/controllers.md). PID on raw delayed feedback is unstable at this delay in every "
        "condition.",
        "", "## Ablations: what each part of the scheme is worth", "",
        f"Paper fig. 11's scheme (ASP + MTC, gravity load, J ×1.3, B ×0.7) with one part taken away at a "
        f"time, each a preset (`configs/ablation-*.toml`), {args.seeds} seeds:", "",
        "| preset | what is taken away | transparency RMS (rad) | MTC RMS (rad) | underruns m→s + s→m |",
        "|---|---|---:|---:|---:|"]
    abl = results["ablations"]
    for name, what in ABLATIONS:
        rows = by_config(abl, name)
        lines.append(f"| `{name}` | {what} | {cell(rows, 'transparency_rms_rad')} | {cell(rows, 'mtc_rms_rad')} "
                     f"| {cell(rows, 'underruns')} |")

    def mean(name: str, metric: str = "transparency_rms_rad", rows: list | None = None) -> float:
        return stats(by_config(rows if rows is not None else abl, name), metric)[0]

    full = mean("paper-asp-gravity")
    drift = results["drift"]
    fixed, adaptive = by_config(drift, "drift-fixed"), by_config(drift, "drift-adaptive")
    lines += ["", "## Beyond 400 ms: the adaptive regulator", "",
              "The paper's open problem (docs/adaptive.md): delays drifting from U[100, 400] ms to "
              f"U[600, 800] ms (20-30 s) and back (50-60 s), runs of {args.drift_duration:g} s, the tuned ASP, "
              f"{args.seeds} seeds, fixed L = 400 ms against the adaptive regulator on the same traces:", "",
              "| | `drift-fixed` | `drift-adaptive` |", "|---|---|---|"]
    for metric, label in (("transparency_rms_rad", "transparency RMS (rad)"),
                          ("transparency_max_rad", "transparency max (rad)"),
                          ("underruns", "underruns m→s + s→m"), ("slave_safe_hold_ticks", "slave SAFE_HOLD ticks")):
        lines.append(f"| {label} | {cell(fixed, metric)} | {cell(adaptive, metric)} |")
    ratio = mean("drift-fixed", rows=drift) / mean("drift-adaptive", rows=drift)
    under = (stats(fixed, "underruns")[0], stats(adaptive, "underruns")[0])

    def verdict(ok: bool) -> str:
        return "supported" if ok else "not supported"

    no_reg, no_mtc = mean("ablation-no-regulator"), mean("ablation-no-mtc")
    actual, beyond = mean("ablation-actual-feedback"), mean("ablation-delay-beyond-l")
    bursts = mean("ablation-long-bursts"), mean("ablation-long-bursts", "underruns")
    paper_loop = 1.0 / disturbance_loop("paper-asp-noload", []).gain_margin
    alike_gap = max(abs(case[f"{p} asp, {c}"][m] - case[f"{p} smo, {c}"][m])
                    for p, c in (("P1", "no load"), ("P2", "gravity, J x1.3, B x0.7"))
                    for m in ("transparency_rms_rad", "tracking_rms_rad"))
    alike = alike_gap < 1e-9
    paper_asp_p2 = stats(by_config(results["cond1"], "paper-asp-noload"), "tracking_rms_rad")
    spread = [report.metric(r, "transparency_rms_rad") for r in adaptive]
    lines += ["", f"The adaptive regulator cuts the transparency error {ratio:.0f}-fold on average and the "
              f"underruns from {under[0]:.0f} to {under[1]:.0f}; the ones left fall while the delay is still "
              f"rising (docs/adaptive.md). Per seed it is {', '.join(g(x) for x in spread)} rad. What spreads "
              "them is where in the reference's motion the switches fall: a switch displaces the slave "
              "(it holds a value while L grows, and skips inputs when L shrinks), least when it comes "
              "at rest, and the predictor's correction term removes the displacement within seconds "
              "(docs/adaptive.md).", "",
              "## Which of the paper's claims the numbers support", "",
              f"- **P1, exact transparency with the slave model fed back**: {verdict(p1 < 1e-10)} "
              f"({g(p1)} rad at most, for asp, smo and sp alike).",
              f"- **The delay regulator is essential**: {verdict(no_reg > 2 * full)}. Without it (the newest "
              f"sample, `regulator.mode = \"latest\"`) the transparency error is {no_reg / full:.1f} times the "
              "full scheme's, and varies from seed to seed, because the delay the predictors assume is no "
              "longer the loop's.",
              f"- **The MTC makes the slave follow its model under load and mismatch**: "
              f"{verdict(no_mtc > 2 * full)}; without it the error is {no_mtc / full:.1f} times larger, and "
              "the paper's literal eq. 57 diverges (docs/paper-notes.md).",
              f"- **Feeding back the slave model rather than the arm**: "
              f"{verdict(actual >= full)}, narrowly: {g(full)} against {g(actual)} rad.",
              f"- **The paper's ASP gains are fit for the delay**: "
              f"{verdict(l90p['transparency_rms_rad'] < 3 * l90t['transparency_rms_rad'])}. They are stable "
              f"while nothing excites the disturbance loop, but its |M P e^(−sL)| = {g(paper_loop)} at −180° "
              f"(`telemu design`) turns 90 % loss into {g(l90p['transparency_rms_rad'])} rad RMS where "
              f"eq. 11's own gains give {g(l90t['transparency_rms_rad'])} rad.",
              f"- **The ASP and SMO configurations perform alike**: {verdict(alike)} under P1 and P2 "
              f"(largest difference {g(alike_gap)} rad), where both act on the same model; they differ in P3 "
              "(the observer's initial offset) and with the arm fed back.",
              f"- **Neither handles delays beyond 400 ms** (the paper's open problem): confirmed, "
              f"{g(beyond)} rad with every delay beyond L"
              + (", about the error of having no MTC" if abs(beyond / no_mtc - 1) < 0.1 else "") + "; and "
              f"answered: the adaptive regulator brings the drifting-delay case from "
              f"{g(mean('drift-fixed', rows=drift))} to {g(mean('drift-adaptive', rows=drift))} rad.",
              f"- **Bursts longer than the 31 samples of history** cost {bursts[1]:.0f} underruns on average and "
              f"{bursts[0] / full:.1f} times the error; bursts up to 31 are fully rescued "
              "(tests/test_regulator.py).",
              f"- The paper-gain ASP in P2 across seeds: {g(paper_asp_p2[0])} rad tracking, "
              f"{paper_asp_p2[2]}/{paper_asp_p2[3]} unstable.",
              "", *wall_section(results, args), "", "## Figures", "",
              "`telemu sim PRESET --out runs/x && telemu plot runs/x` writes `tracking.png`, `errors.png` "
              "and `network.png`; these, 20 s each (the drift 80 s), are regenerated by this script:", "",
              "| preset | tracking | errors | network |", "|---|---|---|---|"]
    for name in FIGURES:
        lines.append(f"| `{name}` | ![](figures/{name}-tracking.png) | ![](figures/{name}-errors.png) "
                     f"| ![](figures/{name}-network.png) |")
    lines += ["", "Stability verdicts and margins: `telemu design` (docs/design-analysis.md); the schemes: "
              "docs/controllers.md; sweeps of your own: `telemu sweep` and `telemu compare` "
              "(docs/experiments.md).", ""]
    if made:
        print(f"figures: {', '.join(made)}", file=sys.stderr)
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--drift-duration", type=float, default=DRIFT_S,
                   help="the drift runs' length (default: the presets' 80 s, the drift and its return)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results.md")
    p.add_argument("--no-figures", dest="figures", action="store_false")
    args = p.parse_args()
    text = write(args)
    args.out.write_text(text)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
