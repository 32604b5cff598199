"""The delay regulator against hand-built arrival patterns (common/regulator.py).

A sender at tick k sends the samples of k, k-1, ..., k-31. Here sample k's
value is float(k), so a played value names its own sequence, and arrival
patterns are written out as {receiver tick: [packet seqs arriving]}.
"""

import numpy as np
import pytest

from telemu.common.regulator import DelayRegulator

L = 400


def packet(seq):
    """The control samples that a sender's packet `seq` carries."""
    return [float(s) for s in range(seq, max(seq - 32, -1), -1)]


def run(arrivals, ticks, delay=L, cells=1024, mode="fixed"):
    """Feed arrivals (tick -> packet seqs) into a regulator; returns it and what it played."""
    reg = DelayRegulator(delay, 1, cells, mode)
    played = []
    for k in range(ticks):
        for seq in arrivals.get(k, ()):
            reg.store(seq, packet(seq))
        played.append(reg.play(k))
    return reg, played


def constant_delay(ticks, delay_ticks, lost=()):
    lost = set(lost)
    out = {}
    for seq in range(ticks):
        if seq not in lost:
            out.setdefault(seq + delay_ticks, []).append(seq)
    return out


def test_every_sample_is_played_exactly_L_ticks_old():
    rng = np.random.default_rng(3)
    ticks = 3000
    arrivals = {}
    for seq in range(ticks):
        arrivals.setdefault(seq + int(rng.integers(100, 401)), []).append(seq)
    reg, played = run(arrivals, ticks + L)
    for k, p in enumerate(played):
        if k >= L:
            assert p.seq == k - L and p.value == float(k - L) and not p.underrun
    assert reg.stats.underruns == 0 and reg.stats.late == 0
    assert reg.stats.played == ticks


def test_start_up_plays_the_initial_value_without_underruns():
    reg, played = run({}, L)
    assert all(p.seq == -1 and not p.underrun and p.value == 0.0 for p in played)
    assert reg.stats.underruns == 0


@pytest.mark.parametrize("p_loss", [0.1, 0.3, 0.5])
def test_iid_loss_up_to_half_is_rescued_by_redundancy(p_loss):
    rng = np.random.default_rng(int(p_loss * 100))
    ticks = 5000
    lost = {s for s in range(ticks) if rng.random() < p_loss}
    reg, played = run(constant_delay(ticks, 200, lost), ticks)
    assert reg.stats.underruns == 0
    assert all(p.seq == k - L for k, p in enumerate(played) if k >= L)
    # Every lost packet's own sample was played on time from a later packet.
    assert reg.stats.rescued == len([s for s in lost if s <= ticks - 1 - L])


def test_burst_of_31_lost_packets_is_fully_rescued():
    burst = range(1000, 1031)
    reg, played = run(constant_delay(2000, 100, burst), 2000)
    assert reg.stats.underruns == 0
    assert reg.stats.rescued == 31
    assert [played[s + L].value for s in burst] == [float(s) for s in burst]


def test_burst_of_32_lost_packets_loses_exactly_one_sample():
    burst = range(1000, 1032)
    reg, played = run(constant_delay(2000, 100, burst), 2000)
    assert reg.stats.underruns == 1
    missing = played[1000 + L]
    assert missing.underrun and missing.value == 999.0  # the last value is held
    assert played[1001 + L].value == 1001.0
    assert reg.stats.rescued == 31


def test_reordered_packets_are_played_in_sequence_order():
    arrivals = {}
    for seq in range(0, 600, 2):  # pairs swapped: seq+1 arrives before seq
        arrivals.setdefault(seq + 150, []).extend([seq + 1, seq])
    reg, played = run(arrivals, 1000)
    assert [p.seq for p in played[L:]] == list(range(1000 - L))
    assert reg.stats.underruns == 0


def test_duplicates_are_counted_and_ignored():
    arrivals = constant_delay(800, 50)
    for seq in (10, 20, 30):
        arrivals.setdefault(seq + 60, []).append(seq)
    reg, played = run(arrivals, 800)
    assert reg.stats.duplicate_packets == 3
    assert [p.seq for p in played[L:]] == list(range(800 - L))


def test_a_packet_late_for_its_own_sample_is_rescued_by_the_next():
    arrivals = constant_delay(800, 100, lost=[300])
    arrivals.setdefault(300 + L + 5, []).append(300)  # arrives 5 ticks after its playout
    reg, played = run(arrivals, 800)
    assert played[300 + L].seq == 300 and reg.stats.underruns == 0
    assert reg.stats.rescued == 1
    assert reg.stats.late == 0  # sample 300 was played on time; its packet's copy is stale
    assert reg.stats.stale >= 1


