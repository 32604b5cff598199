"""Every port is a trust boundary (docs/security.md): attacks on real processes, on loopback.

Each test runs a real session under P1 conditions, attacks it, and then
asserts that the slave's trajectory is bit-identical to the same config run
in virtual time without the attack, that no process stopped, and that what
was refused was counted.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from telemu.common import codec
from telemu.common.codec import Kind
from telemu.common.recording import read_columns
from telemu.master.operator import encode as operator_command
from tests.harness import P1_MARGIN, Session, control, pause, telemu_here, unattacked, write_config

pytestmark = pytest.mark.realtime  # every test here starts real processes

DURATION_S = 4.0


def telemu(*args, timeout=300):  # a first call compiles the engine: minutes on a loaded 2-core VM
    return subprocess.run([sys.executable, "-m", "telemu.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


NOT_JUDGED = ("--set", "run.late_tick_limit=1.0")
"""These tests judge behaviour, not whether this shared VM held 1 kHz: a run is not ended with
exit 1 for late ticks (the rule has its own test)."""


def launch(out: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "telemu.cli", "run", "--headless", *NOT_JUDGED, "--out", str(out),
                             *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_file(path: Path, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.is_file() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert path.is_file(), path


def wait_for_rows(path: Path, rows: int, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.is_file() and path.stat().st_size > rows * 60:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path} never reached {rows} rows")


def session_of(tmp_path: Path, name: str, key_file: Path | None = None, duration_s: float = DURATION_S):
    config = write_config(tmp_path / name, "paper-asp-noload", P1_MARGIN + [f"run.duration_s={duration_s}"])
    return Session(tmp_path / name, str(config), duration_s, key_file), config


def arrivals(out: Path, receiver: str):
    return read_columns(out / receiver / f"{receiver}_arrivals.csv", ("status", "session"))


def assert_untouched(session: Session, codes: dict[str, int], config: Path) -> None:
    """Every process finished, and the slave moved exactly as the unattacked run, never held."""
    assert codes == {"master": 0, "slave": 0, "netem": 0}
    s = session.slave_columns("theta_act", "state")
    assert np.array_equal(s["theta_act"], unattacked(config)) and set(s["state"]) == {"RUNNING"}


def live_session(session: Session):
    """1.5 s in: the genuine control and feedback datagrams last seen, the time and the tick."""
    session.wait_until(1.5)
    genuine = codec.decode(session.relay.to_slave[-1])
    feedback = codec.decode(session.relay.to_netem[-1])
    return genuine, feedback, round(session.seconds_in() * 1e9), round(session.seconds_in() * 1000)


def test_on_the_network_path_forged_and_absurd_datagrams_move_nothing(tmp_path):
    session, config = session_of(tmp_path, "unkeyed")
    session.start()
    try:
        genuine, feedback, now_ns, k = live_session(session)
        # A new "master": one datagram, then a stream, each fresh and at full current.
        for i in range(60):
            session.relay.inject_to_slave(codec.encode(Kind.CONTROL, 0xBAD, k + i, now_ns, [7.5]))
        # The live session itself, with an absurd but finite current, and with NaN.
        session.relay.inject_to_slave(codec.encode(Kind.CONTROL, genuine.session, k + 300, now_ns, [1e308]))
        session.relay.inject_to_slave(codec.encode(Kind.CONTROL, genuine.session, k + 301, now_ns, [math.nan]))
        # The same against the master's feedback: a new "slave", and an absurd angle.
        for i in range(60):
            session.relay.inject_to_master(codec.encode(Kind.FEEDBACK, 0xBAD, k + i, now_ns, [5.0, 0.0]))
        session.relay.inject_to_master(codec.encode(Kind.FEEDBACK, feedback.session, k + 300, now_ns,
                                                    [1e308, 0.0]))
        codes = session.finish()
    finally:
        session.kill()
    assert codes == {"master": 0, "slave": 0, "netem": 0}
    s = session.slave_columns("theta_act", "state")
    assert np.array_equal(s["theta_act"], unattacked(config))
    assert set(s["state"]) == {"RUNNING"}
    master = read_columns(tmp_path / "unkeyed" / "master" / "master.csv", ("state",))
    assert set(master["state"]) == {"RUNNING"}
    for receiver in ("slave", "master"):
        statuses = list(arrivals(tmp_path / "unkeyed", receiver)["status"])
        assert statuses.count("live_session") == 60 and statuses.count("implausible") == 1
    assert list(arrivals(tmp_path / "unkeyed", "slave")["status"]).count("non_finite") == 1
    stats = json.loads((tmp_path / "unkeyed" / "slave" / "slave_stats.json").read_text())
    assert stats["resyncs"] == 0 and stats["rejected"]["live_session"] == 60


def test_schedule_blocks_out_of_range_or_missing_move_nothing(tmp_path):
    """The adaptive regulator's schedule block (docs/adaptive.md) from the live session itself:
    absurd delays, a switch tick far away or negative, a block missing, an acknowledgement of a
    switch never announced. Each is refused as implausible; no switch happens."""
    config = write_config(tmp_path / "adaptive", "paper-asp-noload",
                          P1_MARGIN + [f"run.duration_s={DURATION_S}", "regulator.mode='adaptive'"])
    session = Session(tmp_path / "adaptive", str(config), DURATION_S)
    session.start()
    try:
        genuine, feedback, now_ns, k = live_session(session)
        to_slave = [(k + 500, 65535, 400), (10**15, 500, 400), (-7, 500, 400), (k + 500, 100, 400), None]
        for i, block in enumerate(to_slave):
            session.relay.inject_to_slave(codec.encode(Kind.CONTROL, genuine.session, k + 300 + i, now_ns,
                                                       [0.0], schedule=block))
        to_master = [(k + 10**6, 0, 0), (-1, 10**9, 0), (-1, 0, 10**9), None]
        for i, block in enumerate(to_master):
            session.relay.inject_to_master(codec.encode(Kind.FEEDBACK, feedback.session, k + 300 + i, now_ns,
                                                        [0.0, 0.0], schedule=block))
        codes = session.finish()
    finally:
        session.kill()
    assert_untouched(session, codes, config)
    for receiver, sent in (("slave", to_slave), ("master", to_master)):
        assert list(arrivals(tmp_path / "adaptive", receiver)["status"]).count("implausible") == len(sent)
        stats = json.loads((tmp_path / "adaptive" / receiver / f"{receiver}_stats.json").read_text())
        assert stats["switch_count"] == 0 and stats["delay_ticks"] == 400


def test_with_a_key_a_datagram_recorded_in_an_earlier_run_is_never_accepted(tmp_path):
    key = tmp_path / "key"
    key.write_bytes(b"the same secret, run after run\n")
    earlier, _ = session_of(tmp_path, "earlier", key, duration_s=2.0)
    earlier.start()
    try:
        earlier.finish()
    finally:
        earlier.kill()
    recorded = earlier.relay.to_slave + earlier.relay.to_netem
    assert len(recorded) == 128
    session, config = session_of(tmp_path, "attacked", key)
    session.start()
    try:
        session.wait_until(1.5)
        for data in earlier.relay.to_slave:  # genuine datagrams, under the same secret
            session.relay.inject_to_slave(data)
        for data in earlier.relay.to_netem:
            session.relay.inject_to_master(data)
        now_ns = round(session.seconds_in() * 1e9)
        forged = codec.encode(Kind.CONTROL, 0xBAD, 10**6, now_ns, [7.5], key=b"a guess")
        session.relay.inject_to_slave(forged)
        session.relay.inject_to_slave(session.relay.to_slave[-1])  # this run's own, again
        codes = session.finish()
    finally:
        session.kill()
    assert_untouched(session, codes, config)
    slave = json.loads((tmp_path / "attacked" / "slave" / "slave_stats.json").read_text())
    master = json.loads((tmp_path / "attacked" / "master" / "master_stats.json").read_text())
    assert slave["rejected"]["bad_tag"] == 65 and master["rejected"]["bad_tag"] == 64
    assert slave["resyncs"] == master["resyncs"] == 0
    # Forged and replayed datagrams are counted apart: never more received than sent.
    assert slave["received"] <= master["sent"] and master["received"] <= slave["sent"]


def test_local_ports_refuse_every_stranger(tmp_path):
    key = tmp_path / "key"
    key.write_bytes(b"a run's secret")
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-noload", "--duration", "6", "--key-file", str(key),
                  *[a for o in P1_MARGIN for a in ("--set", o)])
    try:
        wait_for_rows(run / "slave.csv", 1000)
        info = json.loads((run / "processes.json").read_text())
        ports, telemetry_port = info["ports"], info["telemetry_port"]
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        until = time.monotonic() + 2.0
        sent = 0
        while time.monotonic() < until:
            for junk in (msgpack.packb({"p": "slave", "k": 1, "underruns": 1.5}),
                         msgpack.packb({"p": "slave", "k": 2, "theta_act": math.nan}),
                         os.urandom(200)):
                stranger.sendto(junk, ("127.0.0.1", telemetry_port))
            stranger.sendto(operator_command(10**9, 100.0), ("127.0.0.1", ports["operator"]))
            stranger.sendto(msgpack.packb({"r": 100.0}), ("127.0.0.1", ports["operator"]))
            stranger.sendto(b"[" * 5000, ("127.0.0.1", ports["netem_control"]))
            stranger.sendto(json.dumps({"op": "set", "direction": "master_to_slave",
                                        "config": {"loss": {"kind": "bernoulli", "p": 1.0}}}).encode(),
                            ("127.0.0.1", ports["netem_control"]))
            sent += 1
            time.sleep(0.002)
        stranger.sendto(b'{"op": "stats"}', ("127.0.0.1", ports["netem_control"]))
        stranger.settimeout(0.5)
        with pytest.raises(socket.timeout):
            stranger.recv(65536)  # keyed: no reply to a stranger at all
        _stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["telemetry_rejected"] > sent and set(summary["exit_codes"].values()) == {0}
    master = json.loads((run / "master_stats.json").read_text())
    assert master["operator_foreign"] > sent and master["operator_commands"] == 0
    netem = json.loads((run / "netem_stats.json").read_text())
    assert netem["control"]["served"] == 0
    assert netem["links"]["master_to_slave"]["lost"] == 0
    r = read_columns(run / "master.csv", ("r",))["r"]
    assert np.abs(r).max() <= 1.0
    theta = read_columns(run / "slave.csv", ("theta_act",))["theta_act"]
    assert np.array_equal(theta, unattacked(run / "config.toml"))


def test_netem_control_refuses_what_it_cannot_run_and_a_flood_starves_nothing(tmp_path):
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-noload", "--duration", "7", *[a for o in P1_MARGIN for a in ("--set", o)])
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    secret = tmp_path / "shadow"
    secret.write_text("hunter2:$6$salt$hash:19000:0:99999:7:::\n")
    try:
        wait_for_rows(run / "slave.csv", 1000)
        address = ("127.0.0.1", json.loads((run / "processes.json").read_text())["ports"]["netem_control"])
        changes = ("delay={kind='constant', delay_ms=1e308}", "delay={kind='pareto', shape=0.001}",
                   "rate_kbps=1e-300", "queue_limit=1000000000000",
                   f"delay={{kind='trace', path='{fifo}'}}", f"delay={{kind='trace', path='{secret}'}}")
        refused = [control(address, "set", "master_to_slave", change) for change in changes]
        # A flood of requests, and a small request that would reflect a large reply.
        flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        until = time.monotonic() + 2.0
        while time.monotonic() < until:
            flood.sendto(b'{"op": "stats"}', address)
        flood.settimeout(0.3)
        replies = []
        try:
            while True:
                replies.append(flood.recv(65536))
        except TimeoutError:
            pass
        _stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    for code, reply in refused:
        assert code == 1 and reply["ok"] is False and "hunter2" not in json.dumps(reply), reply
    assert all(len(r) <= 3 * len(b'{"op": "stats"}') for r in replies)
    assert proc.returncode == 0, stderr
    netem = json.loads((run / "netem_stats.json").read_text())
    assert netem["control"]["rate_limited"] > 1000 and netem["stopped_by"] == "SIGTERM"
    summary = json.loads((run / "summary.json").read_text())
    assert all(d["underruns"] == 0 for d in summary["directions"].values())
    theta = read_columns(run / "slave.csv", ("theta_act",))["theta_act"]
    assert np.array_equal(theta, unattacked(run / "config.toml"))


def test_a_stalled_master_is_replayed_exactly(tmp_path):
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-gravity", "--duration", "7")
    try:
        wait_for_rows(run / "master.csv", 2000)
        pause(json.loads((run / "processes.json").read_text())["master"], 2.0)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    feedback = read_columns(run / "master_arrivals.csv", ("tick", "seq"))
    assert (feedback["seq"] >= feedback["tick"]).sum() > 500  # it caught up on a backlog
    done = telemu_here("sim", "--replay", str(run), "--out", str(tmp_path / "replay"))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "= 0.000e+00 rad" in done.stdout and "met another fate" not in done.stdout


def test_a_killed_slave_and_a_stall_are_reported_as_they_happened(tmp_path):
    run = tmp_path / "run"
    proc = launch(run, "paper-asp-noload", "--duration", "5", "--set", "run.late_tick_limit=0.05")
    try:
        wait_for_rows(run / "slave.csv", 1500)
        info = json.loads((run / "processes.json").read_text())
        pause(info["master"], 1.0)  # a fifth of the master's ticks start a whole tick late
        os.kill(info["slave"], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1
    summary = json.loads((run / "summary.json").read_text())
    slave = summary["processes"]["slave"]
    assert slave["stopped_by"] == "killed by SIGKILL" and slave["exit_code"] == -9
    assert 1000 < slave["ticks"] == summary["ticks_executed"]["slave"] < 5000
    assert summary["processes"]["master"]["stopped_by"] == "duration"
    assert not summary["realtime_ok"] and any(w.startswith("master: ") for w in summary["warnings"])
    assert any("slave left no stats" in w for w in summary["warnings"])
    assert "not real time" in stdout + stderr


def _can_mount_tmpfs(where: Path) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(where)],
                        capture_output=True).returncode == 0
    return ok


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB file system, as a full disk is soon."""
    where = tmp_path / "small"
    if shutil.which("mount") is None or not _can_mount_tmpfs(where):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    yield where
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


