"""`telemu plot`: PNG figures of a run in the manner of the paper's figures 9-12.

- tracking.png: (a) the reference against the slave, with the delay visible and the master's
  estimate x̂; (b) a zoom;
- errors.png: transparency, tracking and MTC errors;
- network.png: per-packet delay of both directions, and the regulators' occupancy;
- lateness.png (real-time runs): master and slave tick lateness, and netem's release lateness;
- contact.png (a slave with a wall): the arm at the wall, the wall's torque, the penetration.

Lines that coincide (under P1 the slave model, the arm and the delayed ideal loop agree to
1e-13 rad) are drawn in distinct dashes, and their legend entries say how close they are.
A run too short to have a measured window is drawn as far as it goes, and says so.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from telemu.common import recording as rec
from telemu.metrics import control_delays, delayed, error_series, measured_from, scheduled_delays
from telemu.netem.link import RELEASED
from telemu.report import run_config

LOG_FLOOR_US = 0.1
"""On log axes, a lateness of 0 is drawn here."""
COINCIDE_RAD = 1e-6


def _zoom_window(t: np.ndarray, r: np.ndarray, delay_s: float) -> tuple[float, float]:
    """Around the first change of the reference, wide enough to show the delay."""
    moving = np.nonzero(np.abs(np.diff(r)) > 0)[0]
    t0 = t[moving[0]] if len(moving) else t[0]
    span = max(4 * delay_s, 2.0)
    return t0 - 0.25 * span, t0 + span


MAX_BINS = 4000
"""A line or cloud of more points than 2 x this is drawn thinned: per bin its lowest and highest
point, so every excursion still shows (a figure is ~1100 pixels wide) and an hour's run
plots in bounded memory."""


def thin(x: np.ndarray, y: np.ndarray, bins: int = MAX_BINS) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) with, in each of `bins` equal runs of points, only the lowest and the highest y."""
    n = min(len(x), len(y))
    if n <= 2 * bins:
        return x[:n], y[:n]
    size = -(-n // bins)
    whole = (n // size) * size
    rows = np.asarray(y[:whole], dtype=float).reshape(-1, size)
    start = np.arange(0, whole, size)
    keep = [start + np.nanargmin(rows, axis=1), start + np.nanargmax(rows, axis=1)]
    if whole < n:
        tail = np.asarray(y[whole:n], dtype=float)
        keep.append(np.array([whole + int(np.nanargmin(tail)), whole + int(np.nanargmax(tail))]))
    index = np.unique(np.concatenate(keep))
    return x[index], y[index]


def _agreement(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b))) if len(a) else 0.0


def _same_as(other: str, gap: float) -> str:
    """A legend's note that a line lies on another, and how closely."""
    if gap >= COINCIDE_RAD:
        return ""
    return f" (= {other}, exactly)" if gap == 0 else f" (= {other} within {gap:.0e} rad)"


def _adaptive_record(run_dir: Path) -> dict | None:
    """summary.json's record of the adaptive regulator's switches, if the run has one."""
    try:
        record = rec.read_json(run_dir / rec.SUMMARY_JSON).get("adaptive")
    except rec.BadRunFile:
        return None
    return record if isinstance(record, dict) and isinstance(record.get("slave"), dict) else None


