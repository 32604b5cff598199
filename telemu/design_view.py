"""`telemu design` on a terminal: its report (telemu/design.py) as a table and notes, and nothing else."""

from __future__ import annotations

import math
from typing import Any

from telemu.design import Report

NOTE = ("  GM: the gain margin at the worst -180 deg crossing; PM: the phase margin at the gain crossover; "
        "DM: the extra delay the loop tolerates; verdict: from the closed loop's poles")


def show(console: Any, report: Report) -> None:
    """Print `report`: the header, one row per loop, what each loop is, eq. 11, and a warning for
    each unstable loop."""
    console.print(f"telemu design: {report.name} (T = {report.T * 1e3:g} ms, "
                  f"round trip {report.round_trip_ticks} ticks)\n")
    console.print(f"{'loop':12s}{'GM':>7s}{'at rad/s':>9s}{'PM deg':>7s}{'at rad/s':>9s}{'DM s':>7s}"
                  f"{'peak|S|':>8s}{'max|pole|':>10s}  verdict", highlight=False)
    for m in report.loops:
        verdict = "stable" if m.stable else f"[bold red]{m.verdict.upper()}[/]"
        if m.margins_defined:
            figures = (f"{m.gain_margin:7.3g}{m.phase_crossover_rad_s:9.3g}{m.phase_margin_deg:7.3g}"
                       f"{m.gain_crossover_rad_s:9.3g}{m.delay_margin_s:7.2g}{m.peak_sensitivity:8.3g}")
        else:  # of an unstable or marginal loop these are not margins
            figures = f"{'—':>7s}{'—':>9s}{'—':>7s}{'—':>9s}{'—':>7s}{'—':>8s}"
        console.print(f"{m.name:12s}{figures}{m.max_pole:10.6f}  {verdict}", highlight=False)
    console.print(NOTE)
    for m in report.loops:
        console.print(f"  {m.name}: {m.what}")
        if not m.margins_defined:
            console.print(f"    {m.verdict}: margins are not defined; its modes on or outside the unit circle: "
                          + "; ".join(f"|z| = {mode['abs_z']:.8f} at {mode['rad_s']:.3g} rad/s "
                                      f"(grows {mode['growth_per_s']:.3g} /s)" for mode in m.modes)
                          + (f"; the loop gain scaled by less than {m.restoring_gain:.3g} is stable"
                             if m.restoring_gain is not None else ""), highlight=False)
    for d in report.dynamics:
        slowest = "never settles" if not math.isfinite(d.slowest_s) else f"slowest time constant {d.slowest_s:.3g} s"
        flag = {"slow": f" (longer than {report.settle})", "marginal": " (on the unit circle)",
                "unstable": " (outside the unit circle)"}.get(d.verdict, "")
        console.print(f"  {d.name}: {d.what}; max |pole| {d.max_pole:.9f}, {slowest}: "
                      f"{d.verdict.upper() if d.verdict != 'settles' else 'settles'}{flag}", highlight=False)
    if report.mismatch is not None:
        mm = report.mismatch
        low = f"{mm.low:+d}" + (" (as far as searched)" if mm.low_bounded else "")
        high = f"{mm.high:+d}" + (" (as far as searched)" if mm.high_bounded else "")
        peaks = ", ".join(f"{s:.3g} at {d:+d}" for d, s in mm.peak_sensitivity.items())
        here = "" if mm.configured == 0 else (f"; this config's is {mm.configured:+d} ("
                                               f"{'inside' if mm.configured_inside else 'OUTSIDE'})")
        past = "; ".join(f"at {d:+d} it grows {g:.3g} /s" for d, g in mm.beyond.items())
        none = " - no mismatch at all" if mm.low == mm.high == 0 else ""
        console.print(f"  delay mismatch: the {mm.name} loop stays stable while the real round trip is the "
                      f"model's plus delta ticks, delta in [{low}, {high}]{none}; peak |S| {peaks}{here}"
                      + (f"; {past}" if past else ""), highlight=False)
    if report.adaptive is not None:
        choices = report.adaptive
        console.print(f"  adaptive regulator: round trips from {choices.shortest} to {choices.longest} ticks; the "
                      f"loops are stable for {choices.stable}", highlight=False)
    if report.not_analysed:
        console.print(f"  not analysed: {report.not_analysed}")
    kpm, kdm = report.eq11
    console.print(f"eq. 11 for N_s = {report.ns:g}, L = {report.round_trip_ticks * report.T:g} s: "
                  f"kPM = {kpm:.4g}, kDM = {kdm:.4g}  (--set master.asp.kpm={kpm:.4g} --set master.asp.kdm={kdm:.4g})")


def warn_unstable(console: Any, report: Report) -> None:
    """One warning line for each unstable loop: its largest pole, its growth, |L| at -180 deg."""
    for m in report.unstable:
        console.print(f"[bold red]WARNING[/]: the {m.name} loop is unstable for this config's gains and delay "
                      f"(largest closed-loop pole |z| = {m.max_pole:.6f}: it grows "
                      f"{math.log(m.max_pole) / report.T:.3g} /s; |L| = {1 / m.gain_margin:.3g} at -180 deg)")
