"""End-to-end: real processes on loopback UDP, launched by `telemu run` (docs/realtime.md).

Timing is only bounded loosely; what is asserted is behaviour: exact regulated
delays, the P1 trajectory, replay, complete files and no orphans.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rich.cells import cell_len

from telemu import manifest
from telemu.common.recording import read_columns
from telemu.config import load_config
from telemu.master.ideal import ideal_trajectory
from tests.harness import check_netem_records, control, telemu_here

pytestmark = pytest.mark.realtime  # every test here starts real processes

DURATION_S = 6.0


NOT_JUDGED = ("--set", "run.late_tick_limit=1.0")
"""These tests judge behaviour, not whether this shared VM held 1 kHz: a run is not ended with
exit 1 for late ticks (the rule has its own test)."""


def launch(out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "telemu.cli", "run", "--headless", *NOT_JUDGED, "--out",
                             str(out), *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


@pytest.fixture(scope="module")
def p1_run(tmp_path_factory):
    """One real-time run under P1 conditions: U[100, 400] ms both ways, no loss, no load."""
    out = tmp_path_factory.mktemp("rt") / "p1"
    proc = launch(out, "paper-asp-noload", "--duration", str(DURATION_S))
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr + stdout
    return out, stdout


def columns(run: Path):
    return read_columns(run / "master.csv"), read_columns(run / "slave.csv")


def test_every_played_sample_is_exactly_L_ticks_old(p1_run):
    run, _ = p1_run
    m, s = columns(run)
    config = load_config(run / "config.toml")
    L_c, L_f = config.control_ticks, config.feedback_ticks
    n = len(s["k"])
    assert n == len(m["k"]) == round(DURATION_S * 1000)
    # Slave: u_slv(k) is the master's u(k - L_c), bit for bit, at every tick.
    assert np.array_equal(s["u_seq"][L_c:], np.arange(n - L_c))
    assert np.array_equal(s["u_slv"][L_c:], m["u"][:-L_c])
    # Master: the feedback played at k is the slave model's state at k - L_f.
    assert np.array_equal(m["fb_seq"][L_f:], np.arange(n - L_f))
    assert np.array_equal(m["y_fb"][L_f:], s["theta_model"][:-L_f])
    summary = json.loads((run / "summary.json").read_text())
    for d in summary["directions"].values():
        assert d["underruns"] == 0 and d["lost"] == 0 and d["sent"] == n
    # The network really was random: delays spread over 100-400 ms, packets overtook.
    fates = read_columns(run / "netem.csv")
    delivered = fates["outcome"] == "delivered"
    assert set(fates["outcome"]) <= {"delivered", "undelivered"}  # in flight at the end
    delay_ms = (fates["released_ns"] - fates["arrival_ns"])[delivered] / 1e6
    assert delay_ms.min() >= 100 and np.percentile(delay_ms, 90) > 330
    assert summary["directions"]["master_to_slave"]["reordered"] > n / 2


def test_real_time_trajectory_is_the_delayed_ideal_loop(p1_run):
    run, _ = p1_run
    m, s = columns(run)
    config = load_config(run / "config.toml")
    L = config.control_ticks
    ideal = ideal_trajectory(config.master_setup, m["r"])
    assert np.ptp(ideal) > 0.5
    assert np.max(np.abs(s["theta_act"][L:] - ideal[:-L])) < 1e-6


def test_replay_reproduces_the_real_time_run(p1_run, tmp_path):
    run, _ = p1_run
    done = telemu_here("sim", "--replay", str(run), "--out", str(tmp_path / "replay"))
    assert done.returncode == 0, done.stderr
    gap = float(done.stdout.split("recorded| = ")[1].split()[0])
    assert gap < 1e-9
    replayed = read_columns(tmp_path / "replay" / "slave.csv")
    recorded = read_columns(run / "slave.csv")
    assert len(replayed["k"]) == len(recorded["k"])


def test_the_manifest_names_every_file_the_run_wrote(p1_run):
    """What --force may remove is exactly what the three processes and the launcher wrote."""
    run, _ = p1_run
    held = manifest.read(run)
    assert held is not None and held.closed
    assert manifest.changes(run, held) == []
    assert {"master.log", "netem_stats.json", "dashboard.txt", "slave.csv"} <= set(held.files)


def test_headless_prints_plain_lines_and_a_summary(p1_run):
    _, stdout = p1_run
    lines = [line for line in stdout.splitlines() if line.startswith("t=")]
    assert len(lines) >= DURATION_S - 1
    assert any("master=RUNNING slave=RUNNING" in line for line in lines)
    assert "transparency" in stdout and "run directory" in stdout


def test_the_files_say_what_ran(p1_run):
    run, _ = p1_run
    meta = json.loads((run / "meta.json").read_text())
    assert meta["mode"] == "realtime" and meta["epoch"]["kind"] == "monotonic"
    assert set(meta["seeds"]) == {"master_to_slave", "slave_to_master"}
    assert all(isinstance(meta["sessions"][n], int) for n in ("master", "slave"))
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stopped_by"] == "duration" and set(summary["exit_codes"].values()) == {0}
    for name in ("master", "slave"):
        # Loose sanity only; the figures belong to scripts/bench_realtime.py.
        assert 0 <= summary["lateness_us"][name]["p50"] < 5000
    assert summary["netem_early_releases"] == 0


def test_dashboard_frame_fits_80x24_with_every_panel_and_live_numbers(p1_run):
    run, _ = p1_run
    frame = (run / "dashboard.txt").read_text().rstrip("\n").splitlines()
    assert len(frame) <= 24 and max(cell_len(line) for line in frame) <= 80
    text = "\n".join(frame)
    ports = json.loads((run / "processes.json").read_text())["ports"]
    for needed in ("processes", "angles (rad), one scale", "errors (rad), drive", "network",
                   "seeds", "master", "slave", "netem", "tick Hz", "late p99 µs", "overruns",
                   "RUNNING", "healthy", "L_c 400 ms", "L_f 400 ms", "r(k−L_c)", "x̂", "θ_model",
                   "θ_act", "transp.", "tracking", "MTC", "RMS≈", "u, u_aux A", "T_L,T_w Nm",
                   "m→s", "s→m", "loss %", "dup", "reord %", "ms now/min/mean/max", "occ",
                   "under", "late", f"ctl 127.0.0.1:{ports['netem_control']}"):
        assert needed in text, needed
    master_row = next(line for line in frame if line.startswith("│ master"))
    assert master_row.split()[2] in ("compiled", "Python")  # the loop it said it runs
    rate = float(master_row.split()[3])
    assert 500 < rate < 1500  # a live tick rate (1 kHz), not a placeholder
    assert "—" not in next(line for line in frame if "│ m→s" in line)
    # The live transparency error under P1: the paired samples agree to rounding.
    transparency = next(line for line in frame if "transp." in line).split("transp.")[1].split()
    assert abs(float(transparency[0])) < 1e-9 and float(transparency[1]) < 1e-9


def _wait_for_ticks(run: Path, name: str, ticks: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    path = run / f"{name}.csv"
    while time.monotonic() < deadline:
        if path.is_file() and path.stat().st_size > ticks * 60:
            return
        time.sleep(0.1)
    raise AssertionError(f"{name} did not reach {ticks} ticks")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_the_run_with_complete_files(tmp_path, sig):
    run = tmp_path / "run"
    proc = launch(run, "paper-smo-gravity", "--duration", "60")
    _wait_for_ticks(run, "slave", 1500)
    proc.send_signal(sig)
    _stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 128 + sig, stderr  # 130 for Ctrl-C, as shells report it
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stopped_by"] == signal.Signals(sig).name
    assert set(summary["exit_codes"].values()) == {0}
    for name in ("master", "slave"):
        stats = json.loads((run / f"{name}_stats.json").read_text())
        assert stats["stopped_by"] == "SIGTERM"
        rows = (run / f"{name}.csv").read_text().splitlines()
        # Complete: a header, one row per tick executed, and no torn last line.
        assert len(rows) - 1 == stats["ticks"] == stats["rows"] > 1000
        assert len(rows[-1].split(",")) == len(rows[0].split(","))
    assert 1000 < summary["ticks"] < 60_000


def state_changes(states) -> list[str]:
    """The sequence of states a run went through, each once per stay."""
    return [x for i, x in enumerate(states) if i == 0 or x != states[i - 1]]


def kill_and_restart(run: Path, name: str, pause_s: float, out: Path) -> subprocess.Popen:
    """SIGKILL one of a run's processes, wait, and start it again with the same command line
    (but writing to `out`, and without --parent-pid: the new one is the test's child)."""
    info = json.loads((run / "processes.json").read_text())
    os.kill(info[name], signal.SIGKILL)
    time.sleep(pause_s)
    command = info["restart_commands"][name]
    command[command.index("--out") + 1] = str(out)
    return subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return "\nState:\tZ" not in f.read()
    except FileNotFoundError:
        return False


def test_killing_the_launcher_leaves_no_orphans(tmp_path):
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-noload", "--duration", "60")
    _wait_for_ticks(run, "slave", 500)
    pids = json.loads((run / "processes.json").read_text())
    children = [pids[n] for n in ("master", "slave", "netem")]
    assert all(_alive(p) for p in children)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    killed_at = time.monotonic()
    while any(_alive(p) for p in children) and time.monotonic() - killed_at < 5:
        time.sleep(0.05)
    assert not any(_alive(p) for p in children)
    assert time.monotonic() - killed_at < 2.0
    # Each child still finished its files on the way out.
    for name in ("master", "slave"):
        stats = json.loads((run / f"{name}_stats.json").read_text())
        assert stats["stopped_by"] in ("SIGTERM", "parent gone")


class Terminal:
    """`telemu run` in a real 80x24 tmux pane: what a user sees, and the keys they press."""

    def __init__(self, run: Path, *args: str):
        self.session = f"telemu-test-{os.getpid()}-{run.parent.name}"
        # A tmux server of its own (-L): on the shared default one, a session started while the
        # last test's server was shutting down failed with "server exited unexpectedly".
        self.tmux = ["tmux", "-L", self.session]
        command = f"{sys.executable} -m telemu.cli run {' '.join(args)} --out {run}"
        subprocess.run([*self.tmux, "new-session", "-d", "-s", self.session, "-x", "80", "-y", "24",
                        f"cd {os.getcwd()} && {command}; sleep 30"], check=True)

    def __enter__(self) -> Terminal:
        return self

    def __exit__(self, *exc) -> None:
        subprocess.run([*self.tmux, "kill-server"], check=False)

    def screen(self) -> str:
        return subprocess.run([*self.tmux, "capture-pane", "-p", "-t", self.session], check=True,
                              capture_output=True, text=True).stdout

    def keys(self, *keys: str) -> None:
        subprocess.run([*self.tmux, "send-keys", "-t", self.session, *keys], check=True)

    def wait_for(self, *texts: str, timeout_s: float = 20.0) -> str:
        """The first screen showing every one of `texts`: a capture can catch the dashboard halfway
        through redrawing a frame, so one missing line is waited for, not judged."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            shown = self.screen()
            if all(text in shown for text in texts):
                return shown
            time.sleep(0.1)
        missing = [text for text in texts if text not in self.screen()]
        raise AssertionError(f"{missing!r} never appeared:\n{self.screen()}")


needs_tmux = pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")


@needs_tmux
def test_the_dashboard_in_an_80x24_terminal_and_its_warning_when_the_control_path_is_cut(tmp_path):
    """The dashboard as a user sees it: `telemu run` in a real 80x24 tmux pane."""
    run = tmp_path / "run"
    with Terminal(run, "paper-asp-noload", "--duration", "12") as terminal:
        _wait_for_ticks(run, "slave", 3000)
        ports = json.loads((run / "processes.json").read_text())["ports"]
        screen = terminal.wait_for("healthy", "processes", "angles (rad), one scale", "errors (rad), drive",
                                   "RUNNING", "m→s", "L_c 400 ms", "transp.", "loss %",
                                   f"ctl 127.0.0.1:{ports['netem_control']}")
        lines = screen.rstrip("\n").splitlines()
        assert len(lines) <= 24 and max(cell_len(line) for line in lines) <= 80
        done = subprocess.run([sys.executable, "-m", "telemu.cli", "ctl", f"127.0.0.1:{ports['netem_control']}",
                               "set", "master_to_slave", "loss.p=1.0"], capture_output=True, timeout=30)
        assert done.returncode == 0
        terminal.wait_for("⚠ slave SAFE_HOLD")
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # once a whole second has passed since the cut
            words = next(line for line in terminal.wait_for("│ m→s").splitlines() if "│ m→s" in line).split()
            loss = words[words.index("m→s") + 2]
            if loss.startswith("100/"):
                break
            time.sleep(0.2)
    assert loss.startswith("100/") and loss != "100/100"  # the last second's loss, apart from the total


@needs_tmux
def test_the_operator_at_the_keyboard_drives_r_and_the_run_still_replays(tmp_path):
    run = tmp_path / "run"
    with Terminal(run, "paper-asp-noload", "--duration", "60") as terminal:
        _wait_for_ticks(run, "master", 1500)
        terminal.keys("k")
        terminal.wait_for("r: KEYBOARD")  # the master confirmed taking r over
        for _ in range(5):
            terminal.keys("Up")
            time.sleep(0.05)
        time.sleep(1.0)
        shown = terminal.screen()
        terminal.keys("q")
        deadline = time.monotonic() + 20
        while not (run / "summary.json").is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
    assert "r: KEYBOARD" in shown
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stopped_by"] == "keyboard" and set(summary["exit_codes"].values()) == {0}
    m = read_columns(run / "master.csv")
    # The operator took r over where it was and moved it up by 5 x 0.1 rad, then held it.
    held = m["r"][-200:]
    assert np.all(held == held[0])
    taken_over = m["r"][np.argmax(np.abs(np.diff(m["r"])) > 0.05)]
    assert held[0] - taken_over == pytest.approx(0.5, abs=1e-9)
    stats = json.loads((run / "master_stats.json").read_text())
    assert stats["operator_commands"] >= 6 and stats["operator_rejected"] == 0
    done = telemu_here("sim", "--replay", str(run), "--out", str(tmp_path / "replay"))
    assert float(done.stdout.split("recorded| = ")[1].split()[0]) < 1e-9


def test_killing_netem_mid_run_puts_the_slave_in_safe_hold_and_both_keep_ticking(tmp_path):
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-gravity", "--duration", "5")
    _wait_for_ticks(run, "slave", 1500)
    netem = json.loads((run / "processes.json").read_text())["netem"]
    os.kill(netem, signal.SIGKILL)
    _stdout, _stderr = proc.communicate(timeout=60)
    m, s = columns(run)
    # Both ran to the end of the duration, and ended cleanly.
    assert len(s["k"]) == len(m["k"]) == 5000
    summary = json.loads((run / "summary.json").read_text())
    assert summary["exit_codes"]["master"] == summary["exit_codes"]["slave"] == 0
    # Without netem nothing arrives: the slave holds, the master runs DEGRADED on its model.
    assert s["state"][-1] == "SAFE_HOLD" and m["state"][-1] == "DEGRADED"
    assert summary["slave_safe_hold_ticks"] > 1000 and summary["master_degraded_ticks"] > 1000
    hold = s["state"] == "SAFE_HOLD"
    assert np.all(s["u_slv"][hold] == 0.0)
    # ... and the MTC keeps the arm on the resting model against gravity.
    assert abs(s["omega_model"][-1]) < 1e-3
    assert abs(s["theta_act"][-1] - s["theta_model"][-1]) < 0.05


def test_an_authenticated_run_is_still_exact(tmp_path):
    key = tmp_path / "key"
    key.write_bytes(b"a shared secret for this test\n")
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-noload", "--duration", "3", "--key-file", str(key))
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    m, s = columns(run)
    L = load_config(run / "config.toml").control_ticks
    assert np.array_equal(s["u_slv"][L:], m["u"][:-L])
    summary = json.loads((run / "summary.json").read_text())
    for d in summary["directions"].values():
        assert d["underruns"] == 0 and d["rejected"] == {}
    assert "--key-file" in json.loads((run / "processes.json").read_text())["commands"]["slave"]


def test_the_adaptive_regulator_switches_both_sides_at_the_agreed_tick_in_real_time(tmp_path):
    from tests.test_adaptive import DRIFTING, played_through

    key = tmp_path / "key"
    key.write_bytes(b"a shared secret for this test\n")
    run = tmp_path / "run"
    overrides = [a for o in DRIFTING for a in ("--set", o)]
    proc = launch(run, "baseline-sp", "--duration", "14", "--key-file", str(key), *overrides)
    _, stderr = proc.communicate(timeout=90)
    assert proc.returncode == 0, stderr
    master_stats = json.loads((run / "master_stats.json").read_text())
    slave_stats = json.loads((run / "slave_stats.json").read_text())
    switches = [(s["applied"], s["delay"]) for s in slave_stats["switches"]]
    delays = [d for _, d in switches]
    # Raised with the delay (350 ms + the 300 ms margin), lowered after it came back: to 100 ms plus
    # the margin, or a step or two more where the host's own latency tips the need over 400 ms (a
    # loaded fresh clone's CI, compiling beside it, gave 500: the need is measured, not assumed).
    assert max(delays) >= 650 and 400 <= delays[-1] < max(delays), switches
    assert master_stats["late_switches"] == 0
    assert [s["at"] for s in master_stats["switches"]] == [s["at"] for s in slave_stats["switches"]]
    m, s = columns(run)
    assert np.array_equal(s["u_slv"], played_through(m["u"][:len(s["u_slv"])], switches, 200))
    done = telemu_here("sim", "--replay", str(run), "--out", str(tmp_path / "replay"))
    assert done.returncode == 0 and "= 0.000e+00 rad" in done.stdout, done.stdout + done.stderr


def test_plot_of_a_real_time_run_adds_the_lateness_figure(p1_run):
    run, _ = p1_run
    done = telemu_here("plot", str(run))
    assert done.returncode == 0, done.stderr
    for name in ("tracking.png", "errors.png", "network.png", "lateness.png"):
        assert (run / name).read_bytes()[:4] == b"\x89PNG"


def test_netem_impairments_change_live_through_the_control_endpoint(tmp_path):
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-noload", "--duration", "7")
    _wait_for_ticks(run, "slave", 1500)
    address = ("127.0.0.1", json.loads((run / "processes.json").read_text())["ports"]["netem_control"])

    def ctl(*args):
        return control(address, *args)

    code, stats = ctl("stats")
    assert code == 0 and stats["links"]["master_to_slave"]["stats"]["received"] > 1000
    code, reply = ctl("set", "master_to_slave", "loss.p=1.0")  # cut the control path
    assert code == 0 and reply["config"]["loss"] == {"kind": "bernoulli", "p": 1.0}
    time.sleep(1.5)
    code, reply = ctl("set", "master_to_slave", "loss.p=7")  # refused, nothing changes
    assert code == 1 and "netem.master_to_slave.loss.p" in reply["error"]
    code, _ = ctl("set", "master_to_slave", "loss.p=0.0")  # and restore it
    assert code == 0
    code, reply = ctl("set", "slave_to_master", 'tc="delay 150ms 50ms distribution normal"')  # in tc's words
    assert code == 0 and reply["config"]["semantics"] == "tc" and reply["config"]["delay"]["kind"] == "tc"
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    states = read_columns(run / "slave.csv")["state"]
    # Running, then held while nothing arrived, then running again once samples flowed.
    assert state_changes(states) == ["RUNNING", "SAFE_HOLD", "RUNNING"]
    # netem's compiled loop handed its links over to Python at the first change, nothing lost.
    loop = json.loads((run / "netem_stats.json").read_text())["loop"]
    assert loop["python_because"] == "a live control request changed a link", loop
    check_netem_records(run)


def test_restarting_netem_mid_run_resumes_the_run(tmp_path):
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-noload", "--duration", "8")
    _wait_for_ticks(run, "slave", 1500)
    netem = kill_and_restart(run, "netem", 1.0, tmp_path / "netem2")
    try:
        _, stderr = proc.communicate(timeout=60)
    finally:
        netem.terminate()
        netem.wait(timeout=10)
    # The launcher reports the netem it lost; master and slave ended cleanly.
    assert proc.returncode == 1 and "netem" in stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["exit_codes"]["master"] == summary["exit_codes"]["slave"] == 0
    m, s = columns(run)
    assert state_changes(s["state"]) == ["RUNNING", "SAFE_HOLD", "RUNNING"]
    assert m["state"][-1] == "RUNNING" and len(s["k"]) == 8000


def test_a_flood_of_junk_changes_nothing(tmp_path):
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-noload", "--duration", "6")
    _wait_for_ticks(run, "slave", 1000)
    ports = json.loads((run / "processes.json").read_text())["ports"]
    flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    until = time.monotonic() + 2.0
    while time.monotonic() < until:  # bounded: 2 s, loopback only
        for port in (ports["slave"], ports["master"], ports["netem_master"], ports["netem_slave"]):
            flood.sendto(os.urandom(64), ("127.0.0.1", port))
            sent += 1
    flood.close()
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 0, stderr
    m, s = columns(run)
    L = load_config(run / "config.toml").control_ticks
    assert len(s["k"]) == 6000 and np.array_equal(s["u_slv"][L:], m["u"][:-L])
    foreign = sum(json.loads((run / f"{n}_stats.json").read_text())["foreign"]
                  for n in ("master", "slave", "netem"))
    assert sent > 10_000 and foreign > 0.5 * sent  # counted and dropped (the rest overflowed)


def test_a_killed_master_leaves_the_slave_holding_and_a_restarted_one_is_followed(tmp_path):
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-gravity", "--duration", "8")
    _wait_for_ticks(run, "slave", 1500)
    master = kill_and_restart(run, "master", 1.5, tmp_path / "master2")
    try:
        proc.communicate(timeout=60)
        master.wait(timeout=30)
    finally:
        if master.poll() is None:
            master.kill()
    states = read_columns(run / "slave.csv")["state"]
    assert state_changes(states) == ["RUNNING", "SAFE_HOLD", "RUNNING"]
    stats = json.loads((run / "slave_stats.json").read_text())
    assert stats["resyncs"] == 1 and stats["ticks"] == 8000  # a new master session, followed
    assert master.returncode == 0
    # The new master's rows are in another directory: replay says so, and prints no difference.
    done = telemu_here("sim", "--replay", str(run))
    assert done.returncode == 1 and "the master restarted during the run" in done.stderr
    assert "recorded|" not in done.stdout
