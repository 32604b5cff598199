"""`telemu probe` (telemu/probe.py, telemu/probe_analysis.py): the analysis against replies whose
fates are known; ping's and irtt's own output (recorded here on loopback: tests/data); the wire
refusing what is not a probe; and, end to end, probing through netem set to known laws recovers
them (a KS test, the loss within its binomial interval), and the trace it writes, replayed by netem
in virtual time, gives the same statistics."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from telemu.common.recording import read_columns
from telemu.probe import FORWARD_BYTES, MAGIC, PROBE, PROBE_HEAD, REVERSE_BYTES, read_probe, read_reply
from telemu.probe_analysis import Reply, analyse, bursts_of, from_irtt, from_ping
from telemu.starter import Starter
from tests.harness import free_socket

DATA = Path(__file__).parent / "data"
stats = pytest.importorskip("scipy.stats")


def window_of(received: set[int], echo: int) -> int:
    return sum(1 << i for i in range(min(64, echo + 1)) if echo - i in received)


def test_the_analysis_places_each_loss_duplicate_and_reordering_in_its_direction():
    """10 probes 1 ms apart, 20 ms forward and 30 ms back, the listener's clock 5 ms ahead: probes
    3 and 4 lost on the way out, the reply to probe 1 lost on the way back, probe 8 arriving twice,
    probe 6 overtaken by 7, and the reply to probe 2 overtaken by 5's."""
    t1 = np.arange(10, dtype=np.int64) * 1_000_000
    arrivals = [0, 1, 2, 5, 7, 6, 8, 8, 9]  # the listener's order
    received: set[int] = set()
    replies = []
    for n, k in enumerate(arrivals):
        received.add(k)
        t2 = int(t1[k]) + 20_000_000 + 5_000_000
        t3 = t2 + 100
        replies.append(Reply(n, k, t2, t3, t3 + 30_000_000 - 5_000_000, window_of(received, k)))
    lost_back = {1}  # reply 1 answers probe 1: later replies' windows still say it arrived
    came = [r for r in replies if r.reply_seq not in lost_back]
    came[2], came[3] = came[3], came[2]  # reply 3 (probe 5) before reply 2 (probe 2)
    m = analyse(t1, came, 0.001)
    assert (m.forward.lost, m.forward.unknown, m.forward.bursts) == (2, 0, [2])
    assert m.forward.duplicates == 1 and m.forward.reordered == 1
    assert (m.reverse.sent, m.reverse.lost, m.reverse.reordered) == (9, 1, 1)
    assert m.offset is None  # 10 ms of probes: no two seconds of floors
    assert np.all(m.forward.delays_ms == 25.0) and np.all(m.reverse.delays_ms == 25.0)  # raw: no offset to take out
    assert bursts_of(np.array([1, 1, 0, 1, 0, 0, 1, 1, 1], bool)) == [2, 1, 3]


def test_a_clock_offset_is_taken_out_of_both_directions():
    rng = np.random.default_rng(5)
    n, theta = 3000, 7.0  # 3 s at 1 kHz
    t1 = np.arange(n, dtype=np.int64) * 1_000_000
    forward = rng.uniform(10, 50, n)
    back = rng.uniform(10, 30, n)
    replies = [Reply(k, k, int(t1[k] + (forward[k] + theta) * 1e6), int(t1[k] + (forward[k] + theta) * 1e6),
                     int(t1[k] + (forward[k] + back[k]) * 1e6), (1 << min(64, k + 1)) - 1) for k in range(n)]
    m = analyse(t1, replies, 0.001)
    assert m.offset is not None and abs(m.offset.offset_ms - theta) < 0.1
    assert np.max(np.abs(m.forward.delays_ms - forward)) < 0.1 and np.max(np.abs(m.reverse.delays_ms - back)) < 0.1


def test_pings_output_gives_halved_round_trips_and_its_gaps_as_loss():
    text = (DATA / "ping-loopback.txt").read_text()
    m = from_ping(text)
    assert m.forward.sent == 20 and m.forward.lost == 0 and m.caveat.startswith("ping measures round trips")
    assert m.forward.delays_ms[0] == pytest.approx(0.024 / 2)
    gappy = "\n".join(line for line in text.splitlines() if "icmp_seq=5 " not in line and "icmp_seq=6 " not in line)
    m = from_ping(gappy)
    assert m.forward.sent == 20 and m.forward.lost == round((1 - np.sqrt(1 - 2 / 20)) * 20)
    with pytest.raises(ValueError, match="fewer than two"):
        from_ping("PING nowhere\nRequest timeout for icmp_seq 0\n")


