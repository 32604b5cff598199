"""Ready, then go (common/readiness.py): the epoch is fixed only once every process is ready.

The gate and the go's decoder against hand-built messages; then real
processes: a run that waits for its slowest process and is not moved by
forged readies, a process not ready in time that stops the run before its
epoch, a standalone process that cannot make its --epoch-ns, and a waiting
process that takes its starter's go and nothing else.
"""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import pytest

from telemu.common import auth
from telemu.common.readiness import (
    GO_RESEND_NS,
    READY_MARGIN_NS,
    START_MARGIN_NS,
    NotReady,
    StartGate,
    check_ahead,
    go_message,
    read_go,
)
from telemu.common.recording import read_columns

SLOW_PLUGIN = '''
import sys
import time

from telemu.master.example_plugin import SmithPD


def slow(setup):
    """A plugin that takes plugin_args.prepare_s to build, in a run's own processes only."""
    if "--wait-for-go" in sys.argv:
        time.sleep(setup.master.plugin_args["prepare_s"])
    return SmithPD(setup)
'''


def sealed(message, key=None):
    return auth.seal(key, msgpack.packb(message, use_bin_type=True))


def test_a_go_is_read_only_when_it_is_this_runs_and_whole():
    key = auth.derive(b"secret", "local", run_id="r1")
    good = go_message("r1", 5_000_000_000)
    assert read_go(sealed(good, key), key, "r1") == 5_000_000_000
    assert read_go(sealed(good), None, "r1") == 5_000_000_000
    for bad in (sealed(good), sealed(good, auth.derive(b"secret", "local", run_id="r0")),  # unsealed, other run's key
                sealed(go_message("r0", 5_000_000_000), key), sealed({**good, "event": "ready"}, key),
                sealed({**good, "epoch_ns": -1}, key), sealed({**good, "epoch_ns": 2**63}, key),
                sealed({**good, "epoch_ns": 1.5e9}, key), sealed({**good, "epoch_ns": True}, key),
                sealed([good], key), sealed(good, key)[:-1], b"", b"\xc1" * 40, sealed(good, key) + b"x" * 600):
        assert read_go(bad, key, "r1") is None


def test_the_gate_fixes_the_epoch_after_the_last_ready_and_resends_the_go_to_the_silent():
    gate = StartGate(("netem", "slave", "master"), "r1", launched_ns=0)
    gate.heard("netem", {"p": "netem", "event": "preparing", "what": "loading its compiled loop"}, 10)
    assert gate.waiting_for()[0] == ("netem", "loading its compiled loop")
    for i, name in enumerate(("netem", "slave")):
        gate.heard(name, {"p": name, "event": "ready", "loop": "compiled"}, 100 + i)
    gate.heard("master", {"p": "master", "event": "armed"}, 150)  # before any go: means nothing
    gate.heard("master", {"p": "master", "k": 3}, 160)  # telemetry, not a start event
    assert not gate.all_ready and gate.waiting_for() == [("master", "starting Python")]
    assert gate.to_send(200) == []  # no epoch yet
    gate.heard("master", {"p": "master", "event": "ready", "loop": "Python: a plugin"}, 2_000)
    assert gate.all_ready and gate.fix_epoch(2_500) == 2_500 + START_MARGIN_NS
    assert gate.fix_epoch(9_999) == 2_500 + START_MARGIN_NS  # fixed once
    assert gate.to_send(2_600) == ["netem", "slave", "master"]
    gate.heard("slave", {"p": "slave", "event": "armed"}, 2_700)
    assert gate.to_send(2_600 + GO_RESEND_NS - 1) == []
    assert gate.to_send(2_600 + GO_RESEND_NS) == ["netem", "master"]
    assert gate.ready_after_s() == {"netem": 100e-9, "slave": 101e-9, "master": 2_000e-9}


def test_an_epoch_given_too_close_or_past_is_refused_with_the_reason():
    check_ahead(10 * READY_MARGIN_NS, 0)
    for now, said in ((10 * READY_MARGIN_NS - 1, "ms before"), (10 * READY_MARGIN_NS + 2_000_000_000, "s after")):
        with pytest.raises(NotReady, match=said):
            check_ahead(10 * READY_MARGIN_NS, now)


def _write_plugin(where: Path) -> dict[str, str]:
    where.mkdir(parents=True, exist_ok=True)
    (where / "slow_plugin.py").write_text(SLOW_PLUGIN)
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(where), os.environ.get("PYTHONPATH", "")])}


