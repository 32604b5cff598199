"""The rendezvous (common/rendezvous.py): processes started in any order find each other over the
run's own sockets and agree on the epoch; a replayed hello, a stranger's, or a peer that never
answers cannot start or shift a run.

The state machine by hand, three processes wired in memory; then real processes on loopback.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from telemu.common import auth
from telemu.common.recording import read_columns
from telemu.common.rendezvous import (
    MAGIC,
    MARGIN_NS,
    Link,
    NoRendezvous,
    Rendezvous,
    read_hello,
    seal_hello,
)
from tests.harness import free_socket

RUN = "test-run"


def chain() -> tuple[Rendezvous, Rendezvous, Rendezvous]:
    return (Rendezvous("master", RUN, [Link("master")]),
            Rendezvous("netem", RUN, [Link("netem-master"), Link("netem-slave")]),
            Rendezvous("slave", RUN, [Link("slave")]))


def exchange(master: Rendezvous, netem: Rendezvous, slave: Rendezvous, now: int) -> None:
    """One round of hellos both ways on both hops, through the codec (seal, read)."""
    hops = ((master, master.links[0], netem, netem.links[0]), (slave, slave.links[0], netem, netem.links[1]))
    for a, a_link, b, b_link in hops:
        for sender, s_link, receiver, r_link in ((a, a_link, b, b_link), (b, b_link, a, a_link)):
            message = read_hello(seal_hello(sender.hello(s_link), None), None, RUN)
            assert message is not None and receiver.heard(r_link, message, now)
        a.lead(now)


def test_three_processes_agree_on_the_masters_epoch_and_finish_only_once_all_hold_it():
    master, netem, slave = chain()
    now = 10**12
    rounds = 0
    while not (master.done and netem.done and slave.done):
        exchange(master, netem, slave, now)
        rounds += 1
        assert rounds < 10
    assert master.epoch_ns == netem.epoch_ns == slave.epoch_ns == now + MARGIN_NS
    # and without netem: master and slave peers of each other
    master, slave = Rendezvous("master", RUN, [Link("master")]), Rendezvous("slave", RUN, [Link("slave")])
    for _ in range(4):
        for a, b in ((master, slave), (slave, master)):
            b.heard(b.links[0], read_hello(seal_hello(a.hello(a.links[0]), None), None, RUN), now)
        master.lead(now)
    assert master.done and slave.done and master.epoch_ns == slave.epoch_ns


def test_a_hello_that_does_not_echo_this_starts_nonce_says_nothing():
    """A replay of an earlier run's hello (every process ready, an epoch, everyone armed) is heard as
    the peer's presence and nothing more: no readiness, no epoch."""
    earlier_master, earlier_netem, earlier_slave = chain()
    for _ in range(6):
        exchange(earlier_master, earlier_netem, earlier_slave, 10**12)
    replay = read_hello(seal_hello(earlier_netem.hello(earlier_netem.links[1]), None), None, RUN)
    assert replay is not None and replay["epoch_ns"] is not None and replay["ready"] == ["master", "netem", "slave"]
    slave = Rendezvous("slave", RUN, [Link("slave")])
    assert slave.heard(slave.links[0], replay, 10**12)
    assert slave.epoch_ns is None and slave.ready == {"slave"} and not slave.done


def test_a_fresh_hello_with_another_epoch_or_one_too_close_is_refused():
    master, netem, slave = chain()
    for _ in range(6):
        exchange(master, netem, slave, 10**12)
    moved = dict(netem.hello(netem.links[1]), epoch_ns=slave.epoch_ns + 1)
    with pytest.raises(NoRendezvous, match="did the master start again"):
        slave.heard(slave.links[0], moved, 10**12)
    late = Rendezvous("slave", RUN, [Link("slave")])
    late.heard(late.links[0], dict(netem.hello(netem.links[1]), echo=""), 10**12)  # learns netem's nonce only
    assert late.epoch_ns is None
    with pytest.raises(NoRendezvous, match="too late"):
        late.heard(late.links[0], dict(netem.hello(netem.links[1]), echo=late.nonce), master.epoch_ns - 10**6)