def test_irtts_json_gives_its_one_way_delays_and_losses_by_direction():
    data = json.loads((DATA / "irtt-loopback.json").read_text())
    m = from_irtt(data)
    trips = data["round_trips"]
    assert m.source == "irtt" and m.forward.sent == len(trips) and m.forward.lost == 0
    assert m.forward.delays_ms[0] == pytest.approx(trips[0]["delay"]["send"] / 1e6 - (m.offset.offset_ms if m.offset
                                                                                       else 0.0))
    for i, lost in ((3, "true_up"), (4, "true_down"), (5, "true_down")):
        trips[i] = {"seqno": i, "lost": lost}
    m = from_irtt(data)
    assert (m.forward.lost, m.reverse.lost, m.reverse.sent) == (1, 2, len(trips) - 1)
    for bad in ({"round_trips": "x"}, {"round_trips": [{"lost": "maybe"}]}, {"round_trips": [{"lost": "false"}] * 3}):
        with pytest.raises(ValueError):
            from_irtt(bad)


def test_with_a_key_only_a_probe_or_reply_sealed_with_it_is_read():
    from telemu.common import auth
    from telemu.probe import REPLY, REPLY_HEAD, seal

    key, other = auth.derive(b"k" * 32, "probe"), auth.derive(b"j" * 32, "probe")
    probe = bytearray(FORWARD_BYTES)
    PROBE_HEAD.pack_into(probe, 0, MAGIC, PROBE, 3, 99)
    sealed = seal(probe, key)
    assert len(sealed) == FORWARD_BYTES and read_probe(sealed, key) == (3, 99)
    assert read_probe(sealed, other) is None and read_probe(bytes(probe), key) is None
    reply = bytearray(REVERSE_BYTES)
    REPLY_HEAD.pack_into(reply, 0, MAGIC, REPLY, 0, 1_000, 3, 900, 1)
    assert read_reply(seal(reply, key), key) == (0, 1_000, 3, 900, 1)
    REPLY_HEAD.pack_into(reply, 0, MAGIC, REPLY, 0, 800, 3, 900, 1)  # sent before its probe came
    assert read_reply(seal(reply, key), key) is None


def test_a_reply_with_timestamps_no_clock_gives_is_left_out():
    t1 = np.arange(2000, dtype=np.int64) * 1_000_000
    replies = [Reply(k, k, int(t1[k]) + 10_000_000, int(t1[k]) + 10_000_000, int(t1[k]) + 20_000_000, 1)
               for k in range(2000)]
    forged = [Reply(2000 + i, 5, 10**15, 10**15, 10**15 + 1, 1) for i in range(10)]  # hours ahead
    m = analyse(t1, replies + forged, 0.001)
    assert m.offset is not None and abs(m.offset.offset_ms) < 1e-9
    assert m.forward.delays_ms.max() == pytest.approx(10.0) and m.forward.duplicates == 0


def test_anything_but_a_probe_or_a_reply_is_refused():
    good = bytearray(FORWARD_BYTES)
    PROBE_HEAD.pack_into(good, 0, MAGIC, PROBE, 7, 123)
    assert read_probe(bytes(good)) == (7, 123)
    assert read_probe(bytes(good) + b"x") is None and read_probe(bytes(good[:-1])) is None
    assert read_probe(b"XXXX" + bytes(good[4:])) is None
    assert read_reply(bytes(good)) is None and read_reply(bytes(REVERSE_BYTES)) is None
    wrong_kind = bytearray(good)
    wrong_kind[4] = 9
    assert read_probe(bytes(wrong_kind)) is None


