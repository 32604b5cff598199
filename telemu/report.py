"""`telemu report`: a run's metrics, recomputed from its CSVs, with its counts."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

from telemu.common import recording as rec
from telemu.common.directions import LABEL
from telemu.config import load_config
from telemu.metrics import MASTER_COLUMNS, control_delays, slave_columns, trajectory_metrics


class StdoutConsole(Console):
    """rich's Console on stdout, except that a closed pipe (`telemu sim | head`) raises
    BrokenPipeError for the command to end quietly with 141, as Unix tools do, not rich's exit 1."""

    def on_broken_pipe(self) -> None:
        raise BrokenPipeError


def load_summary(run_dir: Path) -> dict[str, Any]:
    """The trajectory metrics recomputed from the run's CSVs, merged over summary.json.

    Recomputing means a run cut short (no summary.json) still gets a report.
    """
    config = run_config(run_dir)
    summary_path = run_dir / rec.SUMMARY_JSON
    try:
        summary = rec.read_json(summary_path) if summary_path.is_file() else {}
    except rec.BadRunFile:
        summary = {}  # recomputed below from the CSVs, as for a run cut short
    master = rec.read_columns(rec.run_file(run_dir, rec.MASTER), MASTER_COLUMNS)
    slave = rec.read_columns(rec.run_file(run_dir, rec.SLAVE), slave_columns(config))
    n = min(len(master["r"]), len(slave["theta_act"]))
    summary.update(trajectory_metrics(config, master, slave,
                                      delays=control_delays(config, summary.get("adaptive"), n)))
    summary.setdefault("configuration", config.master.configuration)
    return summary


def run_config(run_dir: Path):
    """The config a run directory was made with; one clear error if it is not a run directory."""
    for path in (run_dir / rec.CONFIG_TOML, rec.run_file(run_dir, rec.MASTER), rec.run_file(run_dir, rec.SLAVE)):
        if not path.is_file():
            raise rec.NotARunDirectory(f"{run_dir} is not a run directory (it has no {path.name})")
    return load_config(run_dir / rec.CONFIG_TOML)


COUNTS = ("sent", "received", "lost", "reordered", "duplicates", "underruns", "late", "rescued",
          "stale", "max_occupancy")
LEGEND = ("received: accepted from the peer, never more than sent (forged or replayed ones are "
          "rejected) · underruns: ticks whose sample was missing, the last value held · late: "
          "samples that came after their tick · rescued: samples on time only because a later "
          "datagram carried them (each carries 32) · stale: extra copies of samples already "
          "played, so many more than sent")
"""What the less obvious counts of the summary table mean, printed under it."""


