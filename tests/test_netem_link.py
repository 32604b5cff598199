"""One netem direction (netem/link.py): fates against their distributions, ordering, seeds."""

import numpy as np
import pytest
from scipy import stats

from telemu.common import codec
from telemu.netem.config import LinkConfig
from telemu.netem.link import Link, Outcome
from telemu.netem.models import (
    BernoulliLoss,
    ConstantDelay,
    GilbertElliottLoss,
    NormalDelay,
    ParetoDelay,
    TraceDelay,
    UniformDelay,
)

MS = 1_000_000


def packets(n):
    return [codec.encode(codec.Kind.CONTROL, 1, seq, 0, [0.0]) for seq in range(n)]


def run_link(config, n=5000, seed=7, spacing_ns=MS):
    link = Link("master_to_slave", config, seed)
    released = []
    for i, p in enumerate(packets(n)):
        now = i * spacing_ns
        released += link.release_due(now)
        link.submit(p, now)
    released += link.release_due(1 << 62)
    return link, released


def delays_ms(link):
    """The drawn delays: scheduled release minus arrival."""
    return np.array([(f.scheduled_ns - f.arrival_ns) / MS for f in link.fates if f.outcome == Outcome.DELIVERED])


def test_an_empty_datagram_through_a_corrupting_link_is_delivered_as_it_came():
    link = Link("master_to_slave", LinkConfig(delay=ConstantDelay(10.0), corrupt=1.0), 7)
    link.submit(b"", 0)
    assert link.release_due(20 * MS) == [b""]
    assert [f.outcome for f in link.fates] == [Outcome.CORRUPTED] and link.stats.corrupted == 1


def test_uniform_delay_follows_its_cdf():
    link, _ = run_link(LinkConfig(delay=UniformDelay(100.0, 400.0)))
    d = delays_ms(link)
    assert stats.kstest(d, stats.uniform(loc=100, scale=300).cdf).pvalue > 1e-3
    assert d.min() >= 100 and d.max() <= 400


def test_constant_delay_is_exact():
    link, _ = run_link(LinkConfig(delay=ConstantDelay(250.0)), n=100)
    assert set(delays_ms(link)) == {250.0}


@pytest.mark.parametrize("p", [0.0, 0.05, 0.3, 1.0])
def test_bernoulli_loss_rate_is_binomial(p):
    n = 4000
    link, released = run_link(LinkConfig(loss=BernoulliLoss(p)), n=n)
    lost = sum(f.outcome == Outcome.LOST for f in link.fates)
    assert lost + len(released) == n and link.stats.lost == lost
    if 0 < p < 1:
        assert stats.binomtest(lost, n, p).pvalue > 1e-3
    else:
        assert lost == p * n


def test_allow_lets_packets_overtake_and_fifo_does_not():
    _, allowed = run_link(LinkConfig(reorder="allow"), n=2000)
    seqs = [codec.peek_seq(p) for p in allowed]
    assert seqs != sorted(seqs)
    link, fifo = run_link(LinkConfig(reorder="fifo"), n=2000)
    seqs = [codec.peek_seq(p) for p in fifo]
    assert seqs == sorted(seqs) and link.stats.reordered == 0


def test_never_released_before_its_scheduled_time():
    link = Link("master_to_slave", LinkConfig(), 3)
    for i, p in enumerate(packets(500)):
        link.submit(p, i * MS)
    now = 0
    while link.next_release_ns() is not None:
        now += 137_000  # polled at odd times
        link.release_due(now)
    assert all(f.released_ns >= f.scheduled_ns for f in link.fates)


def test_same_seed_same_fates_and_another_seed_other_fates():
    a, _ = run_link(LinkConfig(loss=BernoulliLoss(0.1)), n=1000, seed=11)
    b, _ = run_link(LinkConfig(loss=BernoulliLoss(0.1)), n=1000, seed=11)
    c, _ = run_link(LinkConfig(loss=BernoulliLoss(0.1)), n=1000, seed=12)
    assert a.fates == b.fates and a.fates != c.fates


