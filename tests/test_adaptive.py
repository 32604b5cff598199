"""The adaptive regulator (docs/adaptive.md): its parts against known truth, and the loop.

- The playhead's raise and lower, sample by sample.
- The availability quantile against numpy's.
- Within L nothing changes: the run is the fixed-mode run, row for row.
- The predictor's model delay follows the slave's schedule input for input; across switches
  it sees what a switch does to the slave and the loop removes it; and the slave plays u
  through the switches exactly as an independent reconstruction says.
- On the drifting delay it beats fixed L = 400 ms in underruns and transparency.
- A schedule block out of range, or where none belongs, is refused and counted.
"""

from __future__ import annotations

import numpy as np
import pytest

from telemu.common import codec
from telemu.common.adaptive import NONE, AvailabilityWindow, Playhead, decide, leader_record, schedule_numbers
from telemu.common.codec import Kind
from telemu.common.config import AdaptiveConfig
from telemu.common.schema import ConfigError
from telemu.master.adaptive import ScheduledDelay
from telemu.master.ideal import ideal_trajectory
from telemu.metrics import control_delays, error_series
from telemu.slave.core import SlaveCore
from telemu.virtual_driver import simulate
from tests.conftest import preset

T_NS = 1_000_000


def test_a_raise_holds_then_plays_on_and_a_lower_skips_no_sample_twice():
    head = Playhead(400)
    assert [head.due(k) for k in (0, 399, 400, 999)] == [-400, -1, 0, 599]
    head.schedule(1000, 450)
    played = [head.due(k) for k in range(1000, 1060)]
    assert played[:50] == [None] * 50  # held for the 50 ticks L grew by
    assert played[50:] == list(range(600, 610))  # then on from the sample after 599
    head.schedule(2000, 300)
    assert head.due(1999) == 1999 - 450
    assert head.due(2000) == 1700  # 150 samples skipped at once
    assert head.due(2001) == 1701
    assert [tuple(s) for s in head.switches] == [(1000, 1000, 450), (2000, 2000, 300)]


def test_a_switch_announced_late_still_holds_for_the_whole_raise():
    head = Playhead(100)
    assert head.due(500) == 400
    head.schedule(490, 150)  # K has passed: it applies now
    assert [head.due(k) for k in range(501, 552)] == [None] * 50 + [401]
    assert tuple(head.switches[0]) == (490, 501, 150)


@pytest.mark.parametrize("q", [0.5, 0.9, 0.99, 0.995, 1.0])
def test_availability_quantile_is_numpys_inverted_cdf_over_the_window(q):
    rng = np.random.default_rng(7)
    values = rng.integers(0, 300, 5000)
    window = AvailabilityWindow(2000, 1024)
    for v in values:
        window.add(int(v))
    assert window.quantile(q) == int(np.quantile(values[-2000:], q, method="inverted_cdf"))


def test_availability_window_says_nothing_until_a_quarter_full_and_clips_to_its_cap():
    window = AvailabilityWindow(400, 100)
    for _ in range(99):
        window.add(5)
    assert window.quantile(0.5) is None
    window.add(10_000)
    assert window.quantile(1.0) == 100


def test_policy_raises_at_once_lowers_after_a_calm_spell_never_below_the_base():
    numbers = schedule_numbers(AdaptiveConfig(margin_ms=50, step_ms=50, lower_after_ms=1000, decide_every_ms=100,
                                              lead_ms=100), 1.0, 400, 400, 1024)
    leader = leader_record(400, 400)

    def decided(k: int, need_control: int, need_feedback: int) -> tuple[int, int, int] | None:
        if not decide(numbers, leader, k, need_control, need_feedback):
            return None
        r = leader[0]
        return int(r["announced_at"]), int(r["announced_control"]), int(r["announced_feedback"])

    assert decided(0, 300, 200) is None  # needs within the base
    assert decided(50, -1, -1) is None  # needs unknown: L stays
    assert decided(100, 610, 300) == (100 + 700 + 100, 700, 400)
    calm = [decided(200 + 100 * i, 100, 100) for i in range(10)]
    assert calm[:9] == [None] * 9
    assert calm[9] == (1100 + 700 + 100, 400, 400)  # down to the base, not to the need


@pytest.mark.slow
def test_within_L_the_adaptive_run_is_the_fixed_run_row_for_row():
    # 12 s: the whole 10 s reference, past the regulator's first window (5 s) and the time after
    # which it may lower L (10 s), so each of its decisions has been taken at least once.
    from telemu import compiled_driver  # the cores' bytes (tests/test_compiled.py)

    fixed = compiled_driver.simulate(preset("paper-asp-noload", "run.duration_s=12.0"))
    adaptive = compiled_driver.simulate(preset("paper-asp-noload", "run.duration_s=12.0", "regulator.mode='adaptive'"))
    assert adaptive.endpoint_stats["master"]["switch_count"] == 0
    assert adaptive.master_rows == fixed.master_rows
    assert adaptive.slave_rows == fixed.slave_rows


