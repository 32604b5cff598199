"""The clock offset estimate (common/clock_offset.py): from both directions' delay floors, against
known offsets and delays; the receivers' per-second floors (common/endpoint.py `accepted`); and a
real `telemu run` whose slave is told to run its clock 5 ms ahead, through netem's U[100, 400] ms.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from telemu.common import clock_offset
from telemu.common.codec import Kind, encode
from telemu.common.endpoint import floor_telemetry
from telemu.common.recording import read_columns


def synthetic(theta_ms: float, seconds: int, per_second: int, rng: np.random.Generator,
              low_c: float = 100.0, low_f: float = 100.0) -> tuple[dict[int, float], dict[int, float]]:
    """Per-second floors of U[low, low + 300] ms delays both ways, the slave's clock theta ahead."""
    control = {s: float(np.min(rng.uniform(low_c, low_c + 300, per_second))) + theta_ms for s in range(seconds)}
    feedback = {s: float(np.min(rng.uniform(low_f, low_f + 300, per_second))) - theta_ms for s in range(seconds)}
    return control, feedback


@pytest.mark.parametrize("theta_ms", [0.0, 5.0, -37.5, 250.0])
def test_a_known_offset_is_found_within_its_uncertainty(theta_ms):
    rng = np.random.default_rng(7)
    control, feedback = synthetic(theta_ms, 30, 1000, rng)
    estimates = clock_offset.per_second(control, feedback)
    assert [e.second for e in estimates] == list(range(1, 30))  # from the second second on
    for e in estimates[clock_offset.WINDOW_S:]:
        assert abs(e.offset_ms - theta_ms) <= max(e.uncertainty_ms, 0.05)
        assert e.uncertainty_ms < 0.5  # the per-second floors of 1000 draws spread by ~0.3 ms
        assert e.bound_ms == pytest.approx(100.0, abs=1.0)


def test_unequal_floors_bias_the_estimate_by_half_their_difference_within_the_bound():
    """What one-way timestamps cannot see: 20 ms more floor on the control path reads as 10 ms of
    offset. The bound says so: the true offset lies within offset +- bound."""
    control, feedback = synthetic(0.0, 20, 1000, np.random.default_rng(3), low_c=120.0)
    e = clock_offset.estimate(control, feedback, 19)
    assert e is not None and e.offset_ms == pytest.approx(10.0, abs=0.2)
    assert abs(e.offset_ms - 0.0) <= e.bound_ms


def test_too_few_seconds_or_a_non_finite_floor_give_no_estimate():
    assert clock_offset.estimate({0: 100.0}, {0: 100.0}, 0) is None
    assert clock_offset.estimate({0: 100.0, 1: 100.0}, {1: 100.0, 2: 100.0}, 2) is None  # one common second
    assert clock_offset.estimate({0: 100.0, 1: float("nan")}, {0: 100.0, 1: 100.0}, 1) is None
    assert clock_offset.estimate({0: 101.0, 1: 101.0}, {0: 99.0, 1: 99.0}, 1).offset_ms == 1.0


def test_floors_from_an_arrival_log_take_the_least_delivered_delay_of_each_second():
    ticks = np.array([0, 10, 999, 1000, 1500, 2000, 2001])
    delays = np.array([5, 3, 4, 9, 7, 1, 2]) * 1_000_000
    delivered = np.array([True, True, True, True, True, False, True])
    assert clock_offset.floors(ticks, delays, delivered, 0.001) == {0: 3.0, 1: 7.0, 2: 2.0}


