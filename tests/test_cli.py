"""The `telemu` command as a user runs it: sim, report, plot, replay, and bad configs."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.harness import telemu_here


def telemu(*args, cwd=None):
    """`telemu ARGS`: in this process (tests/harness.py), except a run's own processes and a
    command that must start elsewhere, which run as processes."""
    if cwd is None and args[0] not in PROCESSES:
        return telemu_here(*args)
    return subprocess.run([sys.executable, "-m", "telemu.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=120)


PROCESSES = ("master", "slave", "netem")


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "asp"
    done = telemu("sim", "paper-asp-gravity", "--duration", "4", "--seed", "3", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "transparency" in done.stdout
    return out


def test_the_version_is_one_line_and_every_run_records_it(sim_run: Path):
    from telemu import __version__

    done = telemu("--version")
    assert done.returncode == 0 and done.stdout.startswith(f"telemu {__version__}") and done.stdout.count("\n") == 1
    recorded = json.loads((sim_run / "meta.json").read_text())["telemu"]
    assert recorded["version"] == __version__
    root = Path(__file__).resolve().parent.parent
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # run from a checkout: the commit, and whether it was clean
        assert recorded["commit"] == head.stdout.strip() and isinstance(recorded["dirty"], bool)
        assert f"commit {recorded['commit'][:12]}" in done.stdout


@pytest.mark.slow
def test_sim_writes_the_whole_run_directory(sim_run: Path):
    for name in ("config.toml", "meta.json", "master.csv", "slave.csv", "netem.csv",
                 "master_arrivals.csv", "slave_arrivals.csv", "summary.json"):
        assert (sim_run / name).is_file(), name
    header = (sim_run / "master.csv").read_text().splitlines()[0].split(",")
    assert header[:7] == ["k", "t", "r", "y_fb", "theta_hat", "u", "state"]
    header = (sim_run / "slave.csv").read_text().splitlines()[0].split(",")
    assert header[:10] == ["k", "t", "u_slv", "theta_model", "omega_model", "theta_act",
                           "omega_act", "u_aux", "load", "state"]
    rows = (sim_run / "slave.csv").read_text().splitlines()
    assert len(rows) == 1 + 4000
    meta = json.loads((sim_run / "meta.json").read_text())
    assert meta["run_seed"] == 3 and set(meta["seeds"]) == {"master_to_slave", "slave_to_master"}
    summary = json.loads((sim_run / "summary.json").read_text())
    for key in ("transparency_rms_rad", "transparency_max_rad", "tracking_rms_rad", "mtc_rms_rad"):
        assert key in summary
    for d in summary["directions"].values():
        assert {"sent", "lost", "underruns", "late"} <= set(d)


def test_report_prints_a_table_and_json(sim_run: Path):
    table = telemu("report", str(sim_run))
    assert table.returncode == 0 and "MTC" in table.stdout and "underruns" in table.stdout
    as_json = telemu("report", str(sim_run), "--json")
    summary = json.loads(as_json.stdout)
    stored = json.loads((sim_run / "summary.json").read_text())
    assert summary["mtc_rms_rad"] == stored["mtc_rms_rad"]


def test_a_long_line_is_thinned_to_its_bins_extremes():
    import numpy as np

    from telemu.plot import thin

    x = np.arange(1_000_003, dtype=float)
    y = np.sin(x / 5000.0) + (x == 123_457) * 7.0  # one spike among a million points
    tx, ty = thin(x, y, bins=1000)
    assert len(tx) <= 2 * 1000 + 2 and np.all(np.diff(tx) > 0)
    assert ty.max() == y.max() and ty.min() == y.min() and 123_457.0 in tx
    size = -(-len(x) // 1000)
    for b in (0, 17, 999):  # every bin keeps its own lowest and highest point
        chunk = y[b * size:(b + 1) * size]
        inside = ty[(tx >= b * size) & (tx < (b + 1) * size)]
        assert inside.max() == chunk.max() and inside.min() == chunk.min()
    short = np.arange(10.0)
    assert thin(short, short)[0] is not None and len(thin(short, short)[0]) == 10


@pytest.mark.slow
def test_plot_draws_the_figures(sim_run: Path):
    done = telemu("plot", str(sim_run))
    assert done.returncode == 0, done.stderr
    for name in ("tracking.png", "errors.png", "network.png"):
        png = sim_run / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_replay_of_a_run_reproduces_it(sim_run: Path, tmp_path: Path):
    done = telemu("sim", "--replay", str(sim_run), "--out", str(tmp_path / "replay"))
    assert done.returncode == 0, done.stderr
    assert "max |theta_act - recorded| = 0.000e+00 rad" in done.stdout


def test_a_bad_config_names_its_key_and_runs_nothing(tmp_path: Path):
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "paper-asp-noload"\n[netem.master_to_slave.loss]\nkind = "bernoulli"\np = 2\n')
    done = telemu("sim", str(bad), "--out", str(tmp_path / "never"))
    assert done.returncode == 2
    assert "netem.master_to_slave.loss.p" in done.stderr
    assert not (tmp_path / "never").exists()
    done = telemu("sim", "--set", "run.tick_ms=0", "--out", str(tmp_path / "never"))
    assert done.returncode == 2 and "run.tick_ms" in done.stderr


@pytest.mark.slow
def test_sweep_tabulates_every_combination_and_refuses_a_bad_key(tmp_path):
    import csv

    out = tmp_path / "sweep"
    done = telemu("sweep", "paper-asp-gravity", "--duration", "2", "--vary", "slave.mtc.k=200,1000",
                  "--vary", "master.configuration=sp,asp", "--out", str(out))
    assert done.returncode == 0, done.stderr
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    mtc_max = {(r["slave.mtc.k"], r["master.configuration"]): float(r["mtc_max_rad"]) for r in rows}
    assert mtc_max[("1000", "asp")] < mtc_max[("200", "asp")]
    assert "| 1000 | asp |" in (out / "results.md").read_text()
    bad = telemu("sweep", "paper-asp-gravity", "--vary", "slave.mtc.kk=1,2", "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2 and "slave.mtc.kk" in bad.stderr


@pytest.mark.slow
def test_report_compares_several_runs(sim_run: Path, tmp_path: Path):
    other = tmp_path / "smo"
    assert telemu("sim", "paper-smo-noload", "--duration", "3", "--out", str(other)).returncode == 0
    table = telemu("report", str(sim_run), str(other))
    assert table.returncode == 0
    assert "asp" in table.stdout and "smo" in table.stdout and "transparency" in table.stdout
    both = json.loads(telemu("report", str(sim_run), str(other), "--json").stdout)
    assert set(both) == {str(sim_run), str(other)}


# --- every mistake gets one clear line and the right exit code ------------------------------

@pytest.mark.parametrize("process", ["master", "slave", "netem"])
def test_a_port_in_use_is_one_line_naming_the_flag_and_the_address(process, tmp_path):
    import socket

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    extra = ["--slave-bind", "127.0.0.1:0", "--slave-peer", "127.0.0.1:9"] if process == "netem" else []
    done = telemu(process, "--bind", f"127.0.0.1:{port}", "--peer", "127.0.0.1:9", "--out",
                  str(tmp_path), *extra)
    taken.close()
    assert done.returncode == 2
    assert done.stderr == (f"telemu {process}: --bind: cannot use 127.0.0.1:{port}: "
                           "the address is already in use\n")


def test_a_path_that_is_not_a_run_directory_is_named_as_such(tmp_path):
    for command in (["plot", str(tmp_path)], ["sim", "--replay", str(tmp_path)], ["report", str(tmp_path)]):
        done = telemu(*command)
        assert done.returncode == 2, command
        assert done.stderr == f"telemu: {tmp_path} is not a run directory (it has no config.toml)\n"


def test_a_replay_refuses_a_config_or_duration_it_would_ignore(sim_run):
    done = telemu("sim", "paper-asp-noload", "--duration", "3", "--replay", str(sim_run))
    assert done.returncode == 2
    assert done.stderr == ("telemu: --replay: a replay runs its recording's own config; "
                           "CONFIG, --duration cannot go with it\n")


@pytest.mark.slow
def test_a_run_too_short_to_measure_says_so_and_never_reports_a_perfect_zero(tmp_path):
    done = telemu("sim", "--duration", "1", "--out", str(tmp_path / "short"))
    assert done.returncode == 0
    assert "not measured: the run is shorter than L_c + settle = 1.40 s" in done.stdout
    summary = json.loads((tmp_path / "short" / "summary.json").read_text())
    assert summary["measured_ticks"] == 0 and summary["transparency_rms_rad"] is None
    assert telemu("plot", str(tmp_path / "short")).returncode == 0  # draws what there is


@pytest.mark.slow
def test_messages_have_one_prefix_and_name_the_flag_typed(tmp_path):
    done = telemu("sim", "--duration", "-5", "--out", str(tmp_path / "x"))
    assert done.returncode == 2 and done.stderr == "telemu: --duration: must be in (0, 86400] s\n"
    done = telemu("sim", "no-such-preset")
    assert done.returncode == 2 and done.stderr.startswith("telemu: no file or preset named 'no-such-preset'; ")
    done = telemu("sim", "--set", "run.duration_s=-5", "--out", str(tmp_path / "x"))
    assert done.stderr == "telemu: run.duration_s: must be in (0, 86400] s\n"


def test_output_into_a_closed_pipe_is_quiet(sim_run):
    done = subprocess.run(f"{sys.executable} -m telemu.cli report {sim_run} --json | head -c 10",
                          shell=True, capture_output=True, text=True, timeout=60)
    assert done.stderr == "" and len(done.stdout) == 10


def test_a_summary_table_into_a_closed_pipe_ends_as_sigpipe_would(tmp_path):
    """rich's own handling would exit 1, as if the run had failed; the run directory is complete."""
    done = subprocess.run(f"{sys.executable} -m telemu.cli sim --duration 2 --out {tmp_path / 'r'} | head -c 5;"
                          " exit ${PIPESTATUS[0]}", shell=True, executable="/bin/bash",
                          capture_output=True, text=True, timeout=120)
    assert (done.returncode, done.stderr, len(done.stdout)) == (141, "", 5)
    assert (tmp_path / "r" / "summary.json").is_file()


