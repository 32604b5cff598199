"""The deadline waiter on a real event loop with a real socket (timing bounds are loose)."""

import socket
import threading
import time

import pytest

from telemu.common.ticker import DeadlineWaiter, Lateness, set_timer_slack


@pytest.mark.asyncio
async def test_never_returns_before_the_deadline_and_serves_datagrams_meanwhile():
    set_timer_slack(1)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    got: list[tuple[int, bytes]] = []

    def on_readable(sock):
        while True:
            try:
                got.append((time.monotonic_ns(), sock.recv(100)))
            except BlockingIOError:
                return

    waiter = DeadlineWaiter()
    start = time.monotonic_ns() + 20_000_000
    # Another thread sends 10 datagrams, each 0.3 ms after a deadline, mid-wait.
    send_times = [start + (20 * i + 10) * 1_000_000 + 300_000 for i in range(10)]
    sent_at: list[int] = []

    def sender():
        for t in send_times:
            while time.monotonic_ns() < t:
                time.sleep(0.0001)
            sent_at.append(time.monotonic_ns())
            tx.sendto(b"x", rx.getsockname())

    thread = threading.Thread(target=sender)
    thread.start()
    lateness = []
    for k in range(200):
        deadline = start + k * 1_000_000
        late = await waiter.wait(deadline, (rx,), on_readable)
        assert late >= 0 and time.monotonic_ns() >= deadline
        lateness.append(late)
    thread.join()
    assert len(got) == len(sent_at) == 10
    # Handed over by the wait itself, promptly (a loose sanity bound, not a figure).
    assert all(0 <= g[0] - s < 5_000_000 for g, s in zip(got, sent_at, strict=True))
    assert sorted(lateness)[len(lateness) // 2] < 1_000_000  # p50 well under a tick
    rx.close()
    tx.close()


@pytest.mark.asyncio
async def test_a_missed_deadline_returns_at_once_with_its_lateness():
    waiter = DeadlineWaiter()
    past = time.monotonic_ns() - 3_000_000
    late = await waiter.wait(past, (), lambda s: None)
    assert 3_000_000 <= late < 100_000_000


def test_lateness_counts_overruns_and_summarises():
    stats = Lateness(period_ns=1_000_000)
    for v in (1_000, 2_000, 3_000, 1_500_000):
        stats.add(v)
    assert stats.overruns == 1 and len(stats) == 4
    summary = stats.summary_us()
    # Percentiles come from the fixed-size histogram: never below the truth, at most 0.8 % above.
    assert summary["max"] == 1500.0 and summary["count"] == 4
    assert 2.0 <= summary["p50"] <= 2.0 * 1.008 and 1500.0 * 0.992 <= summary["p99"] <= 1500.0
    assert summary["mean"] == pytest.approx((1 + 2 + 3 + 1500) / 4)


def test_lateness_memory_is_flat_however_many_events():
    import sys

    stats = Lateness(period_ns=1_000_000)
    for v in range(200_000):
        stats.add(v * 37 % 5_000_000)
    assert len(stats.histogram.counts) == len(Lateness(1).histogram.counts)
    assert len(stats._recent) == 1000 and stats.histogram.count == 200_000
    assert sys.getsizeof(stats.histogram.counts) < 100_000


def test_lateness_of_a_batch_is_the_lateness_of_its_events_one_by_one():
    import random

    rng = random.Random(7)
    one, batch = Lateness(period_ns=1_000_000, recent=100), Lateness(period_ns=1_000_000, recent=100)
    values = [rng.choice((-5, 0, 999_999, 1_000_000, rng.randrange(3_000_000))) for _ in range(1234)]
    for v in values:
        one.add(v)
    for start in range(0, len(values), 16):  # a compiled loop's batches
        batch.add_many(values[start:start + 16])
    assert batch.overruns == one.overruns > 0 and batch.recent_p99_us() == one.recent_p99_us()
    assert batch.summary_us() == one.summary_us() and batch.histogram.counts == one.histogram.counts
    assert batch.histogram.negative == one.histogram.negative > 0
