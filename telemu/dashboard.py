"""The live dashboard of `telemu run` (docs/realtime.md): is teleoperation healthy, at a glance.

`Board` holds what the telemetry said: the newest message of each process,
a few seconds of the angles, and enough history for last-second rates. It
pairs the slave's theta_act(k) with the master's theta_ideal(k - L_c) and
r(k - L_c) (the slave reports on the ticks L_c after the master's), so the
errors the run directory will report are shown live, from those samples.
`render` draws it in 80x24 (wider terminals get longer trends);
`plain_line` is one line for logs and pipes. Neither touches a socket.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, TypeGuard

from rich.console import Group
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from telemu.common import clock_offset
from telemu.common.directions import DIRECTIONS, LABEL, RECEIVER, SENDER
from telemu.common.process import TELEMETRY_HZ

SPARK = "▁▂▃▄▅▆▇█"
HISTORY_S = 60.0
"""Seconds of angles kept; a trend shows the last `trend_seconds` of them."""
RATE_S = 1.0
"""The window of the last-second rates."""
SILENT_S = 1.0
"""A process not heard from for this long is reported silent."""
ANGLES = (("r", "r", "master"), ("r_delayed", "r(k−L_c)", "master"), ("theta_hat", "x̂", "master"),
          ("theta_model", "θ_model", "slave"), ("theta_act", "θ_act", "slave"))
DASH = "—"


def finite(value: Any) -> TypeGuard[float]:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _num(value: Any, fmt: str = "+.3f") -> str:
    """A number as text, or a dash for anything else (absent, NaN, inf, the wrong type)."""
    if not finite(value) or (fmt.endswith("d") and not isinstance(value, int)):
        return DASH
    return format(value, fmt)


@dataclass
class Board:
    title: str
    configuration: str
    duration_s: float
    control_ticks: int = 0
    """L_c, ticks (shown, and used to pair samples)."""
    feedback_ticks: int = 0
    tick_ms: float = 1.0
    settle_ticks: int = 0
    """Errors count from tick L_c + settle_ticks, as in summary.json."""
    processes: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Newest telemetry per process: master, slave, netem."""
    heard: dict[str, float] = field(default_factory=dict)
    """When each process was last heard from (the launcher's clock, s)."""
    history: dict[str, deque] = field(default_factory=dict)
    """(t, value) of each angle, for the trends."""
    _past: dict[str, deque] = field(default_factory=dict)
    """(arrival time, message) of each process over the last second or so: for rates."""
    _master_at: dict[int, dict[str, Any]] = field(default_factory=dict)
    """The master's recent samples by tick, to pair with the slave's."""
    errors: dict[str, float] = field(default_factory=dict)
    """The latest paired errors: transparency, tracking, mtc (rad)."""
    _squares: dict[str, list[float]] = field(default_factory=lambda: {
        e: [0.0, 0] for e in ("transparency", "tracking", "mtc")})
    operator: float | None = None
    """r set at the keyboard or by the device, or None while the preset's reference runs."""
    source: str = "preset"
    """What drives r: the preset, the keyboard, the device, or the device's last value once it is gone."""
    keys: str = ""
    """The key help line, when keys are read."""
    control: str = ""
    """netem's live control address, for `telemu ctl`."""
    loops: dict[str, str] = field(default_factory=dict)
    """The loop each process said it runs, as it said it when ready: "compiled", or "Python: why"."""
    live_L: dict[str, int] = field(default_factory=lambda: {"master": 0, "slave": 0})
    """The regulated delay each side reports now (the adaptive regulator moves it); 0 until heard."""
    floors: dict[str, dict[int, float]] = field(default_factory=lambda: {d: {} for d in DIRECTIONS})
    """Each direction's delay floor per second, as its receiver reports it (common/clock_offset.py)."""

    def __post_init__(self) -> None:
        keep = int(HISTORY_S * TELEMETRY_HZ) + 1
        self.history = {key: deque(maxlen=keep) for key, _, _ in ANGLES}

    def update(self, message: dict[str, Any], now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        name = message.get("p")
        if name not in ("master", "slave", "netem") or "event" in message:
            return
        self.processes[name] = message
        self.heard[name] = now
        past = self._past.setdefault(name, deque(maxlen=4 * TELEMETRY_HZ))
        past.append((now, message))
        t = message.get("t")
        L = message.get("L_ticks")
        if name in self.live_L and isinstance(L, int) and 0 < L < 1 << 20:
            self.live_L[name] = L
        if name in ("master", "slave"):
            self._floor(name, message)
        if name == "master":
            self._master(message, t)
        elif name == "slave":
            self._slave(message, t)

    def _floor(self, name: str, message: dict[str, Any]) -> None:
        second, floor = message.get("floor_second"), message.get("floor_ms")
        if isinstance(second, int) and finite(floor):
            kept = self.floors["master_to_slave" if name == "slave" else "slave_to_master"]
            kept[second] = floor
            for old in [s for s in kept if s < second - 2 * clock_offset.WINDOW_S]:
                del kept[old]

    @property
    def offset_estimate(self) -> clock_offset.Estimate | None:
        """The clock offset over the last seconds both directions' floors are in."""
        both = set(self.floors["master_to_slave"]) & set(self.floors["slave_to_master"])
        return clock_offset.estimate(self.floors["master_to_slave"], self.floors["slave_to_master"],
                                     max(both)) if both else None

    def clock_warning(self) -> str | None:
        """The offset's warning (common/clock_offset.py), against netem's largest delays so far."""
        e, links = self.offset_estimate, self.processes.get("netem", {}).get("links", {})
        largest = [links.get(d, {}).get("max_delay_ms") for d in DIRECTIONS]
        if e is None or not all(finite(x) for x in largest):
            return None
        L = (self.live_L["slave"] or self.control_ticks, self.live_L["master"] or self.feedback_ticks)
        return clock_offset.warning(e, clock_offset.margins(e, largest[0], largest[1], L[0] * self.tick_ms,
                                                            L[1] * self.tick_ms), self.tick_ms)

    def _master(self, m: dict[str, Any], t: Any) -> None:
        k = m.get("k")
        if isinstance(k, int):
            self._master_at[k] = m
            for old in [j for j in self._master_at if j < k - 4 * max(self.control_ticks, self.live_L["slave"]) - 1000]:
                del self._master_at[old]
        for key in ("r", "theta_hat"):
            if finite(m.get(key)) and finite(t):
                self.history[key].append((t, m[key]))

    def _slave(self, s: dict[str, Any], t: Any) -> None:
        k = s.get("k")
        for key in ("theta_model", "theta_act"):
            if finite(s.get(key)) and finite(t):
                self.history[key].append((t, s[key]))
        L = self.live_L["slave"] or self.control_ticks  # the adaptive regulator moves it
        then = self._master_at.get(k - L) if isinstance(k, int) else None
        act = s.get("theta_act")
        if not finite(act):
            return
        pairs = {"mtc": s.get("theta_model")}
        if then is not None:
            pairs["transparency"] = then.get("theta_ideal")
            pairs["tracking"] = then.get("r")
            if finite(then.get("r")) and finite(t):
                self.history["r_delayed"].append((t, then["r"]))
        for name, other in pairs.items():
            if finite(other):
                e = act - other
                self.errors[name] = e
                if isinstance(k, int) and k >= self.control_ticks + self.settle_ticks:
                    acc = self._squares[name]
                    acc[0] += e * e
                    acc[1] += 1

    def rms(self, name: str) -> float | None:
        total, n = self._squares[name]
        return math.sqrt(total / n) if n else None

    def over_last_second(self, name: str, *path: str) -> tuple[float, float] | None:
        """(change of the number at `path` over about the last second, seconds it spans)."""
        past = self._past.get(name)
        if not past or len(past) < 2:
            return None
        t_now, newest = past[-1]
        for t_then, older in past:  # noqa: B007 (the first within the window is the one kept)
            if t_now - t_then <= RATE_S * 1.05:
                break
        a, b = _dig(older, path), _dig(newest, path)
        if not (finite(a) and finite(b)) or t_now <= t_then:
            return None
        return b - a, t_now - t_then

    def tick_rate(self, name: str) -> float | None:
        change = self.over_last_second(name, "k")
        return change[0] / change[1] if change and change[1] > 0 else None

    @property
    def elapsed_s(self) -> float:
        return max([0.0] + [p["t"] for p in self.processes.values() if finite(p.get("t"))])

    def silent(self, now: float | None = None) -> dict[str, float]:
        """Processes heard before but not for SILENT_S, and for how long."""
        now = time.monotonic() if now is None else now
        return {n: now - t for n, t in self.heard.items() if now - t > SILENT_S}


def _dig(message: dict[str, Any], path: tuple[str, ...]) -> Any:
    value: Any = message
    for key in path:
        value = value.get(key) if isinstance(value, dict) else None
    return value


def warnings(board: Board, now: float | None = None) -> list[tuple[str, str]]:
    """What needs the operator's attention, most serious first: (style, text)."""
    out = []
    for name, quiet in sorted(board.silent(now).items()):
        out.append(("bold red", f"{name} silent for {quiet:.1f} s"))
    s, m = board.processes.get("slave", {}), board.processes.get("master", {})
    if s.get("state") == "SAFE_HOLD":
        out.append(("bold red", "slave SAFE_HOLD: no control samples (u_slv = 0, the arm held)"))
    if m.get("state") == "DEGRADED":
        out.append(("yellow", "master DEGRADED: no feedback (running on its model)"))
    for name in ("master", "slave"):
        over = board.over_last_second(name, "overruns")
        if over and over[0] > 0.05 * RATE_S * 1000 / board.tick_ms:
            out.append(("yellow", f"{name}: {over[0]:.0f} overruns in the last second: this machine "
                                  "is not keeping the tick"))
    for d in DIRECTIONS:
        under = board.over_last_second(RECEIVER[d], "underruns")
        if under and under[0] > 0:
            out.append(("yellow", f"{LABEL[d]}: {under[0]:.0f} underruns in the last second"))
    early = board.processes.get("netem", {}).get("early")
    if isinstance(early, int) and early > 0:
        out.append(("bold red", f"netem released {early} packets early"))
    clocks = board.clock_warning()
    if clocks:
        out.append(("yellow", clocks))
    if board.source == "device lost, held":
        out.append(("yellow", f"the operator's device is gone: r held at {board.operator:+.3f} rad"
                              if board.operator is not None else "the operator's device is gone: r held"))
    return out


def _trend(board: Board, key: str, lo: float, hi: float, width: int, since: float) -> str:
    """The last seconds of one angle, `width` characters, on the shared scale lo..hi."""
    points = [(t, v) for t, v in board.history[key] if t >= since and finite(v)]
    if not points or width <= 0:
        return ""
    span = max(board.elapsed_s - since, 1e-9)
    cells: list[list[float]] = [[] for _ in range(width)]
    for t, v in points:
        cells[min(width - 1, int((t - since) / span * width))].append(v)
    out = []
    for values in cells:
        if not values:
            out.append(" ")
            continue
        v = sum(values) / len(values)
        level = (v - lo) / (hi - lo) if hi > lo else 0.5
        out.append(SPARK[max(0, min(len(SPARK) - 1, int(level * len(SPARK))))])
    return "".join(out)


def trend_seconds(width: int) -> float:
    """The window a trend of `width` characters shows: a quarter second per character, 8 s at least."""
    return max(8.0, width / 4)


def render(board: Board, width: int = 80, now: float | None = None) -> Group:
    m = board.processes.get("master", {})
    s = board.processes.get("slave", {})
    n = board.processes.get("netem", {})
    links = n.get("links", {}) if isinstance(n.get("links"), dict) else {}
    T = board.tick_ms
    head = Text.assemble((" telemu ", "bold reverse"), " ", (board.configuration, "bold"),
                         f"  t {board.elapsed_s:5.1f} / {board.duration_s:g} s",
                         f"  L_c {(board.live_L['slave'] or board.control_ticks) * T:g} ms"
                         f"  L_f {(board.live_L['master'] or board.feedback_ticks) * T:g} ms  ",
                         (board.title, "dim"), no_wrap=True, overflow="ellipsis")
    attention = warnings(board, now)
    if attention:
        style, text = attention[0]
        more = f"  (+{len(attention) - 1} more)" if len(attention) > 1 else ""
        status = Text(f" ⚠ {text}{more}", style=style, no_wrap=True, overflow="ellipsis")
    elif board.processes:
        status = Text(" ✓ healthy: every process ticking, samples on time", style="green", no_wrap=True)
    else:
        status = Text(" starting: waiting for the processes to report", style="dim", no_wrap=True)

    procs = Table(box=None, pad_edge=False, expand=True, show_edge=False)
    for col, just in (("process", "left"), ("loop", "left"), ("tick Hz", "right"), ("late p99 µs", "right"),
                      ("overruns 1 s/all", "right"), ("state", "left")):
        procs.add_column(col, justify="left" if just == "left" else "right")
    for name in ("master", "slave"):
        p = board.processes.get(name, {})
        state = p.get("state", "starting")
        style = {"RUNNING": "green", "DEGRADED": "yellow", "SAFE_HOLD": "bold red"}.get(state, "dim")
        over = board.over_last_second(name, "overruns")
        under = board.over_last_second(name, "underruns")
        row_style = ("red" if name in board.silent(now) or (over and over[0] > 0.05 * 1000 / T)
                     else "yellow" if (over and over[0] > 0) or (under and under[0] > 0) else None)
        procs.add_row(name, _loop(board, name), _num(board.tick_rate(name), ".0f"), _num(p.get("late_p99_us"), ".0f"),
                      f"{_num(over[0] if over else None, '.0f')}/{_num(p.get('overruns'), 'd')}",
                      Text(state, style=style), style=row_style)
    netem_silent = "netem" in board.silent(now)
    early = n.get("early")
    netem_state = (Text("starting", style="dim") if not n else Text("SILENT", style="bold red") if netem_silent
                   else Text(f"RUNNING, {_num(early, 'd')} early", style="bold red" if early else "green"))
    procs.add_row("netem", _loop(board, "netem"), DASH, _num(n.get("release_p99_us"), ".0f"), DASH, netem_state,
                  style="red" if netem_silent or early else None)

    trend_width = max(8, (width * 3) // 5 - 26)
    seconds = trend_seconds(trend_width)
    since = max(0.0, board.elapsed_s - seconds)
    shown = [v for key, _, _ in ANGLES for t, v in board.history[key] if t >= since and finite(v)]
    lo, hi = (min(shown), max(shown)) if shown else (-1.0, 1.0)
    if hi - lo < 0.02:
        lo, hi = (lo + hi) / 2 - 0.01, (lo + hi) / 2 + 0.01
    angles = Table(box=None, pad_edge=False, show_edge=False, expand=True)
    angles.add_column("", no_wrap=True)
    angles.add_column("now", justify="right", no_wrap=True)
    angles.add_column(f"{lo:+.2f} … {hi:+.2f}, last {seconds:.0f} s", no_wrap=True)
    for key, label, src in ANGLES:
        value = (board.history[key][-1][1] if key == "r_delayed" and board.history[key]
                 else (m if src == "master" else s).get(key))
        angles.add_row(label, _num(value), _trend(board, key, lo, hi, trend_width, since))

    errors = Table(box=None, pad_edge=False, show_edge=False, expand=True, collapse_padding=True)
    errors.add_column("error", no_wrap=True)
    errors.add_column("now", justify="right", no_wrap=True)
    errors.add_column("RMS≈", justify="right", no_wrap=True)
    for key, label in (("transparency", "transp."), ("tracking", "tracking"), ("mtc", "MTC")):
        errors.add_row(label, _num(board.errors.get(key), "+.1e"), _num(board.rms(key), ".1e"))
    errors.add_row("u, u_aux A", _num(m.get("u"), "+.2f"), _num(s.get("u_aux"), "+.2f"))
    errors.add_row("T_L,T_w Nm", _num(s.get("load"), "+.2f"), _num(s.get("contact_Nm"), "+.2f"))

    middle = Table.grid(expand=True)
    middle.add_column(ratio=3)
    middle.add_column(ratio=2, min_width=28)
    middle.add_row(Panel(angles, title="angles (rad), one scale", padding=(0, 1)),
                   Panel(errors, title="errors (rad), drive", padding=(0, 1)))

    net = Table(box=None, pad_edge=False, expand=True, show_edge=False, collapse_padding=True)
    for col in ("dir", "Hz", "loss %", "reord %", "dup", "ms now/min/mean/max", "occ", "under", "late"):
        net.add_column(col, justify="left" if col == "dir" else "right", no_wrap=True)
    for d in DIRECTIONS:
        link = links.get(d, {})
        rx = board.processes.get(RECEIVER[d], {})
        delay = (f"{_num(rx.get('delay_ms'), '.0f')}/{_num(link.get('min_delay_ms'), '.0f')}/"
                 f"{_num(link.get('mean_delay_ms'), '.0f')}/{_num(link.get('max_delay_ms'), '.0f')}"
                 if link.get("delivered") else DASH)
        net.add_row(LABEL[d], _num(board.tick_rate(SENDER[d]), ".0f"),
                    _ratio(board, link, d, "lost", "received"), _ratio(board, link, d, "reordered", "delivered"),
                    _num(rx.get("duplicates"), "d"), delay, _num(rx.get("occupancy"), "d"),
                    _num(rx.get("underruns"), "d"), _num(rx.get("late"), "d"))
    seeds = "/".join(_num(links.get(d, {}).get("seed"), ".0f") for d in DIRECTIONS)
    offset = board.offset_estimate
    clocks = (f"; clocks {offset.offset_ms:+.2f}+-{offset.uncertainty_ms:.2f} ms" if offset is not None else "")
    net_title = f"network: loss and reord % last 1 s/all; netem seeds {seeds}{clocks}"

    mode = "r: preset" if board.operator is None else f"r: {board.source.upper()} {board.operator:+.2f} rad"
    foot = Text(f" ctl {board.control or DASH}   {mode}   {board.keys}", no_wrap=True,
                overflow="ellipsis", style="dim")
    return Group(head, status, Panel(procs, title="processes", padding=(0, 1)), middle,
                 Panel(net, title=net_title, padding=(0, 1)), foot)


def _loop(board: Board, name: str) -> str:
    """Which loop a process runs: compiled, or Python (why: in the summary and the stats)."""
    said = board.loops.get(name, "")
    return said.split(":")[0] if said else DASH


def _ratio(board: Board, link: dict[str, Any], d: str, part: str, whole: str) -> str:
    """`part` as a share of `whole`: over the last second, and since the start."""
    recent = board.over_last_second("netem", "links", d, part)
    recent_whole = board.over_last_second("netem", "links", d, whole)
    last = (f"{100 * recent[0] / recent_whole[0]:.0f}" if recent and recent_whole and recent_whole[0] > 0
            else DASH)
    total = link.get(whole)
    everything = f"{100 * link.get(part, 0) / total:.0f}" if finite(total) and total else DASH
    return f"{last}/{everything}"


def plain_line(board: Board, now: float | None = None) -> str:
    """One line for logs and pipes."""
    m = board.processes.get("master", {})
    s = board.processes.get("slave", {})
    links = board.processes.get("netem", {}).get("links", {})
    lost = "/".join(_num(links.get(d, {}).get("lost"), ".0f") for d in DIRECTIONS)
    attention = warnings(board, now)
    return (f"t={board.elapsed_s:6.2f}s master={m.get('state', DASH)} slave={s.get('state', DASH)} "
            f"r={_num(m.get('r'))} x_hat={_num(m.get('theta_hat'))} "
            f"theta_model={_num(s.get('theta_model'))} theta_act={_num(s.get('theta_act'))} "
            f"u={_num(m.get('u'))} u_aux={_num(s.get('u_aux'))} lost={lost} "
            f"underruns={_num(s.get('underruns'), 'd')}/{_num(m.get('underruns'), 'd')} "
            f"p99_us={_num(m.get('late_p99_us'), '.0f')}/{_num(s.get('late_p99_us'), '.0f')}"
            + (f" clock_offset_ms={offset.offset_ms:+.3f}" if (offset := board.offset_estimate) is not None else "")
            + (f" WARNING: {attention[0][1]}" if attention else ""))
