"""The run directory's CSV writer (common/recording.py): csv.writer's bytes, batched."""

from __future__ import annotations

import csv
import io

from telemu.common import recording as rec
from telemu.common.endpoint import Arrival, Status
from telemu.master.core import MasterRow


def rows(n):
    return [MasterRow(k, k * 1e-3, 1.0 / (k + 1), -k * 0.1, 1e-17 * k, 2.5e16 * k, "RUNNING", float("inf"),
                      -1 if k % 3 else k, k % 7, 2 ** 62) for k in range(n)]


def csv_bytes(columns, records):
    out = io.StringIO(newline="")
    writer = csv.writer(out)
    writer.writerow(columns)
    writer.writerows(records)
    return out.getvalue().encode()


def test_rows_written_one_by_one_are_csv_writer_s_bytes(tmp_path):
    columns = rec.columns_of(MasterRow)
    log = rec.CsvLog(tmp_path / "m.csv", columns, batch=32)
    for row in rows(100):
        log.write(row)
    log.close()
    assert (tmp_path / "m.csv").read_bytes() == csv_bytes(columns, rows(100))
    assert log.rows == 100


def test_a_flush_writes_the_part_batch_and_the_count_is_of_rows_given(tmp_path):
    columns = rec.columns_of(Arrival)
    log = rec.CsvLog(tmp_path / "a.csv", columns, flush_s=0.5, batch=32)
    given = [Arrival(k, k, 7, Status.OK, 1000 * k) for k in range(5)]
    for arrival in given:
        log.write(arrival)
    assert log.rows == 5
    log.maybe_flush(0.1)  # not yet due: the batch may still wait
    log.maybe_flush(0.6)
    assert (tmp_path / "a.csv").read_bytes() == csv_bytes(columns, given)  # before close
    log.write_many(given)
    log.close()
    assert (tmp_path / "a.csv").read_bytes() == csv_bytes(columns, given + given)
