"""The netem core: fates against their distributions, ordering policies, seeds (SPEC §8)."""

import numpy as np
import pytest
from scipy import stats

from common import codec
from netem.core import DELIVERED, LOST, Link, LinkConfig
from netem.models import BernoulliLoss, ConstantDelay, UniformDelay

MS = 1_000_000


def packets(n):
    return [codec.encode(codec.Kind.CONTROL, 1, seq, 0, [0.0]) for seq in range(n)]


def run_link(config, n=5000, seed=7, spacing_ns=MS):
    link = Link(config, seed)
    released = []
    for i, p in enumerate(packets(n)):
        now = i * spacing_ns
        released += link.release_due(now)
        link.submit(p, now)
    released += link.release_due(1 << 62)
    return link, released


def delays_ms(link):
    """The drawn delays: scheduled release minus arrival."""
    return np.array([(f[3] - f[2]) / MS for f in link.fates if f[5] == DELIVERED])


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
    lost = sum(f[5] == LOST for f in link.fates)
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
    link = Link(LinkConfig(), 3)
    for i, p in enumerate(packets(500)):
        link.submit(p, i * MS)
    now = 0
    while link.next_release_ns() is not None:
        now += 137_000  # polled at odd times
        link.release_due(now)
    assert all(f[4] >= f[3] for f in link.fates)


def test_same_seed_same_fates_and_another_seed_other_fates():
    a, _ = run_link(LinkConfig(loss=BernoulliLoss(0.1)), n=1000, seed=11)
    b, _ = run_link(LinkConfig(loss=BernoulliLoss(0.1)), n=1000, seed=11)
    c, _ = run_link(LinkConfig(loss=BernoulliLoss(0.1)), n=1000, seed=12)
    assert a.fates == b.fates and a.fates != c.fates