# --- the other impairments ------------------------------------------------------------------


def test_normal_delay_follows_its_truncated_cdf():
    link, _ = run_link(LinkConfig(delay=NormalDelay(mean_ms=50.0, std_ms=40.0)), n=5000)
    d = delays_ms(link)
    truth = stats.truncnorm(a=(0 - 50) / 40, b=np.inf, loc=50, scale=40)
    assert d.min() >= 0 and stats.kstest(d, truth.cdf).pvalue > 1e-3


def test_pareto_delay_follows_its_cdf_and_its_cap():
    link, _ = run_link(LinkConfig(delay=ParetoDelay(scale_ms=100.0, shape=2.5)), n=5000)
    d = delays_ms(link)
    assert stats.kstest(d, stats.pareto(b=2.5, scale=100).cdf).pvalue > 1e-3
    capped, _ = run_link(LinkConfig(delay=ParetoDelay(scale_ms=100.0, shape=1.0, max_ms=300.0)), n=2000)
    assert delays_ms(capped).max() == 300.0


def test_trace_delay_replays_the_file_in_order_and_cycles(tmp_path):
    path = tmp_path / "delays.csv"
    path.write_text("delay_ms\n# from a capture\n120\n380.5\n0\n")
    link, _ = run_link(LinkConfig(delay=TraceDelay(str(path))), n=7)
    in_arrival_order = [(f.scheduled_ns - f.arrival_ns) / MS for f in sorted(link.fates)]
    assert in_arrival_order == [120.0, 380.5, 0.0, 120.0, 380.5, 0.0, 120.0]


def test_delay_correlation_is_the_lag_one_autocorrelation():
    link, _ = run_link(LinkConfig(delay=UniformDelay(100.0, 400.0), delay_correlation=0.8), n=20000)
    d = np.array([(f.scheduled_ns - f.arrival_ns) / MS for f in sorted(link.fates)])
    assert np.corrcoef(d[:-1], d[1:])[0, 1] == pytest.approx(0.8, abs=0.02)
    assert d.mean() == pytest.approx(250.0, abs=5.0)


@pytest.mark.slow
def test_gilbert_elliott_loss_has_its_mean_and_its_bursts():
    model = GilbertElliottLoss(p=0.02, r=0.25)
    link, _ = run_link(LinkConfig(loss=model), n=100_000)
    lost = np.array([f.outcome == Outcome.LOST for f in sorted(link.fates)])
    assert lost.mean() == pytest.approx(model.mean_loss, rel=0.1)  # 0.074
    starts = np.flatnonzero(lost[1:] & ~lost[:-1])
    ends = np.flatnonzero(~lost[1:] & lost[:-1])
    bursts = ends[ends > starts[0]][:len(starts) - 1] - starts[:len(starts) - 1]
    assert bursts.mean() == pytest.approx(1 / model.r, rel=0.1)  # Gilbert: mean burst 1/r
    bernoulli, _ = run_link(LinkConfig(loss=BernoulliLoss(model.mean_loss)), n=100_000)
    b_lost = np.array([f.outcome == Outcome.LOST for f in sorted(bernoulli.fates)])
    assert np.mean(b_lost[1:] & b_lost[:-1]) < np.mean(lost[1:] & lost[:-1]) / 5


def test_duplicates_get_their_own_delay_and_corruption_flips_one_bit():
    link, released = run_link(LinkConfig(duplicate=0.2, corrupt=0.1), n=5000)
    outcomes = [f.outcome for f in link.fates]
    assert stats.binomtest(link.stats.duplicated, 5000, 0.2).pvalue > 1e-3
    # A copy that was also corrupted is logged as corrupted.
    assert outcomes.count(Outcome.EXTRA_COPY) <= link.stats.duplicated
    assert len(released) == 5000 + link.stats.duplicated
    originals = {codec.peek_seq(p): p for p in packets(5000)}
    corrupted = [p for p in released if p != originals.get(codec.peek_seq(p))]
    assert len(corrupted) == link.stats.corrupted == outcomes.count(Outcome.CORRUPTED) > 300
    for p in corrupted:  # the codec's CRC catches every one
        assert isinstance(codec.decode(p), codec.Rejection)