def plot_run(run_dir: Path, zoom: tuple[float, float] | None = None) -> list[Path]:
    config = run_config(run_dir)
    # Only the columns drawn: an hour's run has 25 columns of 3.6 million rows.
    master = rec.read_some(rec.run_file(run_dir, rec.MASTER), ("t", "r", "theta_hat", "occupancy", "state"),
                           (rec.LATENESS_COLUMN,))
    slave = rec.read_some(rec.run_file(run_dir, rec.SLAVE),
                          ("t", "theta_model", "theta_act", "occupancy", "underruns", "state"), (rec.LATENESS_COLUMN,))
    fates = rec.read_columns(rec.run_file(run_dir, rec.NETEM),
                             ("direction", "outcome", "arrival_ns", "scheduled_ns", "released_ns"))
    n = min(len(master["r"]), len(slave["theta_act"]))
    if n == 0:
        raise rec.BadRunFile(f"{run_dir} has no ticks to plot")
    adaptive = _adaptive_record(run_dir)
    delays = control_delays(config, adaptive, n)
    errors = error_series(config, master, slave, delays)
    t = slave["t"][:n]
    L = config.control_ticks
    delay_s = L * config.T
    r = master["r"][:n]
    theta_model, theta_act, theta_hat = slave["theta_model"][:n], slave["theta_act"][:n], master["theta_hat"][:n]

    def by_lc(x: np.ndarray) -> np.ndarray:
        """x(k - L_c), L_c as it was at each tick."""
        return delayed(x, 0, n, L, delays)

    lc_label = f"L_c = {delay_s:g} s" if delays is None else "L_c(t), adaptive"
    switch_times = ([s["applied"] * config.T for s in adaptive["slave"]["switches"]]
                    if adaptive is not None else [])

    def mark_switches(ax) -> None:
        for at in switch_times:
            ax.axvline(at, color="k", lw=0.6, ls=":", alpha=0.6)

    ideal_delayed = by_lc(errors["ideal"])
    title = f"{config.master.configuration} — {config.description or run_dir.name}"
    short = n <= measured_from(config)
    note = (f"the run ({n * config.T:g} s) is shorter than L_c + settle = "
            f"{measured_from(config) * config.T:g} s: no errors are measured") if short else ""
    out = []

    model_vs_ideal = _agreement(theta_model, ideal_delayed)
    act_vs_model = _agreement(theta_act, theta_model)
    fig, axes = plt.subplots(2, 1, figsize=(10, 8))
    window = zoom or _zoom_window(t, r, delay_s)
    inside = (t >= window[0]) & (t <= window[1])
    for ax, label in zip(axes, ("(a)", "(b) zoom"), strict=True):
        sel = inside if label.startswith("(b)") else slice(None)

        def line(y, ax=ax, sel=sel, **style):
            ax.plot(*thin(t[sel], y[sel]), **style)

        line(r, color="0.6", lw=1.0, label="r, the master's reference")
        line(by_lc(r), color="0.6", lw=1.0, ls="--", label=f"r delayed by {lc_label}")
        line(theta_hat, color="tab:purple", lw=1.0, ls="-.", label="x̂, the master's estimate of the slave model")
        line(ideal_delayed, color="tab:green", lw=2.4, alpha=0.5, label="ideal closed loop, delayed by L_c")
        mark_switches(ax)
        line(theta_model, color="tab:orange", lw=1.2, ls=(0, (6, 3)),
             label="θ slave model" + _same_as("ideal", model_vs_ideal))
        line(theta_act, color="tab:blue", lw=1.0, ls=(0, (1, 2)) if act_vs_model < COINCIDE_RAD else "-",
             label="θ slave actual" + _same_as("model", act_vs_model))
        ax.set_ylabel("angle (rad)")
        ax.set_xlabel("time (s)")
        ax.set_title(f"{label} {title}" + (" (dotted: switches of L)" if switch_times else ""),
                     fontsize=10, loc="left")
        ax.grid(alpha=0.3)
    axes[1].set_xlim(*window)
    if inside.any():
        shown = np.concatenate([r[inside], theta_act[inside], theta_hat[inside]])
        pad = 0.05 * max(float(np.ptp(shown)), 1e-9)
        axes[1].set_ylim(float(shown.min()) - pad, float(shown.max()) + pad)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=3, fontsize=8,
               frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    out.append(_save(fig, run_dir / "tracking.png", layout=False))

    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    te = errors["k"] * config.T
    for ax, name, label in zip(axes, ("transparency", "tracking", "mtc"),
                               ("θ_act − θ_ideal(k−L_c)", "θ_act − r(k−L_c)", "θ_act − θ_model"), strict=True):
        e = errors[name]
        rms = f"RMS {float(np.sqrt(np.mean(e * e))):.3e} rad" if len(e) else "not measured"
        ax.plot(*thin(te, e), lw=0.8)
        mark_switches(ax)
        ax.set_ylabel("rad")
        ax.set_xlabel("time (s)")
        ax.set_title(f"{name}: {label}   {rms}", fontsize=10, loc="left")
        ax.grid(alpha=0.3)
        if short:
            ax.text(0.5, 0.5, note, transform=ax.transAxes, ha="center", va="center", fontsize=9)
    axes[-1].set_xlim(0, max(n * config.T, 1e-3))
    fig.suptitle(title, fontsize=10)
    out.append(_save(fig, run_dir / "errors.png"))

    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    if len(fates.get("direction", ())):
        for direction, color in (("master_to_slave", "tab:blue"), ("slave_to_master", "tab:red")):
            sel = fates["direction"] == direction
            ok = sel & np.isin(fates["outcome"], RELEASED)
            lost = sel & np.isin(fates["outcome"], ("lost", "dropped"))
            axes[0].plot(*thin(fates["arrival_ns"][ok] / 1e9,
                               (fates["released_ns"][ok] - fates["arrival_ns"][ok]) / 1e6),
                         ".", ms=1.0, color=color, alpha=0.5, label=f"{direction} delay")
            if lost.any():
                axes[0].plot(*thin(fates["arrival_ns"][lost] / 1e9, np.zeros(int(lost.sum()))), "x",
                             ms=3, color=color, label=f"{direction} lost (at 0)")
    if adaptive is None:
        axes[0].axhline(config.regulator.control_delay_ms, color="k", lw=0.8, ls="--",
                        label=f"regulated delay, {config.regulator.control_delay_ms:g} ms")
    else:
        feedback = scheduled_delays(config.feedback_ticks, adaptive["master"].get("switches", []), n)
        axes[0].plot(*thin(t, delays * config.run.tick_ms), color="tab:blue", lw=1.2, drawstyle="steps-post",
                     label="L_c, adaptive")
        axes[0].plot(*thin(t, feedback * config.run.tick_ms), color="tab:red", lw=1.2, ls="--",
                     drawstyle="steps-post", label="L_f, adaptive")
        for ax in axes:
            mark_switches(ax)
    axes[0].set_ylabel("network delay (ms)")
    axes[0].set_title("per-packet delay (netem fates)", fontsize=10, loc="left")
    axes[1].plot(*thin(slave["t"], slave["occupancy"]), lw=0.8, label="slave regulator (u)")
    axes[1].plot(*thin(master["t"], master["occupancy"]), lw=0.8, label="master regulator (feedback)")
    under = np.nonzero(np.diff(slave["underruns"]) > 0)[0]
    if len(under):
        axes[1].plot(*thin(slave["t"][under], np.zeros(len(under))), "|", color="tab:red", label="slave underrun")
    axes[1].set_ylabel("samples buffered")
    axes[1].set_title("delay regulator occupancy", fontsize=10, loc="left")
    for ax in axes:
        ax.set_xlabel("time (s)")
        ax.tick_params(labelbottom=True)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, markerscale=5, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.suptitle(title, fontsize=10)
    out.append(_save(fig, run_dir / "network.png"))
    if "lateness_us" in slave:
        out.append(_lateness_figure(run_dir, master, slave, fates, title))
    if config.slave.wall is not None:
        out.append(_contact_figure(run_dir, config, master, title))
    # Every figure drawn before any is written: a run file that fails to read, or to draw,
    # leaves the run directory as it was.
    for path, png in out:
        rec.write_atomic(path, png)
    return [path for path, _ in out]


