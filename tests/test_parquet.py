"""Run files in Parquet (common/parquet_log.py): the same values as the CSVs, read back by
report, plot and replay, in virtual and in real time."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from telemu import rundir
from telemu.common import recording as rec
from telemu.common.endpoint import Arrival
from telemu.common.parquet_log import ROW_GROUP, ParquetLog, column_types
from telemu.common.schema import ConfigError
from tests.conftest import preset
from tests.harness import telemu_here

pytest.importorskip("pyarrow")

STEMS = (rec.MASTER, rec.SLAVE, rec.NETEM, *rec.ARRIVALS.values())


def telemu(*args: str, timeout: float = 120):
    """`telemu ARGS`, which must succeed: a real-time run as processes, the rest in this process."""
    if args[0] == "run":
        done = subprocess.run([sys.executable, "-m", "telemu.cli", *args], capture_output=True, text=True,
                              timeout=timeout)
    else:
        done = telemu_here(*args)
    assert done.returncode == 0, done.stderr + done.stdout
    return done


def same_files(csv_run: Path, parquet_run: Path) -> None:
    for stem in STEMS:
        a = rec.read_columns(csv_run / f"{stem}.csv")
        b = rec.read_columns(parquet_run / f"{stem}.parquet")
        assert list(a) == list(b), stem
        for column in a:
            assert a[column].dtype == b[column].dtype and np.array_equal(a[column], b[column]), (stem, column)


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["compiled", "cores"])
@pytest.mark.parametrize("name", ["paper-asp-gravity", "example-harsh-network"])
def test_a_virtual_run_in_parquet_holds_the_csvs_values_and_replays_exactly(tmp_path, name, engine):
    csv_run, parquet_run = tmp_path / "csv", tmp_path / "parquet"
    config = preset(name, "run.duration_s=3.0")
    if engine == "compiled" and rundir.engine_for(config)[0] != "compiled":
        pytest.skip("the compiled kernel does not run this here")
    rundir.prepare(csv_run), rundir.prepare(parquet_run)
    rundir.simulate_into(csv_run, config, engine=engine)
    rundir.simulate_into(parquet_run, preset(name, "run.duration_s=3.0", "run.file_format='parquet'"),
                         engine=engine)
    assert not list(parquet_run.glob("*.csv")) and not list(parquet_run.glob("*.part*"))
    same_files(csv_run, parquet_run)
    summaries = [json.loads((d / rec.SUMMARY_JSON).read_text()) for d in (csv_run, parquet_run)]
    assert summaries[0] == summaries[1]
    reported = telemu("report", str(parquet_run)).stdout
    assert "transparency" in reported
    replayed = telemu("sim", "--replay", str(parquet_run), "--out", str(tmp_path / "replay")).stdout
    assert "max |theta_act - recorded| = 0.000e+00 rad" in replayed
    assert (tmp_path / "replay" / "slave.parquet").is_file()


@pytest.mark.slow
def test_plot_reads_parquet(tmp_path):
    telemu("sim", "paper-asp-noload", "--duration", "2", "--file-format", "parquet", "--out", str(tmp_path / "run"))
    written = telemu("plot", str(tmp_path / "run")).stdout.split()
    assert {Path(p).name for p in written} >= {"tracking.png", "errors.png", "network.png"}


@pytest.mark.realtime
def test_a_real_time_run_in_parquet_replays_exactly(tmp_path):
    run = tmp_path / "rt"
    telemu("run", "paper-asp-noload", "--headless", "--duration", "4", "--file-format", "parquet",
           "--set", "run.late_tick_limit=1.0",
           "--out", str(run), timeout=90)
    assert sorted(p.name for p in run.glob("*.parquet")) == sorted(f"{s}.parquet" for s in STEMS)
    slave = rec.read_columns(run / "slave.parquet")
    assert len(slave["k"]) == 4000 and rec.LATENESS_COLUMN in slave
    replayed = telemu("sim", "--replay", str(run), "--out", str(tmp_path / "replay")).stdout
    assert "max |theta_act - recorded| = 0.000e+00 rad" in replayed
    summary = json.loads((run / rec.SUMMARY_JSON).read_text())
    assert summary["transparency_max_rad"] < 1e-9


def test_rows_are_kept_across_row_groups_whatever_way_they_come(tmp_path):
    log = ParquetLog(tmp_path / "a.parquet", column_types(Arrival), row_group=1000)
    rows = [Arrival(k, k, 7, "on_time" if k % 3 else "late", k * 1000) for k in range(2500)]
    for row in rows[:1700]:
        log.write(row)
    log.write_many(rows[1700:2100])
    log.write_columns([list(c) for c in zip(*rows[2100:], strict=True)])
    log.close()
    back = rec.read_columns(tmp_path / "a.parquet")
    assert back["tick"].tolist() == list(range(2500))
    assert back["status"].tolist() == [r.status for r in rows]
    assert log.rows == 2500 and ROW_GROUP > 1000


def test_a_forged_headers_u64_labels_are_held_to_int64_and_nothing_raises(tmp_path):
    log = ParquetLog(tmp_path / "a.parquet", column_types(Arrival))
    log.write(Arrival(0, 2**64 - 1, 2**32 - 1, "bad_tag", -(2**64)))
    log.write(Arrival(1, -1, 0, "too_short", 0))
    log.close()
    back = rec.read_columns(tmp_path / "a.parquet", ("seq", "delay_ns"))
    assert back["seq"].tolist() == [2.0**63, -1.0]  # 2^63 - 1 as float64
    assert back["delay_ns"].tolist() == [-(2.0**63), 0.0]


def test_an_empty_or_unclosed_file_reads_as_empty_or_says_so(tmp_path):
    ParquetLog(tmp_path / "empty.parquet", column_types(Arrival)).close()
    assert len(rec.read_columns(tmp_path / "empty.parquet")["tick"]) == 0
    torn = tmp_path / "torn.parquet"
    torn.write_bytes((tmp_path / "empty.parquet").read_bytes()[:-12])
    with pytest.raises(rec.BadRunFile, match="not a Parquet file telemu wrote"):
        rec.read_columns(torn)
    with pytest.raises(rec.BadRunFile, match="has no column nope"):
        rec.read_columns(tmp_path / "empty.parquet", ("nope",))


def test_the_format_is_a_checked_key_and_a_flag():
    with pytest.raises(ConfigError, match=r"run\.file_format.*csv.*parquet"):
        preset("paper-asp-noload", "run.file_format='hdf5'")
    done = subprocess.run([sys.executable, "-m", "telemu.cli", "sim", "--file-format", "hdf5"],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and "--file-format" in done.stderr