def test_hellos_are_checked_field_by_field():
    hello = Rendezvous("netem", RUN, [Link("netem-slave")]).hello(Link("netem-slave"))
    key = auth.derive(b"k" * 32, "rendezvous", run_id=RUN)
    assert read_hello(seal_hello(hello, key), key, RUN) == hello
    assert read_hello(seal_hello(hello, key), None, RUN) is None  # a tag is not a hello without a key
    assert read_hello(seal_hello(hello, None), key, RUN) is None  # unsealed
    assert read_hello(seal_hello(hello, key), auth.derive(b"j" * 32, "rendezvous", run_id=RUN), RUN) is None
    assert read_hello(seal_hello(hello, None), None, "another-run") is None
    for bad in ({"p": "operator"}, {"nonce": "x"}, {"echo": 5}, {"ready": ["master"] * 4}, {"armed": ["eve"]},
                {"epoch_ns": True}, {"epoch_ns": -1}, {"epoch_ns": 2**63}, {"event": "go"}):
        assert read_hello(seal_hello({**hello, **bad}, None), None, RUN) is None, bad
    for junk in (b"", MAGIC, MAGIC + b"\xc1", MAGIC + b"x" * 600, b"\x02\x01\x00\x01" + bytes(30)):
        assert read_hello(junk, None, RUN) is None
    # a peer that is not who the link expects: netem's slave side hears the slave only
    netem = Rendezvous("netem", RUN, [Link("netem-slave")])
    assert not netem.heard(netem.links[0], dict(hello, p="master"), 0)


def _process(name: str, ports: dict[str, int], out: Path, *extra: str) -> list[str]:
    at = lambda n: f"127.0.0.1:{ports[n]}"  # noqa: E731
    where = {"master": ["--bind", at("master"), "--peer", at("netem_master")],
             "slave": ["--bind", at("slave"), "--peer", at("netem_slave")],
             "netem": ["--bind", at("netem_master"), "--peer", at("master"), "--slave-bind", at("netem_slave"),
                       "--slave-peer", at("slave")]}[name]
    return [sys.executable, "-m", f"telemu.{name}", *where, "--rendezvous", "--clock", "monotonic",
            "--out", str(out), *extra]


def _ports() -> dict[str, int]:
    socks = {n: free_socket() for n in ("master", "slave", "netem_master", "netem_slave")}
    ports = {n: s.getsockname()[1] for n, s in socks.items()}
    for s in socks.values():
        s.close()
    return ports


@pytest.mark.realtime
def test_processes_started_in_any_order_meet_and_run_from_one_epoch(tmp_path):
    """The slave first, the master last, seconds apart: each says whom it waits for; all three
    run from the same epoch, RUNNING throughout, each tick's control sample played."""
    ports = _ports()
    procs = {}
    for name in ("slave", "master", "netem"):
        procs[name] = subprocess.Popen(_process(name, ports, tmp_path, "--duration", "3"), stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True)
        time.sleep(1.0)
    outputs = {n: p.communicate(timeout=300)[0] for n, p in procs.items()}
    assert {n: p.returncode for n, p in procs.items()} == {"slave": 0, "master": 0, "netem": 0}, outputs
    assert "waiting for a hello from netem/master" in outputs["slave"]
    assert "waiting for" in outputs["master"] and "waiting for" in outputs["netem"]
    epochs = {n: json.loads((tmp_path / f"{n}_stats.json").read_text())["epoch_ns"] for n in procs}
    assert len(set(epochs.values())) == 1, epochs
    slave = read_columns(tmp_path / "slave.csv", ["state"])
    assert len(slave["state"]) == 3000 and set(slave["state"]) == {"RUNNING"}


