"""`telemu design` (telemu/design.py): margins against python-control and against the frequency
response computed directly, closed forms, the paper's ASP gains flagged, and the predicted
stability boundary against runs in virtual time."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from telemu import batch, design
from tests.conftest import preset

control = pytest.importorskip("control")
FINE = 600_000
"""A grid finer than the analysis' own (400 000 points): an 800-tick delay turns the phase once every
7.85 rad/s, which this grid samples at about 1500 points, enough to see every crossing."""


def loop_of(name: str, which: str, *overrides: str) -> design.Margins:
    return next(m for m in design.loops(preset(name, *overrides)) if m.name == which)


@pytest.mark.slow
def test_a_gain_and_a_delay_meet_their_closed_forms():
    T, N = 0.001, 800
    for K in (0.5, 0.99, 1.01, 2.0):
        m = design.analyse(design.Margins("k", "", np.array([K]), design.delay(N)[1], T))
        assert m.gain_margin == pytest.approx(1 / K, rel=1e-9)
        assert m.phase_crossover_rad_s == pytest.approx(math.pi / (N * T), rel=1e-6)
        assert m.max_pole == pytest.approx(K ** (1 / N), abs=1e-9)  # z^N = -K
        assert m.stable == (K < 1)


@pytest.mark.slow
@pytest.mark.parametrize("name, which", [("paper-asp-noload", "set-point"), ("paper-asp-noload", "disturbance"),
                                         ("tuned-asp-noload", "disturbance"), ("baseline-pid", "delayed"),
                                         ("paper-asp-gravity", "mtc")])
def test_margins_agree_with_python_control_and_the_direct_response(name, which):
    m = loop_of(name, which)
    sys_ = control.tf(m.num, m.den, m.T)
    # python-control's frequency response is an independent evaluation of the same L(z).
    w = np.array([0.3, 3.0, 30.0, 300.0])
    assert np.allclose(control.frequency_response(sys_, w).complex.ravel(), m.response(w), rtol=1e-9)
    # Its margins, from its own crossover search on a dense grid of its own response (its default
    # grid is too coarse for hundreds of ticks of delay).
    grid = np.logspace(-3, math.log10(math.pi / m.T * 0.999), 20_000)
    _, pm, _, _, wgc, _ = control.stability_margins(control.frd(sys_, grid))
    # Its crossover is interpolated on its grid, where a delay of 800 ticks turns the phase by up
    # to 0.2 rad between points near 330 rad/s; ours is found by bisection on the response itself.
    assert m.phase_margin_deg == pytest.approx(pm, abs=0.25)
    assert m.gain_crossover_rad_s == pytest.approx(wgc, rel=1e-3)
    # The reported -180 deg crossing is one, and no crossing on a finer grid has a larger |L|.
    if math.isfinite(m.gain_margin):
        L = m.response(np.array([m.phase_crossover_rad_s]))[0]
        assert abs(abs(np.angle(L)) - math.pi) < 1e-6 and 1 / abs(L) == pytest.approx(m.gain_margin)
        fine = m.response(np.linspace(0.01, math.pi / m.T, FINE))
        flips = np.flatnonzero((np.sign(fine.imag[:-1]) != np.sign(fine.imag[1:])) & (fine.real[:-1] < 0)
                               & (np.abs(fine[:-1]) < design.ASYMPTOTE))
        # A crossing lies between two grid points, so its |L| is at least the smaller of theirs.
        below = np.minimum(np.abs(fine[flips]), np.abs(fine[flips + 1]))
        assert np.max(below) <= abs(L) * (1 + 1e-9)
    # The peak sensitivity is what its frequency gives, no point of a finer grid beats it, and
    # looking finely around that grid's own highest point finds the same peak.
    S = lambda w: 1 / np.abs(1 + m.response(np.atleast_1d(w)))  # noqa: E731
    assert S(m.peak_sensitivity_rad_s)[0] == pytest.approx(m.peak_sensitivity, rel=1e-12)
    grid = np.logspace(-3, math.log10(math.pi / m.T * 0.999), FINE)
    s = S(grid)
    assert s.max() <= m.peak_sensitivity * (1 + 1e-9)
    top = int(np.argmax(s))
    around = S(np.linspace(grid[max(top - 1, 0)], grid[min(top + 1, FINE - 1)], 20_001))
    assert around.max() == pytest.approx(m.peak_sensitivity, rel=1e-4)


@pytest.mark.slow
def test_the_paper_asp_gains_are_flagged_and_eq11_meets_its_own_n_s(tmp_path):
    paper = loop_of("paper-asp-noload", "disturbance")
    assert not paper.stable and 1 / paper.gain_margin == pytest.approx(1.14, abs=0.01)  # docs/paper-notes.md
    kpm, kdm = design.eq11_gains(preset("paper-asp-noload").plant.params, 0.8, 1.5)
    assert (kpm, kdm) == pytest.approx((0.0577, 0.00334), rel=2e-3)
    tuned = loop_of("paper-asp-noload", "disturbance", f"master.asp.kpm={kpm}", f"master.asp.kdm={kdm}")
    assert tuned.stable and tuned.peak_sensitivity == pytest.approx(1.5, abs=0.02)
    assert tuned.gain_margin > 1.5 / (1.5 - 1)  # eq. 13: A_m > N_s / (N_s - 1)
    assert tuned.phase_margin_deg > math.degrees(2 * math.asin(1 / 3))  # eq. 13: phi_m > 2 asin(1/(2 N_s))
    done = subprocess.run([sys.executable, "-m", "telemu.cli", "design", "paper-asp-noload", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and "disturbance loop is unstable" in done.stdout
    assert (tmp_path / "nyquist.png").stat().st_size > 20_000
    assert all(m.stable for m in design.loops(preset("tuned-asp-noload")))  # what its CLI prints


@pytest.mark.slow
def test_the_predicted_boundary_is_where_virtual_time_runs_turn_unstable():
    # PID on raw delayed feedback: stable below the critical gain factor GM, unstable above.
    critical = loop_of("baseline-pid", "delayed").gain_margin
    factors = (0.5, 0.8, 1.25, 2.0)
    configs = []
    for f in factors:
        g = f * critical
        configs.append(preset("baseline-pid", f"master.pid.kp={0.92 * g}", f"master.pid.ki={0.1 * g}",
                              f"master.pid.kd={2.0 * g}", "run.duration_s=60"))
    predicted = [next(m for m in design.loops(c) if m.name == "delayed").stable for c in configs]
    assert predicted == [True, True, False, False]
    ran = batch.run_batch(configs, workers=2)
    assert [r.unstable == "" for r in ran.results] == predicted


def test_a_round_trip_too_long_to_analyse_is_refused_naming_the_section(tmp_path):
    done = subprocess.run([sys.executable, "-m", "telemu.cli", "design", "--set", "regulator.cells=8192",
                           "--set", "regulator.control_delay_ms=3000", "--set", "regulator.feedback_delay_ms=3000",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "regulator" in done.stderr and "2000 ticks" in done.stderr


def growth_in_time(m: design.Margins, seconds: float) -> float:
    """The closed loop's free response, stepped as a difference equation (no roots): the impulse
    response of 1 / (den + num), and its growth per second over its last half."""
    from scipy.signal import lfilter

    q = np.polyadd(m.den, m.num)
    n = round(seconds / m.T)
    impulse = np.zeros(n)
    impulse[0] = 1.0
    y = lfilter([1.0], q, impulse)
    envelope = [np.max(np.abs(y[i : i + 2000])) for i in range(n // 2, n - 2000, 2000)]
    slope = np.polyfit(np.arange(len(envelope)) * 2000 * m.T, np.log(envelope), 1)[0]
    return float(slope)


@pytest.mark.slow
def test_an_unstable_loop_shows_its_modes_and_the_gain_that_restores_it_never_margins():
    paper = loop_of("paper-asp-noload", "disturbance")
    assert paper.verdict == "unstable" and not paper.margins_defined
    table = paper.table()
    assert table["why_no_margins"] == "unstable: margins are not defined"
    assert all(table[k] is None for k in ("gain_margin", "phase_margin_deg", "delay_margin_s", "peak_sensitivity"))
    (mode,) = paper.modes  # one growing pair
    assert mode["abs_z"] == pytest.approx(1.00015455, abs=2e-8)
    assert mode["rad_s"] == pytest.approx(3.58, abs=0.02)  # where the phase crosses -180 deg
    # The growth the roots predict is the growth of the loop's own difference equation.
    assert growth_in_time(paper, 120.0) == pytest.approx(mode["growth_per_s"], rel=0.02)
    assert paper.restoring_gain == pytest.approx(0.879, abs=0.002)
    scaled = design.analyse(design.Margins("scaled", "", 0.95 * paper.restoring_gain * paper.num, paper.den, paper.T))
    assert scaled.stable and scaled.margins_defined


def test_the_smo_observer_errors_poles_are_its_code_stepped():
    """design's matrix for the observer error, against master/controllers.py stepping an observer
    that starts 0.5 rad off (u held at 0 so that the measured state stays at rest)."""
    from telemu.master.controllers import Controller

    for c, d in ((1e-4, 1e-3), (5.0, 20.0)):  # the paper's, and a quicker one
        config = preset("paper-smo-noload", "master.pid.kp=0.0", "master.pid.ki=0.0", "master.pid.kd=0.0",
                        "master.smo.initial_offset_rad=0.5", f"master.smo.c={c}", f"master.smo.d={d}")
        A = design.smo_observer_error(config)
        controller = Controller(config.master_setup)
        state = np.array([-0.5, 0.0, 0.0, 0.0])
        for _ in range(3000):
            controller.update(0.0, 0.0, 0.0)
            state = A @ state
            assert -controller.observer.theta == pytest.approx(state[0], rel=1e-9, abs=1e-12)
    (observer,) = design.dynamics(preset("paper-smo-noload"))
    assert observer.verdict == "slow" and observer.slowest_s == pytest.approx(1.0e4, rel=0.01)
    assert sorted(abs(observer.poles))[-2:] == pytest.approx([0.99999902, 0.9999999], abs=2e-9)
    # slow against the run's 30 s by default; a user's own bound judges it instead
    (observer,) = design.dynamics(preset("paper-smo-noload"), settle_s=2e4)
    assert observer.verdict == "settles"


def test_the_smith_predictors_model_is_marginal_and_said_so():
    (model,) = design.dynamics(preset("baseline-sp"))
    assert model.verdict == "marginal" and model.max_pole == pytest.approx(1.0, abs=1e-12)
    assert model.table()["slowest_time_constant_s"] is None


def test_design_json_has_every_figure_and_nulls_where_undefined(capsys):
    import json

    from telemu import cli

    assert cli.main(["design", "paper-asp-noload", "--json"]) == 1
    report = json.loads(capsys.readouterr().out)
    loops = {loop["name"]: loop for loop in report["loops"]}
    assert loops["disturbance"]["gain_margin"] is None and loops["disturbance"]["verdict"] == "unstable"
    assert loops["set-point"]["gain_margin"] == pytest.approx(6.07, abs=0.01)
    assert report["eq11"]["kpm"] == pytest.approx(0.0577, rel=2e-3)


@pytest.mark.slow
def test_a_run_just_inside_the_mismatch_range_stays_bounded_and_one_just_outside_diverges():
    """baseline-sp: the range design gives for delta = real round trip - the model's, against runs
    in virtual time whose predictor is told a wrong round trip (master.model_delay_ms). Outside
    the range the mode grows until the current limit holds it: a limit cycle in u (the arm's angle
    filters it out, so the sweep's verdict, which reads the angle, would not see it)."""
    from telemu import compiled_driver

    config = preset("baseline-sp")
    mm = design.mismatch(config)
    assert mm is not None and not mm.low_bounded and mm.low < 0
    real, limit = config.round_trip_ticks, config.plant.i_max_A
    runs = {}
    for delta in (mm.low, mm.low - 1):
        c = preset("baseline-sp", f"master.model_delay_ms={float(real - delta)}", "run.duration_s=20")
        (loop,) = [m for m in design.loops(c) if m.name == "set-point"]
        runs[delta] = loop, compiled_driver.simulate(c).columns("master")["u"][-5000:]
    inside, u_in = runs[mm.low]
    outside, u_out = runs[mm.low - 1]
    assert inside.stable and np.max(np.abs(u_in)) < limit and np.std(u_in) < 0.5
    assert outside.verdict == "unstable" and np.max(np.abs(u_out)) == pytest.approx(limit)
    assert np.std(u_out) > 5 * np.std(u_in)  # a limit cycle, held by the current limit
    # The model's delay is what the predictor used: set to the regulated round trip, the same run.
    same = [compiled_driver.simulate(preset("baseline-sp", *extra, "run.duration_s=2")).summary()
            for extra in ((f"master.model_delay_ms={float(real)}",), ())]
    assert same[0] == same[1]


def test_the_smos_state_space_poles_are_the_zeros_of_its_factored_loop():
    """Two derivations of the smo's loop with a mismatch: the state-space matrix stepping the
    controller's equations, and the transfer function built factor by factor. Each eigenvalue off
    the origin is a zero of 1 + L(z); at delta = 0 the loop is C P and the observer's modes are
    the observer error's own (they are no part of the loop)."""
    config = preset("paper-smo-noload")
    for delta in (-1, 1, 5):
        poles = np.linalg.eigvals(design.smo_closed_loop(config, delta))
        largest = poles[np.argsort(-np.abs(poles))][:8]
        assert np.max(np.abs(1 + design.smo_loop_at(config, delta)(largest))) < 1e-9
    at_zero = np.sort(np.abs(np.linalg.eigvals(design.smo_closed_loop(config, 0))))[::-1][:2]
    observer = np.sort(np.abs(np.linalg.eigvals(design.smo_observer_error(config))))[::-1][:2]
    assert at_zero == pytest.approx(observer, abs=1e-12)
    (set_point,) = [m for m in design.loops(config) if m.name == "set-point"]
    z = np.exp(1j * np.linspace(0.01, 3.0, 50))
    assert design.smo_loop_at(config, 0)(z) == pytest.approx(set_point.response(z.imag * 0 + np.angle(z) / config.T))


@pytest.mark.slow
def test_the_smo_tolerates_no_mismatch_and_a_run_grows_as_predicted():
    """paper-smo-noload: design says the smo is stable only with its model's delay exact, and gives the
    growth one tick off either way. Runs in virtual time (the MTC off and the current limit far,
    so the loop is the linear one analysed; a step of 1e-16 rad so that nothing saturates in 10 s)
    grow by that rate, round trip after round trip; with the model exact the same run decays."""
    from telemu import compiled_driver

    config = preset("paper-smo-noload")
    mm = design.mismatch(config)
    assert mm is not None and (mm.low, mm.high) == (0, 0) and set(mm.beyond) == {-1, 1}
    real, per = config.round_trip_ticks, config.round_trip_ticks
    for delta in (-1, 0, 1):
        c = preset("paper-smo-noload", f"master.model_delay_ms={float(real - delta)}", "run.duration_s=10",
                   "plant.i_max_A=1000", "slave.mtc.law=off", "master.reference.kind=steps",
                   "master.reference.steps=[[0.5, 1e-16]]")
        u = compiled_driver.simulate(c).columns("master")["u"]
        peaks = np.array([np.max(np.abs(u[i : i + per])) for i in range(500 + per, len(u) - per, per)])
        growth = np.log(peaks[1:] / peaks[:-1]) / (per * config.T)
        if delta == 0:
            assert np.all(growth < 0)
        else:
            (loop,) = [m for m in design.loops(c) if m.name == "set-point"]
            assert loop.verdict == "unstable" and not loop.margins_defined
            predicted = loop.modes[0]["growth_per_s"]  # its model 800 - delta ticks, not 800
            assert predicted == pytest.approx(mm.beyond[delta], rel=0.01)
            # the envelope of modes a few 1e-6 apart in |z| beats; its last four round trips average out
            assert np.mean(growth[-4:]) == pytest.approx(predicted, rel=0.05)


@pytest.mark.slow
def test_a_sweep_carries_each_cells_design_figures(tmp_path, capsys):
    """`telemu sweep --design`: the mismatch that design calls unstable, side by side with the run."""
    import csv

    from telemu import cli

    out = tmp_path / "sweep"
    assert cli.main(["sweep", "baseline-sp", "--duration", "1", "--vary", "master.model_delay_ms=803.0,804.0",
                     "--design", "--workers", "1", "--out", str(out)]) == 0
    with open(out / "results.csv", newline="") as f:
        rows = {r["master.model_delay_ms"]: r for r in csv.DictReader(f)}
    assert rows["803.0"]["design.set-point.verdict"] == "stable" and rows["803.0"]["design.mismatch.low_ticks"] == "-3"
    assert rows["804.0"]["design.set-point.verdict"] == "unstable"
    assert rows["804.0"]["design.set-point.gain_margin"] == ""  # not defined for an unstable loop
    unstable = rows["804.0"]
    assert (unstable["design.mismatch.low_ticks"], unstable["design.mismatch.configured_ticks"]) == ("-3", "-4")


def test_the_adaptive_regulators_choices_are_judged_by_the_loops_they_make():
    drift = design.report(preset("drift-adaptive"), "drift-adaptive", 1.5)
    assert drift.adaptive is not None and drift.adaptive.longest == 2000
    assert drift.adaptive.stable == "every choice"  # its ASP's delay margin, 2.0 s, covers them
    assert drift.adaptive.stable_up_to == drift.round_trip_ticks + drift.mismatch.high
    paper = design.adaptive_choices(preset("paper-asp-noload", "regulator.mode='adaptive'"), None)
    assert paper is not None and paper.stable.startswith("none")


def test_every_scheme_names_what_design_analyses_of_it():
    """master/schemes.py's entry says what `telemu design` analyses of each scheme: a SchemeDesign
    that loads, whose loops are the ones the report shows; a scheme without linear loops says why."""
    from telemu.master.schemes import SCHEMES

    shown = {"asp": ["set-point", "disturbance"], "sp": ["set-point"], "smo": ["set-point"], "pid": ["delayed"],
             "cdob": ["cdob"], "wave": []}
    presets = {"asp": "paper-asp-noload", "sp": "baseline-sp", "smo": "paper-smo-noload", "pid": "baseline-pid",
               "cdob": "baseline-cdob", "wave": "baseline-wave"}
    assert set(shown) == set(SCHEMES)
    for name in SCHEMES:
        scheme_design = design.scheme_design(name)
        assert isinstance(scheme_design, design.SchemeDesign), name
        config = preset(presets[name], "slave.mtc.law='off'")
        assert config.master.configuration == name
        assert [m.name for m in design.loops(config)] == shown[name], name
        assert bool(scheme_design.not_analysed) == (not shown[name]), name
    # A mismatch range for each scheme with a model of the round trip: the predictors and the SMO's observer.
    assert {name for name in SCHEMES if design.scheme_design(name).mismatch is not None} == {"asp", "sp", "smo"}
    assert design.scheme_design("plugin") is None
