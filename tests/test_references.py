"""Operator references (master/references.py) against their closed forms."""

import math

import numpy as np
import pytest

from telemu.common.schema import ConfigError, build
from telemu.master.references import (
    Chirp,
    CsvReference,
    RecordedReference,
    Reference,
    Sine,
    StepSequence,
    Trapezoid,
    Waypoints,
)


def test_step_sequence():
    ref = StepSequence(((1.0, 0.5), (2.0, -0.25)))
    assert [ref.value(t) for t in (0.0, 0.999, 1.0, 1.5, 2.0, 9.0)] == [0, 0, 0.5, 0.5, -0.25, -0.25]


def test_trapezoid_is_bidirectional_and_periodic():
    ref = Trapezoid(amplitude_rad=1.0, ramp_s=1.0, hold_s=2.0, rest_s=2.0, start_s=1.0)
    # 0 until 1 s; up to +1 by 2 s; hold to 4 s; through 0 at 5 s to -1 at 6 s; hold to 8 s;
    # back to 0 at 9 s; rest to 11 s; then the same again.
    expected = {0.5: 0.0, 1.5: 0.5, 2.0: 1.0, 3.0: 1.0, 4.5: 0.5, 5.0: 0.0, 6.0: -1.0, 7.0: -1.0,
                8.5: -0.5, 9.0: 0.0, 10.0: 0.0, 11.5: 0.5, 16.0: -1.0}
    for t, r in expected.items():
        assert ref.value(t) == pytest.approx(r, abs=1e-12), t


def test_sine():
    ref = Sine(amplitude_rad=2.0, frequency_hz=0.25, phase_rad=0.0, offset_rad=0.5)
    assert ref.value(1.0) == pytest.approx(2.5) and ref.value(3.0) == pytest.approx(-1.5)


def test_chirp_sweeps_linearly_and_stays_phase_continuous():
    ref = Chirp(amplitude_rad=1.0, f0_hz=0.1, f1_hz=2.0, sweep_s=10.0)
    t = np.arange(0, 20, 1e-4)
    r = np.array([ref.value(x) for x in t])
    assert np.max(np.abs(np.diff(r))) < 2 * math.pi * 2.0 * 1e-4 * 1.01  # no jump at 10 s
    # Instantaneous frequency from zero crossings: near f0 early, f1 after the sweep.
    crossings = t[1:][np.diff(np.signbit(r)) != 0]
    late = np.diff(crossings[crossings > 12])
    assert 1 / (2 * late.mean()) == pytest.approx(2.0, rel=1e-3)


def test_waypoints_interpolate_and_hold():
    ref = Waypoints(((1.0, 0.0), (3.0, 1.0), (4.0, -1.0)))
    assert [ref.value(t) for t in (0.0, 2.0, 3.5, 10.0)] == [0.0, 0.5, 0.0, -1.0]


def test_csv_reference(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("t,theta\n# a comment\n0,0\n1,2\n3,2\n")
    ref = CsvReference(str(path))
    ref.check()
    assert [ref.value(t) for t in (0.5, 2.0, 5.0)] == [1.0, 2.0, 2.0]
    path.write_text("t,theta\n0,0\n1,oops\n")
    with pytest.raises(ConfigError) as info:
        build(Reference, {"kind": "csv", "path": str(path)}, "master.reference")
    assert info.value.key == "master.reference.path" and "line 3" in str(info.value)


def test_recorded_reference_replays_tick_by_tick():
    ref = RecordedReference([0.0, 0.25, 0.5], T=0.001)
    assert [ref.value(k * 0.001) for k in range(5)] == [0.0, 0.25, 0.5, 0.5, 0.5]