@pytest.mark.realtime
def test_a_replayed_or_strangers_hello_cannot_start_a_process_and_no_answer_exits_1(tmp_path):
    """A keyed slave alone: from netem's address, an earlier run's hellos (sealed with the run's key,
    every process ready, an epoch a second ahead, all armed) every 50 ms; from another address,
    hellos that would echo its nonce. Neither starts it: after its bound it says whom it waited
    for, and exits 1."""
    ports = _ports()
    key_file = tmp_path / "key"
    key_file.write_bytes(b"s" * 32)
    key = auth.derive(auth.read_key(key_file), "rendezvous", run_id=RUN)
    netem_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    netem_side.bind(("127.0.0.1", ports["netem_slave"]))
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    earlier = chain()
    for _ in range(6):
        exchange(*earlier, 10**12)
    proc = subprocess.Popen(_process("slave", ports, tmp_path, "--duration", "2", "--key-file", str(key_file),
                                     "--run-id", RUN, "--set", "run.ready_timeout_s=4"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    heard = None
    netem_side.settimeout(0.05)
    while proc.poll() is None:
        hello = dict(earlier[1].hello(earlier[1].links[1]), epoch_ns=time.monotonic_ns() + 10**9)
        netem_side.sendto(seal_hello(hello, key), ("127.0.0.1", ports["slave"]))
        if heard is not None:  # a stranger who has seen the slave's hello echoes its nonce
            stranger.sendto(seal_hello(dict(hello, echo=heard["nonce"]), key), ("127.0.0.1", ports["slave"]))
        try:
            heard = read_hello(netem_side.recv(1024), key, RUN) or heard
        except TimeoutError:
            pass
    output = proc.communicate(timeout=60)[0]
    assert proc.returncode == 1, output
    assert heard is not None and heard["p"] == "slave" and heard["epoch_ns"] is None  # it never took one
    assert "no rendezvous within 4 s" in output and "master to be ready" in output
    assert not (tmp_path / "slave_stats.json").exists()  # it never ran


SCRIPT = Path(__file__).parent.parent / "scripts" / "netns.sh"


@pytest.fixture
def namespaces():
    """Three network namespaces joined by veth pairs (scripts/netns.sh), where the machine allows it."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root or CAP_NET_ADMIN")
    if shutil.which("ip") is None:
        pytest.skip("network namespaces need iproute2's ip")
    prefix = f"tm{os.getpid() % 100_000}"
    made = subprocess.run(["bash", str(SCRIPT), "up", prefix], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"this machine does not allow network namespaces: {made.stderr.strip()[:200]}")
    try:
        yield prefix
    finally:
        subprocess.run(["bash", str(SCRIPT), "down", prefix], check=True)


@pytest.mark.realtime
def test_three_hosts_in_namespaces_meet_and_the_slaves_clock_offset_is_found(tmp_path, namespaces):
    """master, netem and slave in three namespaces (10.9.1.1 | 10.9.1.2, 10.9.2.2 | 10.9.2.1), on
    the wall clock, through the rendezvous, the slave's clock told to run 3 ms ahead: RUNNING
    throughout, the slave's arm exactly as in virtual time (P1: no delay reaches L - 3 ms), and
    the offset found within 1 ms, through netem's U[100, 350] ms delays."""
    from tests.harness import P1_MARGIN, unattacked, write_config

    config = write_config(tmp_path, "paper-asp-noload", P1_MARGIN + ["run.duration_s=5"])
    commands = {
        "slave": ["--bind", "10.9.2.1:9000", "--peer", "10.9.2.2:9002", "--clock-offset-ms", "3"],
        "netem": ["--bind", "10.9.1.2:9001", "--peer", "10.9.1.1:9000", "--slave-bind", "10.9.2.2:9002",
                  "--slave-peer", "10.9.2.1:9000", "--duration", "6"],  # alone, it serves until told
        "master": ["--bind", "10.9.1.1:9000", "--peer", "10.9.1.2:9001"],
    }
    out = tmp_path / "run"
    procs = {name: subprocess.Popen(["ip", "netns", "exec", f"{namespaces}-{name}", sys.executable, "-m",
                                     f"telemu.{name}", *where, "--rendezvous", "--clock", "wall", "--config",
                                     str(config), "--out", str(out)],
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for name, where in commands.items()}
    try:
        outputs = {n: p.communicate(timeout=300)[0] for n, p in procs.items()}
    finally:
        for p in procs.values():
            p.kill()
    assert {n: p.returncode for n, p in procs.items()} == {"slave": 0, "netem": 0, "master": 0}, outputs
    slave = read_columns(out / "slave.csv", ["theta_act", "state"])
    assert set(slave["state"]) == {"RUNNING"}
    assert np.array_equal(slave["theta_act"], unattacked(config))
    found = subprocess.run([sys.executable, "-m", "telemu", "offset", str(out), "--config", str(config), "--json"],
                           capture_output=True, text=True)
    estimate = json.loads(found.stdout)
    assert abs(estimate["offset_ms"] - 3.0) < 1.0, estimate
    # 3 ms of the control direction's margin of about 50 ms (L T 400 ms, delays up to 350, less the
    # host's own latency, which a loaded 2-core machine has seen reach 13 ms): no warning
    margin = estimate["margins_ms"]["master_to_slave"]
    assert margin["margin"] > 20 and margin["taken"] == pytest.approx(3.0, abs=1.0)
    assert found.returncode == 0 and estimate["warning"] is None