def test_help_is_complete_with_units():
    from telemu.cli import build_parser

    parser = build_parser()
    top = parser.format_help()
    for command in ("run", "sim", "ctl", "report", "plot", "master", "slave", "netem"):
        assert command in top
    for name, sub in parser._subparsers._group_actions[0].choices.items():
        if name in ("master", "slave", "netem"):
            continue
        for action in sub._actions:
            if action.dest != "help":
                assert action.help, f"telemu {name} {action.option_strings or action.dest} has no help"
    run_help = parser._subparsers._group_actions[0].choices["run"].format_help()
    assert "up/down" in run_help and "q        end the run" in run_help and "--key-file" in run_help
    assert "130" in run_help
    for process in ("master", "slave"):
        text = telemu(process, "--help").stdout
        assert text.startswith(f"usage: telemu {process}") and "until a signal" not in text
    assert subprocess.run([sys.executable, "-m", "telemu.master", "--help"], capture_output=True,
                          text=True).stdout.startswith("usage: python -m telemu.master")


def test_the_old_spelling_of_a_process_says_the_new_one_in_one_line():
    root = Path(__file__).resolve().parent.parent  # in a checkout, `python -m master` finds master/
    for name in ("master", "slave", "netem"):
        done = subprocess.run([sys.executable, "-m", name, "--help"], capture_output=True, text=True, cwd=root)
        assert done.returncode == 2 and done.stdout == ""
        assert done.stderr == f"python -m {name} is now: python -m telemu.{name} (or: telemu {name})\n"


@pytest.mark.realtime
def test_ctl_into_a_closed_pipe_is_quiet(tmp_path):
    import socket

    ports = []
    for _ in range(5):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        ports.append(s)
    bind, slave_bind, control, peer, slave_peer = (f"127.0.0.1:{s.getsockname()[1]}" for s in ports)
    for s in ports[:3]:
        s.close()
    netem = subprocess.Popen([sys.executable, "-m", "telemu.netem", "--bind", bind, "--peer", peer, "--slave-bind",
                              slave_bind, "--slave-peer", slave_peer, "--control", control, "--duration",
                              "20", "--out", str(tmp_path)])
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            done = subprocess.run(f"{sys.executable} -m telemu.cli ctl {control} stats | head -n 2",
                                  shell=True, capture_output=True, text=True, timeout=30)
            if done.stdout:
                break
            time.sleep(0.2)
        assert done.stdout.count("\n") == 2 and done.stderr == ""
    finally:
        netem.terminate()
        netem.wait(timeout=10)
        for s in ports[3:]:
            s.close()