def _lateness_figure(run_dir: Path, master, slave, fates, title: str) -> tuple[Path, bytes]:
    fig, axes = plt.subplots(2, 1, figsize=(11, 7))
    series = [("master tick", master["t"], master["lateness_us"]),
              ("slave tick", slave["t"], slave["lateness_us"])]
    if len(fates.get("outcome", ())):
        ok = np.isin(fates["outcome"], RELEASED)
        series.append(("netem release", fates["released_ns"][ok] / 1e9,
                       (fates["released_ns"][ok] - fates["scheduled_ns"][ok]) / 1e3))
    for label, t, late in series:
        if not len(late):
            continue
        axes[0].plot(*thin(t, np.maximum(late, LOG_FLOOR_US)), ".", ms=1.0, alpha=0.5, label=label)
        p50, p99 = np.percentile(late, [50, 99])
        values = np.sort(np.maximum(late, LOG_FLOOR_US))
        # The tail's CCDF at log-spaced ranks from the top: every point of the tail, few of the bulk.
        ranks = np.unique(np.concatenate([np.arange(min(len(values), MAX_BINS)),
                                          np.geomspace(1, len(values), MAX_BINS).astype(int) - 1]))
        ranks = ranks[ranks < len(values)]
        at = len(values) - 1 - ranks
        axes[1].plot(values[at], 1.0 - at / len(values), label=f"{label}: p50 {p50:.0f} µs, p99 {p99:.0f} µs")
    axes[0].set_yscale("log")
    axes[0].set_ylabel(f"lateness (µs; 0 drawn at {LOG_FLOOR_US:g})")
    axes[0].set_xlabel("time (s)")
    axes[0].set_title("lateness against the deadline (log scale)", fontsize=10, loc="left")
    axes[1].set_xscale("log")
    axes[1].set_yscale("log")
    axes[1].set_xlabel(f"lateness (µs; 0 drawn at {LOG_FLOOR_US:g})")
    axes[1].set_ylabel("fraction later than")
    axes[1].set_title("tail of the lateness distribution", fontsize=10, loc="left")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, markerscale=5, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.suptitle(title, fontsize=10)
    return _save(fig, run_dir / "lateness.png")


