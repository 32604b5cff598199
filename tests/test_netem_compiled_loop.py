"""netem's compiled real-time loop (netem/compiled_loop.py) against its pair, on real sockets.

The loop writes the fates itself, and hands its state to the NetemPair when
the Python loop takes over. Here a live stream goes through the loop for
real, and after every batch the pair is handed the same events: the fates
the loop would write must be the pair's, in the pair's order, and each
direction's state as the loop would hand it over must be the Link's, field
for field (queue, counters, models, generator, counts). A pair handed the
loop's state then goes on exactly as the pair that saw everything, also
after a live control request changes a link.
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
from telemu.common.compiled_batch import PYTHON
from telemu.common.config import RunConfig
from telemu.common.directions import DIRECTIONS
from telemu.common.process import SO_TIMESTAMPNS
from telemu.netem.compiled_loop import compiled_netem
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
        """A few datagrams each way, of different sizes, and now and then one too short for a header."""
        for _ in range(3):
            self.k += 1
            values = [0.5] * 2 * (1 + self.k % 4)
            self.master.sendto(codec.encode(codec.Kind.CONTROL, 7, self.k, self.k, values),
                               self.wires.master_side.getsockname())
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


def states(pair: NetemPair) -> list:
    return [pair.links[d].state() for d in DIRECTIONS]


def loop_states(fast) -> list:
    return [fast.link_state(d) for d in range(len(DIRECTIONS))]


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
def test_the_loop_writes_the_pairs_fates_and_hands_over_the_pairs_state(tmp_path, name):
    setup = netem_setup(RunConfig(), configs(tmp_path)[name])
    stream = Stream()
    t0 = time.monotonic_ns()
    fast = compiled_netem(NetemPair(setup), stream.wires, "monotonic", t0)
    assert not isinstance(fast, str), fast
    fast.prepare()
    reference = NetemPair(setup)  # handed every event, as run.loop = "checked" does
    queued, outcomes, remembered = 0, [], set()
    try:
        for _ in range(250):
            stream.send()
            now = time.monotonic_ns()
            why = fast.run(now + 2_000_000, now + 4_000_000, 0, 1_000_000)
            assert why != PYTHON
            decided = fast.replay(reference, why)
            assert fast.fates_in_order() == decided
            assert loop_states(fast) == states(reference)
            resumed = NetemPair(setup)  # as if the Python loop took over here
            fast.hand_to(resumed)
            assert states(resumed) == states(reference)
            remembered |= {(d, s.loss_state, s.delay_state > 0) for d, s in enumerate(states(resumed))}
            outcomes += [f.outcome for f in decided]
            queued = max(queued, *(len(s.queue) for s in states(reference)))
            fast.clear()
            stream.drain()
        assert len(outcomes) > 1000 and queued > 3  # packets were queued at hand-overs, not only between
        every = {"delivered", "duplicate", "corrupted", "lost", "dropped"}
        assert set(outcomes) == (every if name == "every impairment, both ways" else every - {"dropped"})

        # Handed over in every state the models can be in: Gilbert-Elliott's bad one, a trace midway.
        if name == "every impairment, both ways":
            assert {(0, 1, False), (1, 1, False)} <= remembered
        else:
            assert (0, 0, True) in remembered
        # A pair handed the loop's state goes on as the reference does.
        later = time.monotonic_ns() - t0 + 5_000_000
        assert go_on(resumed, later) == go_on(copy.deepcopy(reference), later)

        # A live control request changed a link first: it applies as it would have in Python.
        changed = replace(setup.links["master_to_slave"], delay=UniformDelay(1.0, 3.0), duplicate=0.0)
        reconfigured = NetemPair(setup)
        reconfigured.reconfigure("master_to_slave", changed)
        fast.hand_to(reconfigured)
        reference.reconfigure("master_to_slave", changed)
        assert states(reconfigured) == states(reference)
        assert go_on(reconfigured, later) == go_on(reference, later)
    finally:
        stream.close()


def test_an_arrival_left_to_the_pair_is_the_pairs_first(tmp_path):
    """An empty datagram: the loop stops before scheduling it, and the pair handed the loop's
    state takes it, and whatever the wake decided before it, as the pair that saw everything."""
    setup = netem_setup(RunConfig(), configs(tmp_path)["every impairment, both ways"])
    stream = Stream()
    t0 = time.monotonic_ns()
    fast = compiled_netem(NetemPair(setup), stream.wires, "monotonic", t0)
    fast.prepare()
    reference = NetemPair(setup)
    try:
        for i in range(40):
            stream.send()
            if i == 39:
                stream.master.sendto(b"", stream.wires.master_side.getsockname())
            now = time.monotonic_ns()
            why = fast.run(now + 2_000_000, now + 4_000_000, 0, 1_000_000)
            decided = fast.replay(reference, why)
            assert fast.fates_in_order() == decided
            if why == PYTHON:
                break
            fast.clear()
        assert why == PYTHON
        resumed = NetemPair(setup)
        fast.hand_to(resumed, last_arrival=True)
        assert states(resumed) == states(reference)
        assert resumed.links["master_to_slave"].stats.received == reference.links["master_to_slave"].stats.received
        later = time.monotonic_ns() - t0 + 5_000_000
        assert go_on(resumed, later) == go_on(reference, later)
    finally:
        stream.close()


HAND_OVER_SCRIPT = """
import time
from telemu.common.config import RunConfig
from telemu.netem.compiled_loop import compiled_netem
from telemu.netem.config import LinkConfig, NetemConfig, netem_setup
from telemu.netem.models import ConstantDelay
from telemu.netem.pair import NetemPair
from tests.test_netem_compiled_loop import Stream

setup = netem_setup(RunConfig(), NetemConfig(LinkConfig(delay=ConstantDelay(60_000.0), seed=1),
                                             LinkConfig(delay=ConstantDelay(60_000.0), seed=2)))
stream = Stream()
fast = compiled_netem(NetemPair(setup), stream.wires, "monotonic", time.monotonic_ns())
fast.prepare()
for _ in range(800):
    stream.send()
    now = time.monotonic_ns()
    fast.run(now + 1_000_000, now + 2_000_000, 0, 500_000)
    fast.clear()
resumed = NetemPair(setup)
started = time.perf_counter()
fast.hand_to(resumed)
print(time.perf_counter() - started, *(len(resumed.links[d].state().queue) for d in resumed.links))
"""


@pytest.mark.slow
def test_handing_over_thousands_of_queued_datagrams_takes_milliseconds():
    """In a netem process that has not handed over yet, as a real one has not, the Python loop
    takes over 4800 queued datagrams without stalling the releases (reading the loop's heap
    through the interpreter had numba compile its iterator then: a quarter of a second)."""
    done = subprocess.run([sys.executable, "-c", HAND_OVER_SCRIPT], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parent.parent)
    assert done.returncode == 0, done.stderr
    took_s, *queued = done.stdout.split()
    assert queued == ["2400", "2400"] and float(took_s) < 0.15, done.stdout