def test_rate_limit_serialises_packets_and_drops_at_the_queue_limit():
    size = len(packets(1)[0])  # 36 bytes
    rate_kbps = size * 8 / 2.0  # two milliseconds per packet
    config = LinkConfig(delay=ConstantDelay(10.0), rate_kbps=rate_kbps, queue_limit=50)
    link, _ = run_link(config, n=1000)  # one packet per ms: twice the rate
    released = sorted(f.scheduled_ns for f in link.fates if f.outcome == Outcome.DELIVERED)
    assert np.all(np.diff(released) == 2_000_000)
    dropped = sum(f.outcome == Outcome.DROPPED for f in link.fates)
    assert dropped == link.stats.dropped and 400 < dropped < 550
    assert len(released) + dropped == 1000


@pytest.mark.parametrize("model", [ConstantDelay(3.0), UniformDelay(100.0, 400.0), NormalDelay(5.0, 20.0),
                                   ParetoDelay(10.0, 1.5), ParetoDelay(10.0, 3.0, max_ms=50.0)])
@pytest.mark.parametrize("rho", [0.0, 0.7])
def test_no_packet_leaves_sooner_than_the_model_s_floor(model, rho):
    """The real-time shell lets arrivals wait unread for half this floor (netem/shell.py)."""
    config = LinkConfig(delay=model, delay_correlation=rho)
    link, _released = run_link(config, n=3000)
    floor = Link("master_to_slave", config, 1).min_delay_ns()
    delays = [f.scheduled_ns - f.arrival_ns for f in link.fates if f.scheduled_ns >= 0]
    assert min(delays) >= floor
    if rho == 0:  # and the floor is the model's own, not a loose bound
        assert min(delays) < floor + 2_000_000


def test_a_drifting_delay_is_the_model_moved_and_narrowed_as_its_points_say():
    # 0-2 s U[100, 400]; 2-4 s moving; from 4 s on 600 + (d - 100) * 2/3: U[600, 800].
    drift = ((2.0, 0.0, 1.0), (4.0, 500.0, 2 / 3))
    link, _ = run_link(LinkConfig(delay=UniformDelay(100.0, 400.0), delay_drift=drift), n=8000)
    fates = [f for f in link.fates if f.outcome == Outcome.DELIVERED]
    t = np.array([f.arrival_ns / 1e9 for f in fates])
    d = np.array([(f.scheduled_ns - f.arrival_ns) / MS for f in fates])
    before, after = d[t < 2.0], d[t >= 4.0]
    assert stats.kstest(before, stats.uniform(loc=100, scale=300).cdf).pvalue > 1e-3
    assert stats.kstest(after, stats.uniform(loc=600, scale=200).cdf).pvalue > 1e-3
    # Every packet, ramp included, within its instant's bounds: 100 + offset and 100 + offset +
    # 300 spread, the offset and the spread linear between the points.
    w = np.clip((t - 2.0) / 2.0, 0.0, 1.0)
    offset, spread = 500.0 * w, 1.0 + (2 / 3 - 1.0) * w
    assert np.all(d >= 100 + offset - 1e-6) and np.all(d <= 100 + offset + 300 * spread + 1e-6)
    # An offset alone (two numbers a point) leaves the model's own draws untouched.
    same, _ = run_link(LinkConfig(delay=UniformDelay(100.0, 400.0), delay_drift=((0.0, 0.0),)), n=500)
    plain, _ = run_link(LinkConfig(delay=UniformDelay(100.0, 400.0)), n=500)
    assert [f.scheduled_ns for f in same.fates] == [f.scheduled_ns for f in plain.fates]
