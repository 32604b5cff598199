"""`telemu plot`: PNG figures of a run in the manner of the paper's figures 9-12.

- tracking.png: (a) reference against slave with the delay visible, (b) a zoom;
- errors.png: transparency, tracking and MTC errors;
- network.png: per-packet delay of both directions, and the regulators' occupancy;
- lateness.png (real-time runs): master and slave tick lateness, and netem's release lateness.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from common import recording as rec  # noqa: E402
from netem.link import RELEASED  # noqa: E402
from telemu.metrics import error_series  # noqa: E402
from telemu.report import run_config  # noqa: E402


def _zoom_window(t: np.ndarray, r: np.ndarray, delay_s: float) -> tuple[float, float]:
    """Around the first change of the reference, wide enough to show the delay."""
    moving = np.nonzero(np.abs(np.diff(r)) > 0)[0]
    t0 = t[moving[0]] if len(moving) else t[0]
    span = max(4 * delay_s, 2.0)
    return t0 - 0.25 * span, t0 + span


def plot_run(run_dir: Path, zoom: tuple[float, float] | None = None) -> list[Path]:
    config = run_config(run_dir)
    master = rec.read_columns(run_dir / rec.MASTER_CSV)
    slave = rec.read_columns(run_dir / rec.SLAVE_CSV)
    errors = error_series(config, master, slave)
    n = min(len(master["r"]), len(slave["theta_act"]))
    t = slave["t"][:n]
    L = config.control_ticks
    delay_s = L * config.T
    r = master["r"][:n]
    r_delayed = np.concatenate([np.full(L, r[0]), r[:n - L]])
    ideal = errors["ideal"]
    ideal_delayed = np.concatenate([np.full(L, ideal[0]), ideal[:n - L]])
    title = f"{config.master.configuration} — {config.description or run_dir.name}"
    out = []

    fig, axes = plt.subplots(2, 1, figsize=(10, 7.5))
    window = zoom or _zoom_window(t, r, delay_s)
    for ax, label in zip(axes, ("(a)", "(b) zoom")):
        ax.plot(t, r, color="0.6", lw=1.0, label="r (master reference)")
        ax.plot(t, r_delayed, color="0.6", lw=1.0, ls="--", label=f"r delayed by L_c = {delay_s:g} s")
        ax.plot(t, ideal_delayed, color="tab:green", lw=1.0, ls=":", label="ideal closed loop, delayed")
        ax.plot(t, slave["theta_model"][:n], color="tab:orange", lw=1.0, label="θ slave model")
        ax.plot(t, slave["theta_act"][:n], color="tab:blue", lw=1.2, label="θ slave actual")
        ax.set_ylabel("angle (rad)")
        ax.set_title(f"{label} {title}", fontsize=10, loc="left")
        ax.grid(alpha=0.3)
    axes[1].set_xlim(*window)
    inside = (t >= window[0]) & (t <= window[1])
    if inside.any():
        shown = np.concatenate([r[inside], r_delayed[inside], slave["theta_act"][:n][inside]])
        pad = 0.05 * max(float(np.ptp(shown)), 1e-9)
        axes[1].set_ylim(float(shown.min()) - pad, float(shown.max()) + pad)
    axes[1].set_xlabel("time (s)")
    axes[0].legend(fontsize=8, loc="best")
    out.append(_save(fig, run_dir / "tracking.png"))

    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    te = errors["k"] * config.T
    for ax, name, label in zip(axes, ("transparency", "tracking", "mtc"),
                               ("θ_act − θ_ideal(k−L_c)", "θ_act − r(k−L_c)", "θ_act − θ_model")):
        e = errors[name]
        rms = float(np.sqrt(np.mean(e * e))) if len(e) else 0.0
        ax.plot(te, e, lw=0.8)
        ax.set_ylabel("rad")
        ax.set_title(f"{name}: {label}   RMS {rms:.3e} rad", fontsize=10, loc="left")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title, fontsize=10)
    out.append(_save(fig, run_dir / "errors.png"))

    fig, axes = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    fates = rec.read_columns(run_dir / rec.NETEM_CSV)
    if len(fates.get("direction", ())):
        for direction, color in (("master_to_slave", "tab:blue"), ("slave_to_master", "tab:red")):
            sel = fates["direction"] == direction
            ok = sel & np.isin(fates["outcome"], RELEASED)
            lost = sel & np.isin(fates["outcome"], ("lost", "dropped"))
            axes[0].plot(fates["arrival_ns"][ok] / 1e9,
                         (fates["released_ns"][ok] - fates["arrival_ns"][ok]) / 1e6,
                         ".", ms=1.0, color=color, alpha=0.5, label=f"{direction} delay")
            if lost.any():
                axes[0].plot(fates["arrival_ns"][lost] / 1e9, np.zeros(int(lost.sum())), "x",
                             ms=3, color=color, label=f"{direction} lost")
    axes[0].axhline(config.regulator.control_delay_ms, color="k", lw=0.8, ls="--",
                    label="regulated delay")
    axes[0].set_ylabel("network delay (ms)")
    axes[0].set_title("per-packet delay (netem fates)", fontsize=10, loc="left")
    axes[0].legend(fontsize=8, markerscale=5, loc="upper right")
    axes[0].grid(alpha=0.3)
    axes[1].plot(slave["t"], slave["occupancy"], lw=0.8, label="slave regulator (u)")
    axes[1].plot(master["t"], master["occupancy"], lw=0.8, label="master regulator (feedback)")
    under = np.concatenate([np.nonzero(np.diff(slave["underruns"]) > 0)[0]])
    if len(under):
        axes[1].plot(slave["t"][under], np.zeros(len(under)), "|", color="tab:red", label="slave underrun")
    axes[1].set_ylabel("samples buffered")
    axes[1].set_xlabel("time (s)")
    axes[1].set_title("delay regulator occupancy", fontsize=10, loc="left")
    axes[1].legend(fontsize=8, loc="upper right")
    axes[1].grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    out.append(_save(fig, run_dir / "network.png"))
    if "lateness_us" in slave:
        out.append(_lateness_figure(run_dir, master, slave, fates, title))
    return out


def _lateness_figure(run_dir: Path, master, slave, fates, title: str) -> Path:
    fig, axes = plt.subplots(2, 1, figsize=(10, 7))
    series = [("master tick", master["t"], master["lateness_us"]),
              ("slave tick", slave["t"], slave["lateness_us"])]
    if len(fates.get("outcome", ())):
        ok = np.isin(fates["outcome"], RELEASED)
        series.append(("netem release", fates["released_ns"][ok] / 1e9,
                       (fates["released_ns"][ok] - fates["scheduled_ns"][ok]) / 1e3))
    for label, t, late in series:
        axes[0].plot(t, np.maximum(late, 0.1), ".", ms=1.0, alpha=0.5, label=label)
        p50, p99 = np.percentile(late, [50, 99])
        values = np.sort(np.maximum(late, 0.1))
        axes[1].plot(values, 1.0 - np.arange(len(values)) / len(values),
                     label=f"{label}: p50 {p50:.0f} µs, p99 {p99:.0f} µs")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("lateness (µs)")
    axes[0].set_xlabel("time (s)")
    axes[0].set_title("lateness against the deadline (log scale)", fontsize=10, loc="left")
    axes[0].legend(fontsize=8, markerscale=5, loc="upper right")
    axes[1].set_xscale("log")
    axes[1].set_yscale("log")
    axes[1].set_xlabel("lateness (µs)")
    axes[1].set_ylabel("fraction later than")
    axes[1].set_title("tail of the lateness distribution", fontsize=10, loc="left")
    axes[1].legend(fontsize=8, loc="lower left")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(title, fontsize=10)
    return _save(fig, run_dir / "lateness.png")


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
