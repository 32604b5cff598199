"""The compiled real-time loops (master/compiled_loop.py, slave/compiled_loop.py) against the cores.

The loop's codec and receive path are held to the cores' on every kind of
datagram an attacker or a network could produce, and on senders replacing
each other; real processes show that the loops run, that the cores replaying
what the loops read write the rows the loops wrote, byte for byte, and that
an attack the loop refuses changes nothing, as the cores would refuse it.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
import time
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from telemu.common import codec
from telemu.common.adaptive import schedule
from telemu.common.codec import Kind, crc32
from telemu.common.compiled_batch import ARRIVAL_META, views
from telemu.common.compiled_codes import STATUSES
from telemu.common.compiled_wire import accept, encode
from telemu.common.endpoint import session_state
from telemu.common.recording import read_columns
from telemu.common.regulator import STATS_FIELDS, play, regulator_state
from telemu.ctl import ask
from telemu.master.core import MasterCore
from telemu.slave.core import SlaveCore
from tests.conftest import preset
from tests.harness import P1_MARGIN, Session, check_netem_records, telemu_here, unattacked, write_config


def buffer(data: bytes = b"") -> tuple:
    bufs = views(np.zeros(2048 // 8))
    bufs[0][:len(data)] = np.frombuffer(data, np.uint8)
    return bufs


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=1500))
def test_the_crc_is_zlibs(data):
    u8 = buffer(data)[0]
    assert crc32(u8, len(data)) == zlib.crc32(data)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from([Kind.CONTROL, Kind.FEEDBACK]), st.integers(0, 2**32 - 1), st.integers(0, 10**6),
       st.integers(-2**63, 2**63 - 1), st.lists(st.floats(allow_nan=False), min_size=64, max_size=64),
       st.none() | st.tuples(st.integers(-2**63, 2**63 - 1), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1)))
def test_an_encoded_datagram_is_the_codecs_byte_for_byte(kind, session, k, send_time, values, block):
    """With and without a schedule block (the adaptive regulator's)."""
    width = codec.SAMPLE_WIDTH[kind]
    history = np.array(values).reshape(32, 2)[:, :width].copy()
    newest_first = [v for i in range(min(k + 1, 32)) for v in history[(k - i) % 32]]
    buf = buffer()
    n = encode(buf, int(kind), session, k, send_time, history, k, (block is not None, *(block or (0, 0, 0))))
    assert buf[0][:n].tobytes() == codec.encode(kind, session, k, send_time, newest_first, None, block)


def genuine(kind: Kind, session: int, seq: int, sent_at: int, value: float, **extra) -> bytes:
    width = codec.SAMPLE_WIDTH[kind]
    count = min(seq + 1, 32)
    samples = [value + 0.001 * i for i in range(count) for _ in range(width)]
    return codec.encode(kind, session, seq, sent_at, samples, **extra)


STRANGE = st.one_of(
    st.builds(lambda v: ("stranger", 0, v), st.floats(-0.9, 0.9)),
    st.builds(lambda v: ("absurd", 0, v), st.sampled_from([50.0, -1e308, 1e9])),
    *(st.just((what, 0, 0.1)) for what in ("other_kind", "schedule", "tagged", "stale", "huge_seq")),
    st.builds(lambda b: ("flipped", b, 0.2), st.integers(0, 8 * 28 - 1)),
    st.builds(lambda b: ("junk", b, 0.0), st.binary(max_size=600)),
)
"""What else may arrive: a stranger's datagrams, absurd values, the wrong kind, a schedule block, a
wrong tag, a stale send time, a sequence id beyond 2^63, a flipped bit, junk."""
TICKS = 1200


def arrivals(kind: Kind, seed: int, loss: float, strange: list, T_ns: int) -> list[tuple[int, str, bytes]]:
    """(tick it arrives before, what, bytes): the live sender's datagram of every tick, lost with
    `loss`, delayed 0..600 ticks (L is 400: some come late) and now and then duplicated; and the
    strange ones at their ticks. In the order they arrive."""
    other = Kind.FEEDBACK if kind == Kind.CONTROL else Kind.CONTROL
    width = codec.SAMPLE_WIDTH[kind]
    rng = np.random.default_rng(seed)
    out = []
    for seq in range(TICKS):
        copies = 0 if rng.random() < loss else 2 if rng.random() < 0.05 else 1
        value = float(np.sin(seq / 50.0) * 0.8)
        for _ in range(copies):
            out.append((seq + int(rng.integers(0, 600)), len(out), "live", genuine(kind, LIVE, seq, seq * T_ns, value)))
    for at, (what, b, value) in strange:
        seq, sent_at = max(0, at - 400), at * T_ns if what != "stale" else at * T_ns - 10**10
        data = {"stranger": lambda: genuine(kind, 0xBAD, seq, sent_at, value),
                "absurd": lambda: genuine(kind, LIVE, seq, sent_at, value),
                "other_kind": lambda: genuine(other, LIVE, seq, sent_at, value),
                "schedule": lambda: genuine(kind, LIVE, seq, sent_at, value, schedule=(seq, 400, 400)),
                "tagged": lambda: genuine(kind, LIVE, seq, sent_at, value, key=b"k" * 32)[:-16]
                + bytes(16),  # a wrong tag: without a key only the CRC counts
                "stale": lambda: genuine(kind, 0xBAD, seq, sent_at, value),
                "huge_seq": lambda: codec.encode(kind, LIVE, 2**63 + seq, sent_at, [value] * width),
                "flipped": lambda: genuine(kind, LIVE, seq, sent_at, value),
                "junk": lambda: b}[what]()
        if what == "flipped":
            data = bytes(data[:b // 8]) + bytes([data[b // 8] ^ (1 << (b % 8))]) + data[b // 8 + 1:]
        out.append((at, len(out), what, data))
    return [(at, what, data) for at, _, what, data in sorted(out)]


LIVE = 0x5EED


@pytest.mark.slow
@pytest.mark.parametrize("kind", [Kind.CONTROL, Kind.FEEDBACK])
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), loss=st.sampled_from([0.0, 0.1, 0.6]),
       strange=st.lists(st.tuples(st.integers(0, TICKS - 1), STRANGE), max_size=30))
def test_the_loops_receive_path_decides_as_the_core_and_plays_the_same(kind, seed, loss, strange):
    """Each datagram goes to the core's Inbox and to `accept`: the verdicts agree (accepted is
    ok or dup; refused is any other status), and so do the regulators, tick by tick (played seq
    and value, and every count), until the first datagram the loop leaves to the core."""
    config = preset("paper-asp-noload")
    core = SlaveCore(config.slave_setup, 7) if kind == Kind.CONTROL else MasterCore(config.master_setup, 7)
    inbound = config.timing.inbound(config.control_ticks if kind == Kind.CONTROL else config.feedback_ticks)
    receive = receiver_pair(core, inbound, kind, config)
    T_ns = config.timing.T_ns
    width = codec.SAMPLE_WIDTH[kind]
    for tick, what, data in arrivals(kind, seed, loss, strange, T_ns):
        while core.next_tick < tick:  # both play the ticks in between
            k = core.next_tick
            core.next_tick += 1
            played = core.regulator.play(k)
            rx = receive.rx
            seq_played, _ = play(rx, k)
            assert seq_played == played.seq
            assert tuple(rx.held) == ((played.value,) if width == 1 else tuple(played.value))
        theirs, ours = receive(data, tick * T_ns + 50_000)
        assert ours == theirs, what
        if what == "huge_seq":
            assert ours[2] == "implausible"  # beyond MAX_SEQ: forged


class receiver_pair:
    """A core's Inbox and the compiled `accept` with its own receiver, fed the same datagrams:
    calling it returns each one's Arrival and what `accept` recorded, after checking that both
    regulators and session states agree."""

    def __init__(self, core, inbound, kind: Kind, config):
        plant = config.plant
        self.core, self.inbound, self.kind = core, inbound, kind
        self.rx = regulator_state(inbound.delay_ticks, codec.SAMPLE_WIDTH[kind], inbound.cells, inbound.mode)
        self.limits = np.array([plant.i_max_A] if kind == Kind.CONTROL else [plant.max_angle_rad,
                                                                              plant.max_speed_rad_s])
        self.session = session_state()
        self.record = np.zeros(1, ARRIVAL_META)[0]
        self.schedule = schedule(config.timing)

    def __call__(self, data: bytes, now: int) -> tuple[tuple, tuple]:
        core, inbound, record = self.core, self.inbound, self.record
        arrival = core.inbox.receive(data, core.next_tick, now)
        status = accept(buffer(data), len(data), now, core.next_tick, int(self.kind), self.limits, inbound.fresh_ns,
                        inbound.takeover_ns, self.session, self.rx, self.schedule, record)
        seq = int(np.uint64(np.int64(record["seq"]))) if len(data) >= 24 else -1
        ours = (seq, int(record["session"]), STATUSES[status], int(record["delay_ns"]))
        assert STATUSES[int(record["status"])] == ours[2]
        stats, inbox = core.regulator.stats, core.inbox
        assert {f: int(self.rx.scalars[0][f]) for f in STATS_FIELDS} == {f: getattr(stats, f) for f in STATS_FIELDS}
        assert {s: int(n) for s, n in zip(STATUSES, self.session.counts, strict=True) if n} == dict(inbox.counts)
        session = self.session.scalars[0]
        assert (int(session["peer"]), int(session["resyncs"])) == (inbox.peer_session or 0, inbox.resyncs)
        return (arrival.seq, arrival.session, str(arrival.status), arrival.delay_ns), ours


@settings(max_examples=60, deadline=None)
@given(events=st.lists(st.tuples(st.sampled_from([0, 1, 3, 200, 499, 500, 700, 2500]), st.sampled_from([1, 2, 3]),
                                 st.integers(-3, 40), st.sampled_from([0, 0, 0, 2500])), max_size=120))
def test_senders_replacing_each_other_are_judged_as_the_cores_judge_them(events):
    """Three sender sessions taking turns, with silences around takeover_ms (500), sequence ids
    that go back as well as forward, and stale send times: each datagram's status and Arrival,
    the regulator and the session state (peer, resyncs, counts) agree with the core's after every
    datagram: live sessions, pending candidates, takeovers, retired sessions, not fresh."""
    config = preset("paper-asp-noload")
    core = SlaveCore(config.slave_setup, 7)
    inbound = config.timing.inbound(config.control_ticks)
    receive = receiver_pair(core, inbound, Kind.CONTROL, config)
    now_ms, seqs = 0, {1: 0, 2: 0, 3: 0}
    for gap_ms, sender, step, stale_ms in events:
        now_ms += gap_ms
        seqs[sender] = max(0, seqs[sender] + step)
        data = genuine(Kind.CONTROL, sender, seqs[sender], (now_ms - stale_ms) * 1_000_000, 0.1)
        theirs, ours = receive(data, now_ms * 1_000_000)
        assert ours == theirs


def test_a_takeover_and_its_straggler_go_as_the_cores_rules_say():
    """Sender 1 lives, sender 2 is refused while it does, then pends after 1 falls silent, takes
    over with its 8th datagram in order (a resync), and 1's stragglers are an old session; a new
    sender must be fresh (fresh_ms 2000)."""
    config = preset("paper-asp-noload")
    core = SlaveCore(config.slave_setup, 7)
    receive = receiver_pair(core, config.timing.inbound(config.control_ticks), Kind.CONTROL, config)

    def send(sender: int, seq: int, at_ms: int, sent_ms: int | None = None) -> str:
        sent_ms = at_ms if sent_ms is None else sent_ms
        theirs, ours = receive(genuine(Kind.CONTROL, sender, seq, sent_ms * 1_000_000, 0.1), at_ms * 1_000_000)
        assert ours == theirs
        return ours[2]

    assert [send(1, seq, seq) for seq in range(3)] == ["ok"] * 3
    assert send(2, 0, 10) == "live_session" and send(1, 3 - 1, 11) == "dup"
    assert [send(2, seq, 600 + seq) for seq in range(8)] == ["pending"] * 7 + ["ok"]
    assert send(1, 3, 609) == "old_session" and core.inbox.resyncs == 1
    assert send(3, 0, 5000, sent_ms=5000 - 2001) == "not_fresh"  # sent more than fresh_ms before it arrived
    assert send(3, 1, 5000, sent_ms=5000 - 1999) == "pending"


def test_only_the_last_16_replaced_sessions_are_remembered_as_the_core_remembers_them():
    """20 senders take over in turn: a straggler from the 1st is no longer known as retired (the
    live session refuses it), one from the 10th still is; each verdict is the core's."""
    config = preset("paper-asp-noload")
    core = SlaveCore(config.slave_setup, 7)
    receive = receiver_pair(core, config.timing.inbound(config.control_ticks), Kind.CONTROL, config)

    def send(sender: int, seq: int, at_ms: int) -> str:
        theirs, ours = receive(genuine(Kind.CONTROL, sender, seq, at_ms * 1_000_000, 0.1), at_ms * 1_000_000)
        assert ours == theirs
        return ours[2]

    for sender in range(1, 21):
        at = sender * 1000
        assert [send(sender, seq, at + seq) for seq in range(8)][-1] == "ok"
    assert core.inbox.resyncs == 19
    assert send(1, 8, 20_010) == "live_session" and send(10, 8, 20_011) == "old_session"


def telemu(*args: str, timeout: float = 120):
    return subprocess.run([sys.executable, "-m", "telemu.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def loop_stats(run, name: str) -> dict:
    return json.loads((run / f"{name}_stats.json").read_text())


@pytest.mark.realtime
def test_telemu_run_runs_all_three_compiled_and_the_cores_replay_its_rows_byte_for_byte(tmp_path):
    """Every impairment at once, and netem asked for its stats twice while it runs: the three
    loops run compiled to the end, and the cores, handed what each endpoint read at the tick it
    read it, write the master's and the slave's rows exactly as the loops wrote them."""
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "telemu.cli", "run", "example-harsh-network", "--headless",
                             "--duration", "5", "--set", "run.late_tick_limit=1.0", "--out", str(run)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_ticks(run, 2000)
        address = ("127.0.0.1", json.loads((run / "processes.json").read_text())["ports"]["netem_control"])
        for _ in range(2):  # asked from here: a new `telemu ctl` process takes seconds to start on a busy machine
            reply = ask(address, {"op": "stats"}, None, 5.0)
            assert isinstance(reply, dict) and reply["links"]["master_to_slave"]["stats"]["received"], reply
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stdout + stderr
    for name in ("master", "slave"):
        stats = loop_stats(run, name)
        assert stats["loop"] == {"compiled": True, "compiled_ticks": 5000, "fallback_tick": None,
                                 "python_because": ""}, name
        assert stats["rows"] == 5000 and stats["received"] > 3000, stats
    assert sum(loop_stats(run, "slave")["rejected"].values()) > 0  # netem corrupts what goes to the slave
    netem = loop_stats(run, "netem")
    assert netem["loop"]["compiled"] and netem["loop"]["fallback_s"] is None, netem["loop"]
    assert netem["control_requests"] == 2 and netem["early"] == 0
    links = netem["links"]["master_to_slave"]
    assert links["lost"] and links["duplicated"] and links["corrupted"]  # the impairments happened
    check_netem_records(run)
    said = " ".join(stdout.split())  # the console wraps long lines
    assert "loops: master compiled, slave compiled, netem compiled" in said
    replayed = telemu_here("sim", "--replay", str(run), "--out", str(tmp_path / "replay"))
    assert replayed.returncode == 0 and "= 0.000e+00 rad" in replayed.stdout, replayed.stdout + replayed.stderr
    for rows in ("master.csv", "slave.csv"):
        written = (run / rows).read_text().splitlines()
        assert written[0].endswith(",lateness_us") and len(written) == 5001, rows
        without_lateness = [line.rsplit(",", 1)[0] for line in written]
        assert (tmp_path / "replay" / rows).read_text().splitlines() == without_lateness, rows


def wait_for_ticks(run, ticks: int, timeout_s: float = 40.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if (run / "slave.csv").is_file() and (run / "slave.csv").stat().st_size > ticks * 80:
            return
        time.sleep(0.05)
    raise AssertionError(f"{run} never reached {ticks} ticks")


DRIFTING = ["regulator.mode='adaptive'", "regulator.control_delay_ms=200.0", "regulator.feedback_delay_ms=200.0",
            "regulator.adaptive={margin_ms=100.0, lower_after_ms=1500.0, window_ms=1500.0}",
            *(f"netem.{d}.{key}" for d in ("master_to_slave", "slave_to_master")
              for key in ("delay={kind='uniform', min_ms=80.0, max_ms=140.0}",
                          "delay_drift=[[1.5, 0.0], [3.0, 250.0], [5.0, 250.0], [6.0, 0.0]]")),
            "netem.master_to_slave.corrupt=0.02", "run.late_tick_limit=1.0"]
"""The delay drifting up by 250 ms and back within 6 s: the adaptive regulator raises L and lowers it."""


@pytest.mark.realtime
def test_the_adaptive_regulator_runs_compiled_in_real_time_and_the_cores_replay_its_rows(tmp_path):
    """Master and slave on their compiled loops, schedule blocks on the wire both ways: L raised
    with the drift on both sides, and the cores, handed what each endpoint read, write the master's
    and the slave's rows exactly as the loops wrote them."""
    config = write_config(tmp_path / "in", "baseline-sp", [*DRIFTING, "run.duration_s=8.0"])
    run = tmp_path / "run"
    done = telemu("run", str(config), "--headless", "--out", str(run), timeout=180)
    assert done.returncode == 0, done.stdout + done.stderr
    said = " ".join(done.stdout.split())
    assert "loops: master compiled, slave compiled, netem compiled" in said, said
    master, slave = loop_stats(run, "master"), loop_stats(run, "slave")
    for stats in (master, slave):
        assert stats["loop"]["compiled_ticks"] == 8000 and stats["switch_count"] >= 2, stats["loop"]
    assert max(s["delay"] for s in slave["switches"]) >= 400, slave["switches"]  # raised with the drift
    assert master["decided_switches"] and master["late_switches"] == 0
    replayed = telemu_here("sim", "--replay", str(run), "--out", str(tmp_path / "replay"))
    assert replayed.returncode == 0 and "= 0.000e+00 rad" in replayed.stdout, replayed.stdout + replayed.stderr
    for rows in ("master.csv", "slave.csv"):
        without_lateness = [line.rsplit(",", 1)[0] for line in (run / rows).read_text().splitlines()]
        assert (tmp_path / "replay" / rows).read_text().splitlines() == without_lateness, rows


@pytest.mark.realtime
def test_run_loop_python_runs_the_cores_loop_and_says_so(tmp_path):
    run = tmp_path / "run"
    done = telemu("run", "--headless", "--duration", "2", "--set", "run.late_tick_limit=1.0",
                  "--set", "run.loop='python'", "--out", str(run))
    assert done.returncode == 0, done.stdout + done.stderr
    for name in ("master", "slave", "netem"):
        loop = loop_stats(run, name)["loop"]
        assert loop["compiled"] is False and loop["python_because"] == 'run.loop = "python"'
    assert 'master Python (run.loop = "python")' in done.stdout


@pytest.mark.realtime
def test_a_forged_sequence_id_is_refused_by_the_loop_and_an_empty_datagram_goes_through_netem_compiled(tmp_path):
    """From the live session, a sequence id beyond 2^63 to the slave, and an empty datagram to
    netem: the slave's loop refuses the first as implausible, as the cores do, and runs on
    compiled; netem's loop forwards the second, as its pair would, and runs on compiled too; the
    trajectory is the unattacked one."""
    config = write_config(tmp_path / "run", "paper-asp-noload", P1_MARGIN + ["run.duration_s=4.0"])
    session = Session(tmp_path / "run", str(config), 4.0)
    session.start()
    try:
        session.wait_until(1.5)
        live = codec.decode(session.relay.to_slave[-1])
        now_ns = round(session.seconds_in() * 1e9)
        session.relay.inject_to_slave(codec.encode(Kind.CONTROL, live.session, 2**63 + 5, now_ns, [0.0]))
        session.relay.inject_to_master(b"")
        codes = session.finish()
    finally:
        session.kill()
    assert codes == {"master": 0, "slave": 0, "netem": 0}
    slave = loop_stats(tmp_path / "run" / "slave", "slave")
    assert slave["loop"]["compiled"] is True and slave["loop"]["compiled_ticks"] == 4000, slave["loop"]
    assert slave["rejected"] == {"implausible": 1}
    with open(tmp_path / "run" / "slave" / "slave_arrivals.csv") as f:
        refused = [row["seq"] for row in csv.DictReader(f) if row["status"] == "implausible"]
    assert refused == [str(2**63 + 5)]  # logged as the core logs it: the u64 from the header
    assert loop_stats(tmp_path / "run" / "master", "master")["loop"]["compiled_ticks"] == 4000
    netem = loop_stats(tmp_path / "run" / "netem", "netem")["loop"]
    assert netem["compiled"] and netem["fallback_s"] is None, netem
    check_netem_records(tmp_path / "run" / "netem")
    with open(tmp_path / "run" / "netem" / "netem.csv") as f:
        assert sum(row["seq"] == "-1" for row in csv.DictReader(f)) == 1  # the empty one, logged as the pair logs it
    truncated = read_columns(tmp_path / "run" / "master" / "master_arrivals.csv", ("status",))["status"]
    assert list(truncated).count("truncated") == 1  # netem forwarded it; the master refused it
    s = session.slave_columns("theta_act", "state")
    assert np.array_equal(s["theta_act"], unattacked(config)) and set(s["state"]) == {"RUNNING"}
    assert math.isfinite(float(s["theta_act"][-1]))