def print_summary(summary: dict[str, Any], title: str = "", console: Console | None = None) -> None:
    console = console or StdoutConsole()
    errors = Table(title=title or None, title_justify="left")
    errors.add_column("error (after settle)")
    errors.add_column("RMS", justify="right")
    errors.add_column("max", justify="right")
    for name, label in (("transparency", "transparency  θ_act − θ_ideal(k−L_c)"),
                        ("tracking", "tracking      θ_act − r(k−L_c)"),
                        ("mtc", "MTC           θ_act − θ_model")):
        errors.add_row(label, _rad(summary[f"{name}_rms_rad"]), _rad(summary[f"{name}_max_rad"]))
    console.print(errors)
    if not summary.get("measured_ticks"):
        console.print(f"not measured: the run is shorter than L_c + settle = "
                      f"{summary.get('measured_from_s', 0):.2f} s, where the errors start to count")

    directions = summary.get("directions", {})
    if directions:
        net = Table()
        net.add_column("count")
        names = list(directions)
        for d in names:
            net.add_column(LABEL.get(d, d), justify="right")
        for key in COUNTS:
            net.add_row(key, *(str(directions[d].get(key, "")) for d in names))
        net.add_row("rejected (by reason: summary.json)",
                    *(str(sum(directions[d].get("rejected", {}).values())) for d in names))
        if all("duplicated" in directions[d] for d in names):
            net.add_row("netem copies/corrupted/dropped", *(
                "{duplicated}/{corrupted}/{dropped}".format(**directions[d]) for d in names))
        if all("delay_ms" in directions[d] for d in names):
            net.add_row("netem delay min/mean/max ms",
                        *("{min:.0f}/{mean:.0f}/{max:.0f}".format(**directions[d]["delay_ms"])
                          for d in names))
        console.print(net)
        console.print(LEGEND, style="dim")
    states = (f"slave SAFE_HOLD ticks: {summary.get('slave_safe_hold_ticks', 0)}   "
              f"master DEGRADED ticks: {summary.get('master_degraded_ticks', 0)}")
    lateness = summary.get("lateness_us")
    if lateness:
        states += "".join(f"\n{p} tick lateness p50 {v['p50']:.0f} µs, p99 {v['p99']:.0f} µs, "
                          f"max {v['max']:.0f} µs" for p, v in lateness.items())
    loops = summary.get("loops")
    if loops:
        states += "\nloops: " + escape(", ".join(f"{p} {loop_of(v)}" for p, v in loops.items()))
    clocks = summary.get("clock_offset")
    if clocks and "offset_ms" in clocks:
        applied = f" (told {clocks['applied_ms']:+g} ms)" if "applied_ms" in clocks else ""
        states += (f"\nclock offset, slave minus master: {clocks['offset_ms']:+.3f} +- "
                   f"{clocks['uncertainty_ms']:.3f} ms{applied}; within +-{clocks['bound_ms']:.0f} ms "
                   "if the paths' floors differ")
        if clocks.get("netem"):
            states += (f"\nnetem's clock minus the master's: {clocks['netem']['offset_ms']:+.3f} +- "
                       f"{clocks['netem']['uncertainty_ms']:.3f} ms")
        if clocks.get("warning"):
            states += f"\nWARNING: {escape(clocks['warning'])}"
    contact = summary.get("contact")
    if contact:
        states += "\n" + contact_line(contact)
    console.print(states)


def contact_line(c: dict[str, Any]) -> str:
    """The contact metrics in one line (docs/contact.md)."""
    if not c.get("contacts"):
        return "contact: the arm never touched the wall"
    on_wall = f"on the wall from {c['on_wall_from_s']:.3f} s" if c.get("on_wall_from_s") is not None \
        else "off the wall at the end"
    return (f"contact: {c['contacts']} touch(es), {c['bounces']} bounce(s), first at {c['first_contact_s']:.3f} s, "
            f"{on_wall}; torque peak {c['peak_Nm']:.2f} N m, RMS in contact {c['rms_in_contact_Nm']:.2f} N m; "
            f"deepest {c['max_penetration_rad'] * 1e3:.2f} mrad; work on the wall {c['energy_J']:.4f} J")


def loop_of(loop: dict[str, Any]) -> str:
    """A process's tick loop in a few words (docs/realtime.md): compiled, or Python and why."""
    if not loop.get("compiled"):
        return f"Python ({loop.get('python_because', '')})"
    # A run recorded when run.loop could be "checked" (the cores beside the loops) says so.
    compiled = "compiled, checked by the core" if loop.get("checked") else "compiled"
    if loop.get("python_because"):
        return f"{compiled}, then Python ({loop['python_because']})"
    return compiled


def print_comparison(run_dirs: list[Path], summaries: list[dict[str, Any]],
                     console: Console | None = None) -> None:
    """Several runs, one row each: the figures to compare controllers or networks by."""
    console = console or StdoutConsole()
    table = Table(title="telemu report (rad)", title_justify="left")
    for col in ("run", "config", "transparency RMS", "tracking RMS", "MTC max", "underruns m→s/s→m"):
        table.add_column(col, justify="left" if col in ("run", "config") else "right")
    for run_dir, s in zip(run_dirs, summaries, strict=True):
        d = s.get("directions", {})
        under = "/".join(str(d.get(k, {}).get("underruns", "—")) for k in ("master_to_slave", "slave_to_master"))
        table.add_row(run_dir.name, s.get("configuration", "?"), _rad(s["transparency_rms_rad"]),
                      _rad(s["tracking_rms_rad"]), _rad(s["mtc_max_rad"]), under)
    console.print(table)


def _rad(x: float | None) -> str:
    return f"{x:.3e} rad" if isinstance(x, (int, float)) else "not measured"