def test_a_full_disk_ends_the_run_cleanly_and_says_why(small_disk):
    run = small_disk / "run"
    proc = launch(run, "paper-asp-noload", "--duration", "40")
    _stdout, stderr = proc.communicate(timeout=90)
    assert proc.returncode == 1
    assert "No space left on device" in stderr and "Traceback" not in stderr
    # What could be written is kept: complete rows up to the failure.
    rows = (run / "slave.csv").read_bytes().split(b"\n")
    assert len(rows) > 1000 and all(r.count(b",") == rows[0].count(b",") for r in rows[1:-1])


def test_an_unwritable_or_occupied_out_is_refused_before_anything_starts(tmp_path, small_disk):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    done = telemu("run", "--headless", "--duration", "2", "--out", str(blocker / "run"))
    assert done.returncode == 2 and done.stderr.startswith("telemu: --out: ") and "Traceback" not in done.stderr
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    start = time.monotonic()
    done = telemu("sim", "--duration", "600", "--out", str(small_disk / "run"))
    assert done.returncode == 2 and "--out" in done.stderr and "Read-only" in done.stderr
    assert time.monotonic() - start < 10  # refused before computing ten minutes of run
    done = telemu("run", "--headless", "--duration", "2", "--out", str(small_disk / "run"))
    assert done.returncode == 2 and "--out" in done.stderr
    occupied = tmp_path / "occupied"
    assert telemu("sim", "--duration", "1", "--out", str(occupied)).returncode == 0
    done = telemu("sim", "--duration", "1", "--out", str(occupied))
    assert done.returncode == 2 and "already holds a telemu run" in done.stderr
    assert telemu("sim", "--duration", "1", "--out", str(occupied), "--force").returncode == 0