def test_a_margin_taken_beyond_a_quarter_is_warned_of():
    e = clock_offset.Estimate(10, 5.0, 0.1, 100.0, 105.0, 95.0)
    wide = clock_offset.margins(e, 355.0, 345.0, 400.0, 400.0)  # control margin 50 ms: 5 ms is 10 %
    assert [m.taken_ms for m in wide] == [5.0, 0.0] and clock_offset.warning(e, wide, 1.0) is None
    tight = clock_offset.margins(e, 395.0, 385.0, 400.0, 400.0)  # 10 ms: 5 ms is half
    assert "master_to_slave" in clock_offset.warning(e, tight, 1.0)
    behind = clock_offset.Estimate(10, -5.0, 0.1, 100.0, 95.0, 105.0)
    behind_margins = clock_offset.margins(behind, 385.0, 395.0, 400.0, 400.0)
    assert "slave_to_master" in clock_offset.warning(behind, behind_margins, 1.0)
    unsure = clock_offset.Estimate(10, 0.05, 0.1, 100.0, 100.1, 100.0)  # within its uncertainty of 0
    assert clock_offset.warning(unsure, clock_offset.margins(unsure, 400.0, 400.0, 400.0, 400.0), 1.0) is None
    # With no margin at all (the paper's delays), a part of a tick is not worth a warning; a tick is.
    slight = clock_offset.Estimate(10, -0.01, 0.002, 100.0, 99.99, 100.01)
    assert clock_offset.warning(slight, clock_offset.margins(slight, 400.0, 400.0, 400.0, 400.0), 1.0) is None
    tick = clock_offset.Estimate(10, 1.0, 0.01, 100.0, 101.0, 99.0)
    assert clock_offset.warning(tick, clock_offset.margins(tick, 400.0, 400.0, 400.0, 400.0), 1.0) is not None


def test_a_receiver_keeps_each_seconds_floor_as_it_accepts(p1_config):
    """The session record's floor, through the cores' Inbox (the compiled loops call the same
    `accepted`): the last complete second's least delay, in the telemetry."""
    from telemu.slave.core import SlaveCore

    slave = SlaveCore(p1_config.slave_setup, 1)
    sent = []
    for k, (at_ms, delay_ms) in enumerate([(100, 130), (400, 120), (900, 125), (1100, 300), (1200, 110)]):
        now_ns = at_ms * 1_000_000
        sent.append(slave.receive(encode(Kind.CONTROL, 7, k, now_ns - delay_ms * 1_000_000, [0.0]), now_ns))
        if k == 2:
            assert "floor_ms" not in floor_telemetry(slave.inbox.session.scalars[0])  # no second complete yet
    assert [a.status for a in sent] == ["ok"] * 5
    assert floor_telemetry(slave.inbox.session.scalars[0]) == {"delay_ms": 110.0, "floor_second": 0, "floor_ms": 120.0}
    # A timestamp no clock gives (a sender an hour ahead): accepted as ever, but no floor of it.
    from telemu.common.endpoint import accepted

    accepted(slave.inbox.session, 2_100_000_000, -3600 * 10**9)
    accepted(slave.inbox.session, 2_200_000_000, 105 * 10**6)
    accepted(slave.inbox.session, 3_000_000_000, 130 * 10**6)
    assert floor_telemetry(slave.inbox.session.scalars[0])["floor_ms"] == 105.0


@pytest.mark.realtime
def test_telemu_run_finds_the_offset_its_slave_was_told(tmp_path):
    """`telemu run --clock-offset-ms slave=5 --clock-offset-ms netem=2` through netem's U[100, 400] ms:
    summary.json's estimates within 1 ms of them, its warning (the paper's delays leave no playout
    margin), clock_offset.csv per second, and `telemu offset` on the same files agreeing."""
    out = tmp_path / "run"
    run = subprocess.run([sys.executable, "-m", "telemu", "run", "--headless", "--duration", "6",
                          "--clock-offset-ms", "slave=5", "--clock-offset-ms", "netem=2", "--out", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    found = json.loads((out / "summary.json").read_text())["clock_offset"]
    assert abs(found["offset_ms"] - 5.0) < 1.0 and found["applied_ms"] == 5.0
    assert "master_to_slave's playout margin" in found["warning"]
    assert abs(found["netem"]["offset_ms"] - 2.0) < 1.0
    assert "clock offset, slave minus master: " in run.stdout  # the summary's line
    shown = [float(w.split("=")[1]) for w in run.stdout.split() if w.startswith("clock_offset_ms=")]
    assert shown and abs(shown[-1] - 5.0) < 1.0  # the dashboard's, live
    rows = read_columns(out / "clock_offset.csv")
    assert len(rows["second"]) >= 4 and np.all(np.abs(rows["offset_ms"][2:] - 5.0) < 1.0)
    assert "clock_offset.csv" in json.loads((out / "manifest.json").read_text())["files"]
    again = subprocess.run([sys.executable, "-m", "telemu", "offset", str(out), "--json"], capture_output=True,
                           text=True)
    assert json.loads(again.stdout)["offset_ms"] == found["offset_ms"] and again.returncode == 1
