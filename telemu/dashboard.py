"""The live dashboard of `telemu run` (docs/realtime.md): what the telemetry says, in 80x24.

`Board` holds the newest telemetry of each process and a short history of
the angles; `render` turns it into a rich renderable; `plain_line` into
one line for logs and pipes. Neither touches a process or a socket.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from rich.console import Group
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

SPARK = "▁▂▃▄▅▆▇█"
HISTORY = 16
RATE_WINDOW = 16
"""Telemetry datagrams (about a second's worth) over which tick rates are measured."""
DIRECTIONS = (("master_to_slave", "m→s", "slave"), ("slave_to_master", "s→m", "master"))


@dataclass
class Board:
    title: str
    configuration: str
    duration_s: float
    processes: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Newest telemetry per process: master, slave, netem."""
    rates: dict[str, float] = field(default_factory=dict)
    """Ticks per second, from successive telemetry."""
    history: dict[str, deque] = field(default_factory=lambda: {
        name: deque(maxlen=HISTORY) for name in ("r", "theta_hat", "theta_model", "theta_act")})
    _ticks_seen: dict[str, deque] = field(default_factory=dict)
    """(arrival time, tick) of each process's recent telemetry, for its tick rate."""
    operator: float | None = None
    """r set at the keyboard, or None while the preset's reference runs."""
    keys: str = ""
    """The key help line, when keys are read."""
    control: str = ""
    """netem's live control address, for `telemu ctl`."""

    def update(self, message: dict[str, Any], now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        name = message.get("p")
        if name not in ("master", "slave", "netem") or "event" in message:
            return
        self.processes[name] = message
        if "k" in message:
            # Over about a second of telemetry, so one late datagram does not swing it.
            seen = self._ticks_seen.setdefault(name, deque(maxlen=RATE_WINDOW))
            seen.append((now, message["k"]))
            (t_first, k_first), (t_last, k_last) = seen[0], seen[-1]
            if t_last > t_first:
                self.rates[name] = (k_last - k_first) / (t_last - t_first)
        m, s = self.processes.get("master", {}), self.processes.get("slave", {})
        source = {"r": m, "theta_hat": m, "theta_model": s, "theta_act": s}
        if name in ("master", "slave"):
            for key, values in self.history.items():
                if source[key] is message and key in message:
                    values.append(message[key])

    @property
    def elapsed_s(self) -> float:
        return max([0.0] + [p.get("t", 0.0) for p in self.processes.values()])


def _num(value: Any, fmt: str = "+.3f") -> str:
    """A number as text, or a dash for anything else (absent, NaN, inf, the wrong type)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return "—"
    if fmt.endswith("d") and not isinstance(value, int):
        return "—"
    return format(value, fmt)


def _spark(values: deque) -> str:
    values = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    if len(values) < 2:
        return ""
    lo, hi = min(values), max(values)
    span = hi - lo or 1.0
    return "".join(SPARK[min(len(SPARK) - 1, int((v - lo) / span * len(SPARK)))] for v in values)


def render(board: Board) -> Group:
    m = board.processes.get("master", {})
    s = board.processes.get("slave", {})
    n = board.processes.get("netem", {})
    links = n.get("links", {})

    head = Text.assemble((" telemu ", "bold reverse"), " ", (board.configuration, "bold"),
                         f"  t {board.elapsed_s:5.1f} / {board.duration_s:g} s  ", board.title,
                         no_wrap=True, overflow="ellipsis")
    head.append("\n netem seeds  " + "   ".join(
        f"{label} {links.get(d, {}).get('seed', '—')}" for d, label, _ in DIRECTIONS)
        + (f"   control {board.control}" if board.control else ""), style="dim")

    procs = Table(box=None, pad_edge=False, expand=True, show_edge=False)
    for col, just in (("process", "left"), ("rate Hz", "right"), ("p99 µs", "right"),
                      ("overruns", "right"), ("state", "left")):
        procs.add_column(col, justify=just)
    for name in ("master", "slave"):
        p = board.processes.get(name, {})
        state = p.get("state", "starting")
        style = {"RUNNING": "green", "DEGRADED": "yellow", "SAFE_HOLD": "red"}.get(state, "dim")
        procs.add_row(name, _num(board.rates.get(name), ".0f"), _num(p.get("late_p99_us"), ".0f"),
                      _num(p.get("overruns"), "d"), Text(state, style=style))
    procs.add_row("netem", "—", _num(n.get("release_p99_us"), ".0f"),
                  f"early {_num(n.get('early'), 'd')}", "RUNNING" if n else "starting")

    angles = Table(box=None, pad_edge=False, show_edge=False)
    angles.add_column("angle (rad)")
    angles.add_column("now", justify="right")
    angles.add_column("trend")
    for key, label, src in (("r", "r", m), ("theta_hat", "x̂", m), ("theta_model", "θ_model", s),
                            ("theta_act", "θ_act", s)):
        angles.add_row(label, _num(src.get(key)), _spark(board.history[key]))

    currents = Table(box=None, pad_edge=False, show_edge=False)
    currents.add_column("drive")
    currents.add_column("now", justify="right")
    currents.add_row("u (A)", _num(m.get("u")))
    currents.add_row("u_slv (A)", _num(s.get("u_slv")))
    currents.add_row("u_aux (A)", _num(s.get("u_aux")))
    currents.add_row("load (N m)", _num(s.get("load")))

    middle = Table.grid(expand=True)
    middle.add_column(ratio=3)
    middle.add_column(ratio=2)
    middle.add_row(Panel(angles, title="angles", padding=(0, 1)),
                   Panel(currents, title="currents", padding=(0, 1)))

    net = Table(box=None, pad_edge=False, expand=True, show_edge=False)
    for col in ("dir", "rate", "loss", "dup", "reord", "delay now/min/mean/max ms", "occ",
                "under", "late"):
        net.add_column(col, justify="left" if col == "dir" else "right")
    for d, label, receiver in DIRECTIONS:
        link = links.get(d, {})
        rx = board.processes.get(receiver, {})
        received = link.get("received", 0)
        loss = f"{100 * link.get('lost', 0) / received:.1f}%" if received else "—"
        reord = f"{100 * link.get('reordered', 0) / max(link.get('delivered', 0), 1):.0f}%"
        delay = (f"{_num(rx.get('delay_ms'), '.0f')}/{_num(link.get('min_delay_ms'), '.0f')}/"
                 f"{_num(link.get('mean_delay_ms'), '.0f')}/{_num(link.get('max_delay_ms'), '.0f')}"
                 if link.get("delivered") else "—")
        sender = board.processes.get("master" if receiver == "slave" else "slave", {})
        rate = board.rates.get("master" if receiver == "slave" else "slave")
        net.add_row(label, _num(rate, ".0f") if sender else "—", loss,
                    _num(rx.get("duplicates"), "d"), reord, delay, _num(rx.get("occupancy"), "d"),
                    _num(rx.get("underruns"), "d"), _num(rx.get("late"), "d"))

    parts = [head, Panel(procs, title="processes", padding=(0, 1)), middle,
             Panel(net, title="network and regulators", padding=(0, 1))]
    if board.keys:
        mode = ("reference: preset" if board.operator is None
                else f"reference: KEYBOARD r = {board.operator:+.2f} rad")
        parts.append(Text(f" {mode}   {board.keys}", no_wrap=True, overflow="ellipsis"))
    return Group(*parts)


def plain_line(board: Board) -> str:
    m = board.processes.get("master", {})
    s = board.processes.get("slave", {})
    links = board.processes.get("netem", {}).get("links", {})
    lost = "/".join(str(links.get(d, {}).get("lost", "-")) for d, _, _ in DIRECTIONS)
    return (f"t={board.elapsed_s:6.2f}s master={m.get('state', '-')} slave={s.get('state', '-')} "
            f"r={_num(m.get('r'))} x_hat={_num(m.get('theta_hat'))} "
            f"theta_model={_num(s.get('theta_model'))} theta_act={_num(s.get('theta_act'))} "
            f"u={_num(m.get('u'))} u_aux={_num(s.get('u_aux'))} lost={lost} "
            f"underruns={_num(s.get('underruns'), 'd')}/{_num(m.get('underruns'), 'd')} "
            f"p99_us={_num(m.get('late_p99_us'), '.0f')}/{_num(s.get('late_p99_us'), '.0f')}")