def _run(out: Path, prepare_s: float, *extra: str, env=None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "telemu.cli", "run", "--headless", "--duration", "3", "--out", str(out),
         "--set", "run.late_tick_limit=1.0",  # what is judged here is the start, not this machine's ticks
         "--set", "master.configuration='plugin'", "--set", "master.plugin='slow_plugin:slow'",
         "--set", f"master.plugin_args={{prepare_s = {prepare_s}}}", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _processes_with(text: str) -> list[int]:
    """Live processes whose command line mentions `text`."""
    out = []
    for pid in os.listdir("/proc"):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if text.encode() in f.read():
                    out.append(int(pid))
        except (OSError, ValueError):
            pass
    return out


@pytest.mark.realtime
def test_the_run_waits_for_its_slowest_process_and_forged_readies_do_not_start_it(tmp_path):
    env = _write_plugin(tmp_path / "plugin")
    out = tmp_path / "run"
    proc = _run(out, 2.0, env=env)
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    forged = 0
    try:
        while not (out / "processes.json").is_file():
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        telemetry = ("127.0.0.1", json.loads((out / "processes.json").read_text())["telemetry_port"])
        launched = time.monotonic()
        while time.monotonic() - launched < 1.5:  # the master is still building its plugin
            for name in ("master", "slave", "netem"):
                stranger.sendto(sealed({"p": name, "event": "ready", "pid": 1, "loop": "compiled"}), telemetry)
                stranger.sendto(sealed({"p": name, "event": "armed"}), telemetry)
                forged += 2
            time.sleep(0.01)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        stranger.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    started = json.loads((out / "processes.json").read_text())
    # Its first ready counts: a forged one taken for it would have come within the first 1.5 s.
    assert started["ready_after_s"]["master"] >= 2.0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["telemetry_rejected"] >= forged
    assert summary["slave_safe_hold_ticks"] == 0 and summary["master_degraded_ticks"] == 0
    assert summary["start"]["loops"]["master"].startswith("Python:")  # a plugin runs in Python, said before the epoch
    assert "master ready after" in stdout and "all ready" in stdout


@pytest.mark.realtime
def test_a_process_not_ready_within_the_bound_stops_the_run_before_the_epoch(tmp_path):
    env = _write_plugin(tmp_path / "plugin")
    out = tmp_path / "run"
    began = time.monotonic()
    # The others are ready well within the bound, even on a busy machine; the master never is.
    proc = _run(out, 600.0, "--set", "run.ready_timeout_s=10", env=env)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, stderr
    assert time.monotonic() - began < 75
    said = [line for line in stderr.splitlines() if "did not start" in line]
    assert len(said) == 1 and said[0].endswith("run.ready_timeout_s): master (building its core)"), stderr
    assert not out.exists()  # no run directory that looks like a run
    assert "Traceback" not in stderr + stdout
    deadline = time.monotonic() + 10
    while _processes_with(str(out)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _processes_with(str(out)) == []  # no process outlives the run that did not start


def _slave(out: Path, *extra: str) -> list[str]:
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    port = peer.getsockname()[1]
    peer.close()
    return [sys.executable, "-m", "telemu.slave", "--bind", "127.0.0.1:0", "--peer", f"127.0.0.1:{port}",
            "--config", "paper-asp-noload", "--clock", "monotonic", "--duration", "1", "--out", str(out), *extra]


@pytest.mark.realtime
def test_a_standalone_process_that_cannot_be_ready_before_its_epoch_says_so_and_exits_1(tmp_path):
    epoch = time.monotonic_ns() + 5_000_000  # 5 ms: no process is ready that soon
    done = subprocess.run(_slave(tmp_path, "--epoch-ns", str(epoch)), capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 1
    assert done.stderr.count("\n") == 1 and "the epoch given by --epoch-ns" in done.stderr, done.stderr
    assert len(read_columns(tmp_path / "slave.csv")["k"]) == 0  # it never ticked


@pytest.mark.realtime
def test_a_waiting_process_takes_only_its_starters_go_for_its_run(tmp_path):
    key_file = tmp_path / "key"
    key_file.write_bytes(b"the run's secret")
    key = auth.derive(b"the run's secret", "local", run_id="run-7")
    starter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    starter.bind(("127.0.0.1", 0))
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    out = tmp_path / "slave"
    proc = subprocess.Popen(_slave(out, "--wait-for-go", "--run-id", "run-7", "--key-file", str(key_file),
                                   "--telemetry", f"127.0.0.1:{starter.getsockname()[1]}"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        readable, _, _ = select.select([starter], [], [], 120)
        assert readable, "the slave never said ready"
        while True:  # what it says while it prepares, then ready
            data, slave_at = starter.recvfrom(4096)
            message = msgpack.unpackb(auth.unseal(key, data))
            if message.get("event") == "ready":
                break
        assert message["p"] == "slave" and message["loop"]
        soon = time.monotonic_ns() + 1_000_000_000
        stranger.sendto(sealed(go_message("run-7", soon), key), slave_at)  # not from the starter
        starter.sendto(sealed(go_message("run-7", soon), auth.derive(b"a guess", "local", run_id="run-7")), slave_at)
        starter.sendto(sealed(go_message("run-6", soon), key), slave_at)  # another run's
        starter.sendto(b"\x00" * 64, slave_at)
        time.sleep(0.3)
        assert proc.poll() is None  # still waiting
        starter.sendto(sealed(go_message("run-7", time.monotonic_ns() + 300_000_000), key), slave_at)
        _stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        starter.close()
        stranger.close()
    assert proc.returncode == 0, stderr
    stats = json.loads((out / "slave_stats.json").read_text())
    assert stats["refused_before_go"] == {"foreign": 1, "refused": 3}
    assert stats["ticks"] == 1000


@pytest.mark.realtime
def test_a_waiting_process_with_no_go_gives_up_after_its_bound(tmp_path):
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        done = subprocess.run(_slave(tmp_path, "--wait-for-go", "--run-id", "x", "--set", "run.ready_timeout_s=1",
                                     "--telemetry", f"127.0.0.1:{silent.getsockname()[1]}"),
                              capture_output=True, text=True, timeout=120)
    finally:
        silent.close()
    assert done.returncode == 1 and "no go from the starter" in done.stderr and "Traceback" not in done.stderr
