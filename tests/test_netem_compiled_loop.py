"""netem's compiled real-time loop (netem/compiled_loop.py) against its pair, on real sockets.

The loop runs the pair's own records with the same compiled path the Link
calls (netem/link_path.py), writes the fates itself, and leaves the pair
where the Python loop takes over. Here a live stream goes through the loop
for real, and after every batch a second pair is handed the same events by
the test: the fates the loop wrote must be that pair's, in its
order, and the records the same. The first pair then goes on exactly as the
second, also after a live control request changes a link.
"""

from __future__ import annotations

import copy
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import pytest

from telemu.common import codec
from telemu.common.compiled_batch import ARRIVAL, PYTHON
from telemu.common.config import RunConfig
from telemu.common.directions import DIRECTIONS
from telemu.common.process import SO_TIMESTAMPNS
from telemu.netem.compiled_loop import SENDERS, compiled_netem
from telemu.netem.config import LinkConfig, NetemConfig, netem_setup
from telemu.netem.models import BernoulliLoss, GilbertElliottLoss, NormalDelay, ParetoDelay, TraceDelay, UniformDelay
from telemu.netem.pair import NetemPair


def harsh(**extra) -> LinkConfig:
    return LinkConfig(delay=NormalDelay(mean_ms=6.0, std_ms=4.0), delay_correlation=0.25,
                      loss=GilbertElliottLoss(p=0.05, r=0.3, h=0.2, k=0.97), duplicate=0.1, corrupt=0.1,
                      rate_kbps=300.0, queue_limit=6, **extra)


def configs(tmp_path) -> dict[str, NetemConfig]:
    trace = tmp_path / "trace.txt"
    trace.write_text("\n".join(str(v) for v in (4.0, 9.5, 2.0, 7.25, 3.0)) + "\n")
    return {
        "every impairment, both ways": NetemConfig(harsh(seed=11), harsh(seed=12, reorder="fifo")),
        "trace and pareto": NetemConfig(
            LinkConfig(delay=TraceDelay(str(trace)), loss=BernoulliLoss(0.1), duplicate=0.2, seed=3),
            LinkConfig(delay=ParetoDelay(scale_ms=2.0, shape=1.5, max_ms=15.0), corrupt=0.3, seed=4)),
    }


class Stream:
    """Real sockets: the master's and the slave's, and netem's two, on loopback."""

    def __init__(self):
        def bound() -> socket.socket:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            return s

        self.master, self.slave, master_side, slave_side = bound(), bound(), bound(), bound()
        for s in (master_side, slave_side):  # as netem's reader asks (common/process.py)
            s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.wires = SimpleNamespace(master_side=master_side, slave_side=slave_side, control=None,
                                     master=self.master.getsockname(), slave=self.slave.getsockname())
        self.k = 0

    def send(self) -> None:
        """A few datagrams each way, of different sizes, and now and then one too short for a
        header, or empty."""
        for _ in range(3):
            self.k += 1
            values = [0.5] * 2 * (1 + self.k % 4)
            control = codec.encode(codec.Kind.CONTROL, 7, self.k, self.k, values) if self.k % 23 else b""
            self.master.sendto(control, self.wires.master_side.getsockname())
            data = codec.encode(codec.Kind.FEEDBACK, 9, self.k, self.k, values) if self.k % 17 else b"short"
            self.slave.sendto(data, self.wires.slave_side.getsockname())

    def drain(self) -> None:
        for s in (self.master, self.slave):
            while True:
                try:
                    s.recv(4096)
                except BlockingIOError:
                    break

    def close(self) -> None:
        for s in (self.master, self.slave, self.wires.master_side, self.wires.slave_side):
            s.close()


def snapshot(pair: NetemPair) -> list:
    """What each direction remembers, comparable across engines: its scalars, its queue in release
    order (the copies, not their slots), its bottleneck, its generator, its fates not yet taken."""
    out = []
    for d in DIRECTIONS:
        link = pair.links[d]
        record, s = link.record, link.record.scalars[0]
        heap = sorted(map(tuple, record.heap[:s["queued"]].tolist()))
        queue = [(release, order, *record.copies[slot].tolist()) for release, order, slot in heap]
        ring = [int(record.bottleneck[(s["bottleneck_head"] + j) % len(record.bottleneck)])
                for j in range(s["bottleneck_len"])]
        fields = {name: s[name].item() for name in s.dtype.names if name not in ("free", "fates", "bottleneck_head")}
        out.append((fields, queue, ring, link.rng.bit_generator.state))
    return out


def replay(fast, pair: NetemPair) -> list:
    """The batch's events handed to a pair of the test's own, in order (each arrival submitted, at
    each release its fates taken): the fates that pair decides, in the order it takes them."""
    decided = []
    for i, (kind, sender, at) in enumerate(fast.buffers.events[:fast.buffers.logged].tolist()):
        if kind == ARRIVAL:
            pair.submit(SENDERS[sender], fast.buffers.arrival(i), at)
        else:
            pair.release_due(at)
            decided.extend(pair.take_fates())
    return decided


def go_on(pair: NetemPair, start_ns: int) -> list:
    """The same datagrams and releases for a pair in Python: its fates."""
    for i in range(300):
        now = start_ns + i * 700_000
        pair.submit("master", codec.encode(codec.Kind.CONTROL, 7, 10_000 + i, now, [0.1] * (i % 3 + 1)), now)
        pair.submit("slave", codec.encode(codec.Kind.FEEDBACK, 9, 10_000 + i, now, [0.2, 0.3]), now + 1)
        pair.release_due(now + 2)
    pair.abandon_queued()
    return pair.take_fates()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["every impairment, both ways", "trace and pareto"])
