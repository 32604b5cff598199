"""Sweeps and comparisons (telemu/experiment.py, experiment_report.py, verdict.py): identical
traces, executors that agree, resuming, verdicts and the statistics of the tables."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from telemu import experiment as ex
from telemu import experiment_report as report
from telemu.common.process import StartupError
from telemu.verdict import verdict
from telemu.virtual_driver import simulate
from tests.conftest import preset

AXES = ["slave.mtc.k=200,1000", "netem.master_to_slave.loss.p=0,0.3"]


def telemu(*args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, "-m", "telemu.cli", *args], capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, done.stderr + done.stdout
    return done


def rows(out: Path) -> list[dict]:
    with open(out / ex.RESULTS_CSV, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_every_configuration_in_a_cell_meets_the_same_trace_byte_for_byte():
    fates = {}
    # Wave datagrams carry waves, and the adaptive regulator's control datagrams 16 bytes more:
    # netem's fates depend on neither.
    for name, *more in (("paper-asp-gravity",), ("paper-smo-gravity",), ("baseline-pid",), ("baseline-cdob",),
                        ("baseline-wave",), ("paper-asp-gravity", "regulator.mode='adaptive'")):
        run = simulate(preset(name, "run.duration_s=3", "netem.master_to_slave.loss.p=0.2",
                              "netem.slave_to_master.duplicate=0.1", "run.seed=5", *more))
        fates[(name, *more)] = {d: [(f.index, f.seq, f.arrival_ns, f.scheduled_ns, f.released_ns, f.outcome)
                           for f in rows_] for d, rows_ in run.fates.items()}
    first = fates[("paper-asp-gravity",)]
    assert len(fates) == 6 and all(f == first for f in fates.values())
    assert any(f[-1] == "lost" for f in first["master_to_slave"])  # a trace with something in it


@pytest.mark.slow
def test_compare_records_one_digest_per_cell_and_seed_and_draws_the_overlay(tmp_path):
    out = tmp_path / "cmp"
    telemu("compare", "paper-asp-gravity", "paper-smo-gravity", "baseline-sp", "--vary", AXES[1],
           "--seeds", "2", "--duration", "3", "--out", str(out))
    digests: dict[tuple, set] = {}
    for row in rows(out):
        digests.setdefault((row["netem.master_to_slave.loss.p"], row["seed"]), set()).add(row["trace_sha256"])
    assert len(digests) == 4 and all(len(d) == 1 for d in digests.values())
    assert len({next(iter(d)) for d in digests.values()}) == 4  # and cells and seeds do differ
    assert (out / "overlay.png").stat().st_size > 10_000
    md = (out / "results.md").read_text()
    assert "| netem.master_to_slave.loss.p | paper-asp-gravity | paper-smo-gravity | baseline-sp |" in md


@pytest.mark.slow
def test_compare_puts_every_scheme_side_by_side(tmp_path):
    schemes = ("paper-asp-noload", "paper-smo-noload", "baseline-sp", "baseline-pid", "baseline-cdob",
               "baseline-wave")
    out = tmp_path / "all"
    telemu("compare", *schemes, "--duration", "3", "--out", str(out))
    assert {row["config"] for row in rows(out)} == set(schemes)
    assert "| cell | " + " | ".join(schemes) + " |" in (out / "results.md").read_text()
    assert len({row["trace_sha256"] for row in rows(out)}) == 1
    assert "## contact.peak_Nm" not in (out / "results.md").read_text()  # no wall, no contact tables


def test_compare_at_a_wall_tables_the_contact_on_one_trace(tmp_path):
    out = tmp_path / "wall"
    telemu("compare", "paper-asp-noload", "baseline-wave", "--set", "slave.wall={position_rad=0.8}",
           "--duration", "3", "--out", str(out))
    found = rows(out)
    assert len({row["trace_sha256"] for row in found}) == 1
    assert all(float(row["contact.peak_Nm"]) > 0 and int(row["contact.contacts"]) >= 1 for row in found)
    md = (out / "results.md").read_text()
    for table in ("## contact.peak_Nm", "## contact.bounces", "## contact.energy_J"):
        assert table in md


def test_compare_refuses_configurations_on_different_networks():
    scenarios = ex.plan(["paper-asp-noload", "example-harsh-network"], [], 1, ["run.duration_s=1"])
    with pytest.raises(StartupError, match=r"differ in \[netem\]"):
        ex.check_same_network(scenarios)


def run_local(out: Path, dask: str | None = None) -> bytes:
    axes = ex.parse_vary(AXES)
    scenarios = ex.plan(["paper-asp-gravity"], axes, 2, ["run.duration_s=3"])
    ex.check_manifest(out, {"test": 1}, force=False)
    results = ex.Results(out, axes)
    ex.run_scenarios(scenarios, axes, results, dask=dask, workers=2)
    results.rewrite(scenarios)
    return (out / ex.RESULTS_CSV).read_bytes()


@pytest.mark.slow
def test_a_real_dask_cluster_gives_the_same_results_csv(tmp_path):
    distributed = pytest.importorskip("distributed")
    local = run_local(tmp_path / "local")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        remote = run_local(tmp_path / "dask", dask=cluster.scheduler_address)
    assert remote == local
    assert len(local.splitlines()) == 1 + 8


@pytest.mark.slow
def test_an_interrupted_sweep_resumes_without_redoing_what_it_finished(tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "paper-asp-gravity", "--vary", AXES[0], "--vary", AXES[1], "--seeds", "2",
            "--duration", "2", "--out", str(out)]
    telemu(*args)
    whole = (out / ex.RESULTS_CSV).read_bytes()
    lines = whole.splitlines(keepends=True)
    (out / ex.RESULTS_CSV).write_bytes(b"".join(lines[:4]))  # stopped after three runs
    again = telemu(*args).stdout
    assert "8 runs (5 now, 3 from before)" in again
    assert (out / ex.RESULTS_CSV).read_bytes() == whole
    assert "(0 now, 8 from before)" in telemu(*args).stdout
    other = subprocess.run([sys.executable, "-m", "telemu.cli", *args[:-2], "--seeds", "3", "--out", str(out)],
                           capture_output=True, text=True, timeout=60)
    assert other.returncode == 2 and "holds a different sweep" in other.stderr


@pytest.mark.slow
def test_the_verdict_finds_the_literal_eq57_unstable_and_the_corrected_law_stable(tmp_path):
    out = tmp_path / "v"
    telemu("sweep", "paper-asp-gravity", "--vary", "slave.mtc.law=corrected,paper-eq57", "--duration", "6",
           "--out", str(out))
    got = {r["slave.mtc.law"]: (r["stable"], r["why_unstable"]) for r in rows(out)}
    assert got["corrected"] == ("True", "")
    assert got["paper-eq57"][0] == "False" and "rad" in got["paper-eq57"][1]


def test_the_growth_rule():
    t = np.arange(5000) * 1e-3
    r = np.sin(t)
    L = 400
    steady = np.concatenate([np.zeros(L), r[:-L]]) + 0.01 * np.sin(30 * t)
    assert verdict(steady, r, L) == ""
    growing = steady + 1e-3 * np.exp(1.5 * t)
    assert "growing" in verdict(growing, r, L)
    assert "non-finite" in verdict(np.append(steady, np.nan), r, L)
    assert "reached" in verdict(steady + 60.0, r, L)


def test_the_tables_intervals_are_students():
    values = [0.11, 0.13, 0.09, 0.12, 0.10]
    mean, sd, half = report.interval(values)
    assert mean == pytest.approx(np.mean(values))
    assert sd == pytest.approx(np.std(values, ddof=1))
    assert half == pytest.approx(stats.t.ppf(0.975, 4) * sd / np.sqrt(5), rel=1e-3)
    many = list(np.linspace(0, 1, 40))
    assert report.interval(many)[2] == pytest.approx(1.96 * np.std(many, ddof=1) / np.sqrt(40))
    assert np.isnan(report.interval([1.0])[2])


def test_a_bad_axis_stops_the_sweep_before_anything_runs(tmp_path):
    done = subprocess.run([sys.executable, "-m", "telemu.cli", "sweep", "--vary", "slave.mtc.k=100,-5",
                           "--out", str(tmp_path / "x")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "slave.mtc.k" in done.stderr
    assert not (tmp_path / "x" / ex.RESULTS_CSV).exists()


@pytest.mark.slow
def test_a_results_file_that_is_not_a_sweeps_is_refused_in_one_line(tmp_path):
    out = tmp_path / "sweep"
    args = ["sweep", "--vary", "slave.mtc.k=200,1000", "--duration", "1", "--out", str(out)]
    telemu(*args)
    (out / ex.RESULTS_CSV).write_text("who,what\n1,2\n")
    done = subprocess.run([sys.executable, "-m", "telemu.cli", *args], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "not a results file this sweep wrote" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.slow
def test_the_results_script_writes_every_section_from_its_own_runs(tmp_path):
    out = tmp_path / "results.md"
    script = Path(__file__).parent.parent / "scripts" / "results.py"
    # One seed: the intervals of several are the sweep's own code, tested by the compare tests above.
    # The drift runs cut to 25 s (on the cores engine they are most of the script's time).
    done = subprocess.run([sys.executable, str(script), "--seeds", "1", "--duration", "3", "--drift-duration", "25",
                           "--no-figures", "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    text = out.read_text()
    for heading in ("## The paper's properties", "## The MTC gain", "## Every scheme under the same networks",
                    "## Ablations", "## Beyond 400 ms: the adaptive regulator", "## At a wall",
                    "## Which of the paper's claims the numbers support"):
        assert heading in text
    assert "--seeds 1 --duration 3" in text and "| wave (`baseline-wave`) |" in text
    assert text.count(": supported") + text.count(": not supported") >= 5