DRIFTING = ("regulator.mode='adaptive'", "regulator.control_delay_ms=200.0", "regulator.feedback_delay_ms=200.0",
            "regulator.adaptive={margin_ms=300.0, lower_after_ms=2000.0, window_ms=2000.0}",
            *(f"netem.{d}.{key}" for d in ("master_to_slave", "slave_to_master")
              for key in ("delay={kind='constant', delay_ms=100.0}",
                          "delay_drift=[[2.0, 0.0], [4.0, 250.0], [7.0, 250.0], [8.0, 0.0]]")))
"""Constant delays (no jitter), so every sample is available exactly when its datagram arrives,
drifting 100 -> 350 ms and back; the margin is wide enough that L is raised before the delay
reaches it, so nothing underruns. L starts at 200 ms."""


def _constant_delay_that_drifts():
    return preset("baseline-sp", "run.duration_s=14.0", *DRIFTING)


@pytest.mark.slow
def test_across_switches_the_predictor_sees_the_real_delay_and_removes_what_a_switch_does():
    config = preset("tuned-asp-noload", "run.duration_s=22.0", *DRIFTING)
    run = simulate(config)
    master, slave = run.master, run.slave
    delays = [s.delay for s in slave.regulator.playhead.switches]
    # Raised to cover 350 ms + the margin, and lowered back to 100 ms + the margin.
    assert max(delays) == 650 and delays[-1] == 400, delays
    assert master.leader.late_switches == 0
    assert slave.regulator.stats.underruns == 0 and master.regulator.stats.underruns == 0
    assert slave.regulator.skipped_for_switch > 0 and slave.regulator.held_for_switch > 0
    # Until the first switch takes effect the correction term is exactly 0: theta_hat is the
    # delay-free loop's angle, as in fixed mode.
    r = np.array([row.r for row in run.master_rows])
    theta_hat = np.array([row.theta_hat for row in run.master_rows])
    first = slave.regulator.playhead.switches[0].applied
    assert np.array_equal(theta_hat[:first], ideal_trajectory(config.master_setup, r)[:first])
    # A switch moves the slave off the delay-free loop (a value held, inputs skipped); the
    # correction term sees it and the loop brings the slave back.
    summary = run.summary()
    errors = error_series(config, run.columns("master"), run.columns("slave"),
                          control_delays(config, summary["adaptive"], run.ticks))
    t = errors["k"] * config.T
    assert np.abs(errors["transparency"][t < 8]).max() > 1e-2
    assert np.abs(errors["transparency"][t > 20]).max() < 1e-4


def test_the_predictors_model_delay_follows_the_slaves_schedule_input_for_input():
    # Fed y_m(k) = k, the delayed output is the number of inputs the slave model had taken
    # before the played feedback's tick: rebuilt here from the switches alone.
    L_c, L_f, n = 300, 200, 6000
    switches = [(1000, 450), (3000, 350), (4500, 500)]
    delayed = ScheduledDelay(L_c)
    head = dict(switches)
    got, taken, played, L, hold_until = [], [], -1 - L_c, L_c, 0
    for k in range(n):
        if k in head:
            delayed.playhead.schedule(k, head[k])
        delayed.feedback_seq = k - L_f
        got.append(delayed.push(float(k)))
        taken.append(played + 1)  # c(k): the inputs taken before slave tick k
        if k in head:
            if head[k] > L:
                hold_until = k + head[k] - L
            L = head[k]
        if k >= hold_until:
            played = k - L
    expected = [float(taken[k - L_f]) if k >= L_f and taken[k - L_f] >= 0 else 0.0 for k in range(n)]
    assert got == expected


def played_through(u: np.ndarray, switches: list[tuple[int, int]], L: int) -> np.ndarray:
    """u_slv rebuilt from u and the slave's (applied, delay) switches alone: before a switch,
    sample k - L; a raise by d holds the value played last for d ticks; a lower jumps ahead."""
    expected, held, hold_until = [], 0.0, 0
    at = dict(switches)
    for k in range(len(u)):
        if k in at:
            if at[k] > L:
                hold_until = k + at[k] - L
            L = at[k]
        if k >= hold_until and k - L >= 0:
            held = u[k - L]
        expected.append(held)
    return np.array(expected)


@pytest.mark.slow
def test_the_slave_plays_u_through_the_switches_as_an_independent_reconstruction_says():
    run = simulate(_constant_delay_that_drifts())
    u = np.array([row.u for row in run.master_rows])
    u_slv = np.array([row.u_slv for row in run.slave_rows])
    switches = [(s.applied, s.delay) for s in run.slave.regulator.playhead.switches]
    assert np.array_equal(u_slv, played_through(u, switches, 200))


