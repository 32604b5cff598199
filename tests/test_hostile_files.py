"""Every reader of a run directory is a parser of hostile input (docs/security.md): the files of a
real run, mutated (truncated, bit-flipped, huge and non-finite numbers, wrong types, deep nesting,
missing and extra columns, binary junk), and each reader run on them, in this process, through the
command's own entry point (TELEMU_HOSTILE_EXAMPLES and TELEMU_HOSTILE_PLOTS set how many
examples; 400 and 25 pass). Never a traceback; a refusal is one line naming the file, exit 2 (or 1
for a run that reads but cannot be replayed exactly); nothing is left half written."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from telemu import cli, rundir
from tests.conftest import preset

FILES = ("config.toml", "meta.json", "summary.json", "master.csv", "slave.csv", "netem.csv",
         "master_arrivals.csv", "slave_arrivals.csv", "manifest.json")
NUMBERS = ("1" + "0" * 25, "-1" + "0" * 25, "nan", "inf", "-inf", "1e999", "-0", "9223372036854775808",
           "0x10", "1_000", "", " 1", "true", "1e-400")
"""What a hostile hand puts where a number was."""


@pytest.fixture(scope="module")
def real_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("hostile") / "run"
    rundir.prepare(out)
    rundir.simulate_into(out, preset("paper-asp-noload", "run.duration_s=0.3"), engine="cores")
    return out


def _replace_number(data: bytes, at: float, number: str) -> bytes:
    """The number nearest `at` (a fraction of the file) replaced by `number`."""
    text = data.decode("latin-1")
    start = int(at * len(text))
    while start < len(text) and not text[start].isdigit():
        start += 1
    if start >= len(text):
        return data
    end = start
    while end < len(text) and (text[end].isdigit() or text[end] in ".e-+"):
        end += 1
    while start > 0 and (text[start - 1].isdigit() or text[start - 1] in ".-"):
        start -= 1
    return (text[:start] + number + text[end:]).encode("latin-1")


def _mutations():
    position = st.floats(0, 1)
    return st.one_of(
        st.tuples(st.just("truncate"), position),
        st.tuples(st.just("flip"), st.lists(st.tuples(position, st.integers(0, 7)), min_size=1, max_size=8)),
        st.tuples(st.just("number"), position, st.sampled_from(NUMBERS)),
        st.tuples(st.just("junk"), st.binary(max_size=300)),
        st.tuples(st.just("nest"), st.sampled_from(("[", "{\"a\":", "a = [", "a = {b = "))),
        st.tuples(st.just("header"), st.sampled_from(("drop", "extra", "rename", "duplicate"))),
        st.tuples(st.just("type"), st.sampled_from(("\"text\"", "[]", "{}", "null", "-1", "1e308"))),
        st.tuples(st.just("delete"),),
        st.tuples(st.just("empty"),),
    )


def mutate(path: Path, mutation: tuple) -> None:
    kind, *how = mutation
    data = path.read_bytes()
    if kind == "truncate":
        data = data[:int(how[0] * len(data))]
    elif kind == "flip":
        flipped = bytearray(data)
        for at, bit in how[0]:
            if flipped:
                flipped[min(int(at * len(flipped)), len(flipped) - 1)] ^= 1 << bit
        data = bytes(flipped)
    elif kind == "number":
        data = _replace_number(data, how[0], how[1])
    elif kind == "junk":
        data = how[0]
    elif kind == "nest":
        data = (how[0] * 50_000).encode()
    elif kind == "header":
        header, _, rest = data.partition(b"\r\n" if b"\r\n" in data else b"\n")
        names = header.split(b",")
        if how[0] == "drop":
            names = names[1:]
        elif how[0] == "extra":
            names.append(b"extra")
        elif how[0] == "rename":
            names[-1] = b"renamed"
        else:
            names[-1] = names[0]
        data = b",".join(names) + b"\r\n" + rest
    elif kind == "type":  # a JSON or TOML value replaced by one of another type
        data = _replace_number(data, 0.5, how[0])
    elif kind == "delete":
        path.unlink()
        return
    else:
        data = b""
    path.write_bytes(data)


def run_reader(argv: list[str]) -> tuple[int, str, str]:
    """`telemu ARGV` in this process: its exit status, and what it printed and said on stderr.
    An exception out of the command is the failure this test exists to find."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        status = cli.main(argv)
    return status, out.getvalue(), err.getvalue()


def _check_refusal(reader: str, status: int, printed: str, said: str) -> None:
    assert "Traceback" not in said
    if status == 0:
        return
    assert status in (1, 2), said
    lines = [line for line in said.splitlines() if not line.startswith("telemu: note:")]
    if reader == "verify" and status == 1:  # its verdict, on stdout: the files differ
        assert not lines and printed.strip(), printed
        return
    assert len(lines) == 1 and lines[0].startswith("telemu: "), said


READERS = {
    "replay": lambda run, out: ["sim", "--replay", str(run), "--out", str(out)],
    "report": lambda run, out: ["report", str(run)],
    "report --json": lambda run, out: ["report", "--json", str(run)],
    "verify": lambda run, out: ["report", "--verify", str(run)],
}


@settings(max_examples=int(os.environ.get("TELEMU_HOSTILE_EXAMPLES", "80")), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(name=st.sampled_from(FILES), mutation=_mutations(), reader=st.sampled_from(sorted(READERS)))
def test_a_mutated_run_file_is_refused_in_one_line_or_read(real_run, tmp_path, name, mutation, reader):
    run = tmp_path / "run"
    shutil.rmtree(run, ignore_errors=True)
    shutil.copytree(real_run, run)
    if (run / name).exists():
        mutate(run / name, mutation)
    out = tmp_path / "out"
    shutil.rmtree(out, ignore_errors=True)
    status, printed, said = run_reader(READERS[reader](run, out))
    _check_refusal(reader, status, printed, said)
    if status != 0 and reader == "replay":
        assert not out.exists(), f"a refused replay left {sorted(os.listdir(out))}"


@settings(max_examples=int(os.environ.get("TELEMU_HOSTILE_PLOTS", "4")), deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(name=st.sampled_from(FILES), mutation=_mutations())
def test_plot_of_a_mutated_run_draws_it_or_writes_nothing(real_run, tmp_path, name, mutation):
    """The figures are all drawn before any is written (a second or so an example: fewer here)."""
    run = tmp_path / "run"
    shutil.rmtree(run, ignore_errors=True)
    shutil.copytree(real_run, run)
    if (run / name).exists():
        mutate(run / name, mutation)
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    status, printed, said = run_reader(["plot", str(run)])
    _check_refusal("plot", status, printed, said)
    if status != 0:
        assert {p.name: p.read_bytes() for p in run.iterdir()} == before


@settings(max_examples=int(os.environ.get("TELEMU_HOSTILE_EXAMPLES", "80")) // 4, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutation=_mutations())
def test_a_mutated_trace_is_refused_in_one_line_or_tabulated(tmp_path, mutation):
    """`telemu maketable TRACE`: a measured delay trace, mutated."""
    trace = tmp_path / "trace.csv"
    trace.write_text("delay_ms\n" + "".join(f"{100 + (i * 37) % 300}.{i % 10}\n" for i in range(200)))
    mutate(trace, mutation)
    status, printed, said = run_reader(["maketable", str(trace)])
    _check_refusal("maketable", status, printed, said)
    assert status != 0 or len(printed.split()) >= 4096