def test_samples_arriving_after_their_playout_are_counted_late_once():
    # Packets 500..531 are all held back until after their playout.
    held = range(500, 532)
    arrivals = constant_delay(1200, 100, lost=held)
    for seq in held:
        arrivals.setdefault(seq + L + 40, []).append(seq)
    reg, _played = run(arrivals, 1200)
    assert reg.stats.underruns == 1  # only sample 500 had no later carrier in time
    assert reg.stats.late == 1


def test_samples_too_far_ahead_are_dropped_and_counted():
    reg = DelayRegulator(10, 1, cells=64)
    reg.store(80, packet(80))  # the window is 0..63 before any playout; 49..80 arrive
    assert reg.stats.ahead == 17 and reg.stats.stored == 15
    reg.store(200, packet(200))
    assert reg.stats.ahead == 17 + 32


def test_occupancy_counts_samples_waiting():
    reg = DelayRegulator(L, 1)
    for seq in range(10):
        reg.store(seq, packet(seq))
    assert reg.stats.occupancy == 10
    reg.play(L)
    assert reg.stats.occupancy == 9


def test_reset_forgets_every_sample_but_keeps_the_run_s_counts():
    reg, _ = run(constant_delay(600, 10), 600)
    played = reg.stats.played
    reg.reset()
    assert reg.stats.occupancy == 0 and reg.stats.played == played > 0
    assert reg.play(L + 1).underrun  # nothing stored for sample 1 any more


def test_threshold_mode_starts_once_the_buffer_spans_L_then_plays_one_per_tick():
    delay = 50
    reg, played = run(constant_delay(1000, 137), 1000, delay=delay, mode="threshold")
    started = next(k for k, p in enumerate(played) if p.seq >= 0)
    # Packet L-1 arrives at tick L-1+137, completing a span of L samples.
    assert started == delay - 1 + 137
    assert [p.seq for p in played[started:]] == list(range(1000 - started))
    assert reg.stats.underruns == 0


def test_threshold_mode_takes_the_oldest_samples_even_when_they_arrive_last():
    # The first packets overtake the very first ones: 40..60 arrive before 0..20.
    arrivals = {100 + i: [seq] for i, seq in enumerate(list(range(40, 61)) + list(range(40)))}
    for seq in range(61, 400):
        arrivals.setdefault(seq + 100, []).append(seq)
    reg, played = run(arrivals, 599, delay=100, mode="threshold")  # the sender stops at 399
    seqs = [p.seq for p in played if p.seq >= 0]
    assert seqs[0] == 0 and seqs == list(range(len(seqs)))
    assert reg.stats.underruns == 0


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError):
        DelayRegulator(1024, 1, cells=1024)
    with pytest.raises(ValueError):
        DelayRegulator(10, 1, mode="eager")


def test_threshold_mode_is_not_started_early_by_one_far_future_sequence_id():
    """A forged packet far ahead of the stream before start-up (docs/security.md)."""
    delay = 200
    honest = DelayRegulator(delay, 1, 1024, "threshold")
    attacked = DelayRegulator(delay, 1, 1024, "threshold")
    attacked.store(900, [9.9] * 32)  # far future, within the buffer's reach
    started = {}
    for reg, name in ((honest, "honest"), (attacked, "attacked")):
        for k in range(600):
            reg.store(k, [float(k - i) for i in range(min(k + 1, 32))])
            if reg.play(k).seq >= 0 and name not in started:
                started[name] = k
    assert started["attacked"] == started["honest"] == delay - 1


def test_latest_mode_plays_the_newest_sample_whatever_its_age_and_never_goes_back():
    rng = np.random.default_rng(4)
    arrivals: dict[int, list[int]] = {}
    for seq in range(3000):
        arrivals.setdefault(seq + int(rng.integers(100, 401)), []).append(seq)
    reg, played = run(arrivals, 3400, mode="latest")
    seqs = [p.seq for p in played if p.seq >= 0]
    assert seqs == sorted(set(seqs))  # never an older sample after a newer one
    newest = -1
    for k, p in enumerate(played):
        newest = max([newest, *arrivals.get(k, ())])
        if p.seq >= 0:
            assert p.seq == newest and p.value == float(newest)  # the newest stored, at once
        else:
            assert p.underrun == (newest >= 0)  # nothing newer this tick: the last value held
    ages = [k - p.seq for k, p in enumerate(played) if p.seq >= 0]
    assert min(ages) >= 100 and max(ages) <= 400 and len(set(ages)) > 20  # the network's delay, random
    st = reg.stats
    assert st.played == len(seqs) and st.occupancy == 0 and st.underruns == sum(
        p.underrun for p in played)