@pytest.mark.slow
def test_on_the_drifting_delay_adaptive_beats_fixed_L_in_underruns_and_transparency():
    from telemu import compiled_driver
    from telemu.metrics import control_delays
    from telemu.summary import adaptive_record

    # The presets' drift with its waits shortened: the same 10 s rise to U[600, 800] ms and 10 s
    # return, 5 s apart instead of 20, in 40 s instead of 80.
    faster = ["run.duration_s=40.0"] + [
        f"netem.{d}.delay_drift=[[5.0, 0.0, 1.0], [15.0, 500.0, 0.666667], [20.0, 500.0, 0.666667], [30.0, 0.0, 1.0]]"
        for d in ("master_to_slave", "slave_to_master")]
    # Both on the compiled kernel: the cores' bytes (scripts/goldens.py, tests/test_compiled.py).
    fixed = compiled_driver.simulate(preset("drift-fixed", *faster))
    adaptive = compiled_driver.simulate(preset("drift-adaptive", *faster))
    stats = adaptive.endpoint_stats
    for side in ("master", "slave"):
        assert stats[side]["regulator"]["underruns"] < fixed.endpoint_stats[side]["regulator"]["underruns"] / 10
    assert stats["slave"]["delay_ticks"] == 400  # back down once the delays are
    assert max(s["delay"] for s in stats["slave"]["switches"]) >= 650
    assert adaptive.summary()["transparency_rms_rad"] < fixed.summary()["transparency_rms_rad"] / 10
    record = adaptive_record(stats)
    assert record["slave"]["switch_count"] == len(record["slave"]["switches"]) > 2
    delays = control_delays(adaptive.config, record, adaptive.ticks)
    assert delays.min() == 400 and delays.max() >= 650


def _control_with(block, seq=10, session=7):
    return codec.encode(Kind.CONTROL, session, seq, seq * T_NS, [0.1] * min(seq + 1, 32), schedule=block)


def test_schedule_blocks_out_of_range_or_where_none_belongs_are_refused():
    fixed = SlaveCore(preset("paper-asp-noload").slave_setup, 1)
    assert fixed.receive(_control_with((NONE, 400, 400)), 10 * T_NS).status == "implausible"
    adaptive = SlaveCore(preset("paper-asp-noload", "regulator.mode='adaptive'").slave_setup, 1)
    assert adaptive.receive(codec.encode(Kind.CONTROL, 7, 10, 10 * T_NS, [0.1] * 11),
                            10 * T_NS).status == "implausible"  # adaptive needs the block
    for bad in [(NONE, 399, 400), (NONE, 400, 2000), (10 ** 12, 500, 400), (-5, 500, 400)]:
        assert adaptive.receive(_control_with(bad), 10 * T_NS).status == "implausible", bad
    assert adaptive.regulator.playhead.pending is None
    assert adaptive.receive(_control_with((900, 500, 450)), 10 * T_NS).status == "ok"
    assert adaptive.regulator.playhead.pending == (900, 500)
    # An older announcement arriving late changes nothing.
    assert adaptive.receive(_control_with((800, 700, 450), seq=11), 11 * T_NS).status == "ok"
    assert adaptive.regulator.playhead.pending == (900, 500)
    assert adaptive.inbox.counts["implausible"] == 5


@pytest.mark.parametrize("overrides, key", [
    (["regulator.mode='adaptive'", "master.configuration='smo'"], "regulator.mode"),
    (["regulator.mode='adaptive'", "regulator.adaptive={max_ms=2000.0}"], "regulator.adaptive.max_ms"),
    (["regulator.mode='adaptive'", "regulator.adaptive={max_ms=300.0}"], "regulator.adaptive.max_ms"),
    (["regulator.adaptive={quantile=0.9}"], "regulator.adaptive"),
    (["regulator.mode='adaptive'", "regulator.adaptive={quantile=0.1}"], "regulator.adaptive.quantile"),
    (["netem.master_to_slave.delay_drift=[[2.0, 1.0], [1.0, 2.0]]"], "netem.master_to_slave.delay_drift"),
    (["netem.master_to_slave.delay_drift=[[1.0, -1.0]]"], "netem.master_to_slave.delay_drift"),
    (["netem.master_to_slave.delay_drift=[[1.0, 5.0, -0.5]]"], "netem.master_to_slave.delay_drift"),
    (["netem.master_to_slave.delay_drift=[[1.0, 5.0, 1.0, 2.0]]"], "netem.master_to_slave.delay_drift"),
])
def test_adaptive_and_drift_settings_out_of_range_name_their_key(overrides, key):
    with pytest.raises(ConfigError) as e:
        config = preset("paper-asp-noload", *overrides)
        _ = config.master_setup, config.netem_setup  # building either setup checks its keys
    assert e.value.key == key


@pytest.mark.slow
def test_the_stability_verdict_measures_against_r_as_delayed_at_each_tick():
    from telemu.batch import run_one
    from telemu.verdict import verdict

    config = preset("drift-adaptive", "run.duration_s=40.0")
    result = run_one(config, trajectories=True)  # compiled: the cores' bytes (tests/test_compiled.py)
    assert result.engine == "compiled" and result.unstable == ""
    # Against r delayed by the configured 400 ms instead, the growing L looks like a growing error.
    r = config.master.reference.values(len(result.theta_act), config.timing.T)  # the master's r column
    assert verdict(result.theta_act, r, 400).startswith("tracking error growing")