def test_the_loop_writes_the_pairs_fates_and_the_pair_goes_on_from_where_it_left(tmp_path, name):
    """The loop runs the pair's own records; a second pair, handed every event by the Python
    driver, must decide the same fates in the same order and reach the same state after every
    batch. Handed back to Python, the first pair goes on as the second, also after a live
    control request changes a link."""
    setup = netem_setup(RunConfig(), configs(tmp_path)[name])
    stream = Stream()
    t0 = time.monotonic_ns()
    served = NetemPair(setup)
    fast = compiled_netem(served, stream.wires, "monotonic", t0)
    assert not isinstance(fast, str), fast
    fast.prepare()
    reference = NetemPair(setup)  # handed every event the loop logged
    queued, outcomes, short = 0, [], 0
    try:
        for _ in range(250):
            stream.send()
            now = time.monotonic_ns()
            why = fast.run(now + 2_000_000, now + 4_000_000, 0, 1_000_000)
            assert why != PYTHON
            decided = replay(fast, reference)
            assert fast.fates_in_order() == decided
            assert snapshot(served) == snapshot(reference)
            outcomes += [f.outcome for f in decided]
            short += sum(f.seq == -1 for f in decided)
            queued = max(queued, *(link.queued for link in reference.links.values()))
            fast.clear()
            stream.drain()
        assert len(outcomes) > 1000 and queued > 3  # packets were queued at batch ends, not only between
        every = {"delivered", "duplicate", "corrupted", "lost", "dropped"}
        assert set(outcomes) == (every if name == "every impairment, both ways" else every - {"dropped"})
        assert short > 0  # datagrams too short for a header, the empty one included, went through compiled
        fast.hand_to(served)  # the Python loop takes over
        assert snapshot(served) == snapshot(reference)
        later = time.monotonic_ns() - t0 + 5_000_000
        twin = copy.deepcopy(reference)
        assert go_on(served, later) == go_on(twin, later)

        # A live control request changes a link: it applies as it would have all along in Python.
        changed = replace(setup.links["master_to_slave"], delay=UniformDelay(1.0, 3.0), duplicate=0.0)
        served.reconfigure("master_to_slave", changed)
        twin.reconfigure("master_to_slave", changed)
        assert go_on(served, later + 10**9) == go_on(twin, later + 10**9)
    finally:
        stream.close()


def test_an_arrival_with_no_room_left_is_the_pairs_first(tmp_path):
    """With every slot of the loop's pool taken (copies queued for a minute), the loop stops
    before scheduling the next arrival, and the pair takes it, and whatever the wake decided
    before it, as the pair that saw everything."""
    long = LinkConfig(delay=UniformDelay(60_000.0, 60_001.0), duplicate=1.0, seed=5)
    setup = netem_setup(RunConfig(), NetemConfig(long, replace(long, seed=6)))
    stream = Stream()
    t0 = time.monotonic_ns()
    served = NetemPair(setup)
    fast = compiled_netem(served, stream.wires, "monotonic", t0)
    fast.prepare()
    reference = NetemPair(setup)
    try:
        for _ in range(1000):
            stream.send()
            now = time.monotonic_ns()
            why = fast.run(now + 2_000_000, now + 4_000_000, 0, 1_000_000)
            decided = replay(fast, reference)
            assert fast.fates_in_order() == decided
            if why == PYTHON:
                break
            fast.clear()
        assert why == PYTHON
        fast.hand_to(served, last_arrival=True)
        assert snapshot(served) == snapshot(reference)
        later = time.monotonic_ns() - t0 + 5_000_000
        assert go_on(served, later) == go_on(reference, later)
    finally:
        stream.close()


HAND_OVER_SCRIPT = """
import time
from telemu.common.config import RunConfig
from telemu.netem.compiled_loop import SENDERS, compiled_netem
from telemu.netem.config import LinkConfig, NetemConfig, netem_setup
from telemu.netem.models import ConstantDelay
from telemu.netem.pair import NetemPair
from tests.test_netem_compiled_loop import Stream

setup = netem_setup(RunConfig(), NetemConfig(LinkConfig(delay=ConstantDelay(60_000.0), seed=1),
                                             LinkConfig(delay=ConstantDelay(60_000.0), seed=2)))
stream = Stream()
fast_pair = NetemPair(setup)
fast = compiled_netem(fast_pair, stream.wires, "monotonic", time.monotonic_ns())
fast.prepare()
for _ in range(800):
    stream.send()
    now = time.monotonic_ns()
    fast.run(now + 1_000_000, now + 2_000_000, 0, 500_000)
    fast.clear()
pair = fast_pair
started = time.perf_counter()
fast.hand_to(pair)
print(time.perf_counter() - started, *(pair.links[d].queued for d in pair.links))
"""


@pytest.mark.slow
def test_handing_over_thousands_of_queued_datagrams_takes_milliseconds():
    """In a netem process that has not handed over yet, as a real one has not, the Python loop
    takes over 4800 queued datagrams without stalling the releases."""
    done = subprocess.run([sys.executable, "-c", HAND_OVER_SCRIPT], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parent.parent)
    assert done.returncode == 0, done.stderr
    took_s, *queued = done.stdout.split()
    assert queued == ["2400", "2400"] and float(took_s) < 0.15, done.stdout