def _contact_figure(run_dir: Path, config, master, title: str) -> tuple[Path, bytes]:
    """The arm at its wall: the angle against the reference and the wall, the wall's torque, the
    penetration (docs/contact.md)."""
    slave = rec.read_some(rec.run_file(run_dir, rec.SLAVE), ("t", "theta_act", "contact_Nm", "penetration_rad"))
    wall = config.slave.wall
    t = slave["t"]
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    axes[0].plot(*thin(master["t"], master["r"]), lw=0.8, color="0.5", label="r (master)")
    axes[0].plot(*thin(t, slave["theta_act"]), lw=0.9, label="θ_act")
    axes[0].axhline(wall.position_rad, color="k", lw=0.8, ls="--", label=f"wall, {wall.position_rad:g} rad")
    axes[0].set_ylabel("rad")
    axes[1].plot(*thin(t, slave["contact_Nm"]), lw=0.8, color="tab:red")
    axes[1].set_ylabel("wall torque (N m)")
    axes[2].plot(*thin(t, slave["penetration_rad"] * 1e3), lw=0.8, color="tab:purple")
    axes[2].set_ylabel("penetration (mrad)")
    for ax, what in zip(axes, ("the arm and its wall", "the wall's torque on the arm", "penetration"),
                        strict=True):
        ax.set_title(what, fontsize=10, loc="left")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    fig.suptitle(title, fontsize=10)
    return _save(fig, run_dir / "contact.png")


def _save(fig, path: Path, layout: bool = True) -> tuple[Path, bytes]:
    """The figure as `path`'s PNG, to be written once every figure is drawn."""
    if layout:
        fig.tight_layout()
    return path, rec.figure_png(fig)