@pytest.mark.realtime
def test_a_listener_answers_its_peer_only(tmp_path):
    ports = [free_socket() for _ in range(2)]
    listen_port, peer_port = (s.getsockname()[1] for s in ports)
    for s in ports:
        s.close()
    listener = subprocess.Popen([sys.executable, "-m", "telemu", "probe", "--listen", f"127.0.0.1:{listen_port}",
                                 "--peer", f"127.0.0.1:{peer_port}"], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    try:
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        stranger.settimeout(0.2)
        peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        peer.bind(("127.0.0.1", peer_port))
        peer.settimeout(0.2)
        probe = bytearray(FORWARD_BYTES)
        answered = None
        deadline = time.monotonic() + 60
        while answered is None and time.monotonic() < deadline:  # until the listener is up
            PROBE_HEAD.pack_into(probe, 0, MAGIC, PROBE, 0, time.time_ns())
            stranger.sendto(bytes(probe), ("127.0.0.1", listen_port))
            peer.sendto(bytes(probe), ("127.0.0.1", listen_port))
            try:
                answered = read_reply(peer.recv(2048))
            except TimeoutError:
                pass
        assert answered is not None and answered[2] == 0
        with pytest.raises(TimeoutError):
            stranger.recv(2048)  # never answered
    finally:
        listener.terminate()
        listener.wait(timeout=30)


@pytest.mark.realtime
def test_probing_through_netem_recovers_its_laws_and_the_trace_replays_them(tmp_path):
    """netem between prober and listener: out U[50, 250] ms with 5 % loss, back U[50, 150] ms with
    2 % (one floor both ways, as the offset estimate assumes). 3 s of probes at 1 kHz. The delays
    netem drew (its own record) pass a KS test against each law; the probe's delays are what netem
    did to the packets, quantile by quantile, to within the hand-over's few ms on a busy host (a
    KS test of the probe's 3 000 delays against the law would also judge how late this host ran);
    each loss count passes its binomial test. Then emulate.toml in virtual time: netem's delays
    drawn from the trace pass a two-sample KS test against the probe's."""
    config = tmp_path / "link.toml"
    config.write_text('base = "paper-asp-noload"\n'
                      '[netem.master_to_slave]\ndelay = { kind = "uniform", min_ms = 50.0, max_ms = 250.0 }\n'
                      'loss = { kind = "bernoulli", p = 0.05 }\n'
                      '[netem.slave_to_master]\ndelay = { kind = "uniform", min_ms = 50.0, max_ms = 150.0 }\n'
                      'loss = { kind = "bernoulli", p = 0.02 }\n')
    socks = [free_socket() for _ in range(4)]
    prober, netem_a, netem_b, listener = (s.getsockname()[1] for s in socks)
    for s in socks:
        s.close()
    at = lambda port: f"127.0.0.1:{port}"  # noqa: E731
    starter = Starter(("netem",))
    (tmp_path / "netem").mkdir()
    netem = subprocess.Popen([sys.executable, "-m", "telemu.netem", "--config", str(config), "--bind", at(netem_a),
                              "--peer", at(prober), "--slave-bind", at(netem_b), "--slave-peer", at(listener),
                              "--clock", "monotonic", "--duration", "10", "--out", str(tmp_path / "netem"),
                              *starter.arguments("netem")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    answer = subprocess.Popen([sys.executable, "-m", "telemu", "probe", "--listen", at(listener), "--peer",
                               at(netem_b)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        epoch = starter.go({"netem": netem})  # once netem is ready
        time.sleep(max(0.0, (epoch - time.monotonic_ns()) / 1e9))  # it forwards from its epoch
        out = tmp_path / "probe"
        run = subprocess.run([sys.executable, "-m", "telemu", "probe", at(netem_a), "--bind", at(prober),
                              "--duration", "3", "--linger", "1", "--config", str(config), "--out", str(out)],
                             capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, run.stdout + run.stderr + ((netem.poll() is not None and netem.stdout.read()) or "")
    finally:
        for p in (netem, answer):
            p.terminate()
            p.wait(timeout=30)
        starter.close()
    report = json.loads((out / "probe.json").read_text())
    forward = read_columns(out / "forward.csv")["delay_ms"]
    reverse = read_columns(out / "reverse.csv")["delay_ms"]
    did = read_columns(tmp_path / "netem" / "netem.csv", ["direction", "arrival_ns", "scheduled_ns", "released_ns",
                                                           "outcome"])
    quantiles = np.linspace(0.05, 0.95, 19)
    for direction, measured, law in (("master_to_slave", forward, stats.uniform(50, 200)),
                                     ("slave_to_master", reverse, stats.uniform(50, 100))):
        kept = (did["direction"] == direction) & (did["outcome"] == "delivered")
        drawn = (did["scheduled_ns"][kept] - did["arrival_ns"][kept]) / 1e6
        assert stats.kstest(drawn, law.cdf).pvalue > 1e-3, direction
        held = (did["released_ns"][kept] - did["arrival_ns"][kept]) / 1e6
        gap = np.abs(np.quantile(measured, quantiles) - np.quantile(held, quantiles))
        assert gap.max() < 5.0, (direction, gap.round(2).tolist())
    for d, p in (("forward", 0.05), ("reverse", 0.02)):
        r = report[d]
        assert stats.binomtest(r["lost"], r["sent"] - r["unknown"], p).pvalue > 1e-3, r
        low, high = r["loss_interval_999"]
        assert low <= p <= high
    assert abs(report["clock_offset"]["offset_ms"]) < 1.0  # one host: the clocks agree
    assert (out / "histogram.png").stat().st_size > 1000 and (out / "forward.dist").read_text().startswith("# This")
    sim = subprocess.run([sys.executable, "-m", "telemu", "sim", str(out / "emulate.toml"), "--duration", "4",
                          "--out", str(tmp_path / "replayed")], capture_output=True, text=True, timeout=300)
    assert sim.returncode == 0, sim.stdout + sim.stderr
    fates = read_columns(tmp_path / "replayed" / "netem.csv", ["direction", "arrival_ns", "scheduled_ns", "outcome"])
    kept = (fates["direction"] == "master_to_slave") & (fates["outcome"] == "delivered")
    drawn = (fates["scheduled_ns"][kept] - fates["arrival_ns"][kept]) / 1e6
    assert stats.ks_2samp(drawn, forward).pvalue > 1e-3
    lost = np.sum((fates["direction"] == "master_to_slave") & (fates["outcome"] == "lost"))
    total = np.sum(fates["direction"] == "master_to_slave")
    assert stats.binomtest(int(lost), int(total), report["forward"]["loss_rate"]).pvalue > 1e-3
