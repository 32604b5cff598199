"""tc-netem compatibility (netem/tc.py, tc_models.py, tc_link.py, dist_tables.py): the language,
the tables, the kernel's draws and chains, and a real run described only by tc lines."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from telemu.common.schema import ConfigError, build, to_table
from telemu.netem import dist_tables
from telemu.netem.config import LinkConfig
from telemu.netem.control import ControlEndpoint
from telemu.netem.link import Link, Outcome
from telemu.netem.tc import format_line, show_line
from telemu.netem.tc_models import TcDelay, TcGemodelLoss, TcStateLoss
from telemu.netem.tc_random import NETEM_DIST_SCALE, CRandom, tabledist
from tests.conftest import preset
from tests.harness import telemu_here
from tests.test_netem_control import ask, pair

SYSTEM = Path("/usr/lib/x86_64-linux-gnu/tc")
KEY = "netem.master_to_slave"


def link_of(line: str, seed: int = 1, version: str | None = None) -> LinkConfig:
    table = {"tc": line} | ({} if "seed" in line else {"seed": seed}) | ({"tc_version": version} if version else {})
    return build(LinkConfig, table, KEY)


def table_of(line: str) -> dict:
    return to_table(link_of(line))


# -- the language ------------------------------------------------------------------------------

MAN_PAGE = {  # the tc-netem(8) examples, and what each must become
    "tc qdisc add dev eth0 root netem delay 100ms": {"delay": {"delay_ms": 100.0, "jitter_ms": 0.0}},
    "tc qdisc change dev eth0 root netem delay 100ms 10ms": {"delay": {"jitter_ms": 10.0}},
    "tc qdisc change dev eth0 root netem delay 100ms 10ms 25%": {"delay": {"correlation_pct": 25.0}},
    "tc qdisc change dev eth0 root netem delay 100ms 20ms distribution normal":
        {"delay": {"distribution": "normal", "jitter_ms": 20.0}},
    "tc qdisc change dev eth0 root netem loss 0.1%": {"loss": {"kind": "tc_random", "p_pct": 0.1}},
    "tc qdisc change dev eth0 root netem loss 0.3% 25%": {"loss": {"p_pct": 0.3, "correlation_pct": 25.0}},
    "tc qdisc change dev eth0 root netem duplicate 1%": {"duplicate": 0.01},
    "tc qdisc change dev eth0 root netem corrupt 0.1%": {"corrupt": 0.001},
    "tc qdisc change dev eth0 root netem delay 10ms reorder 25% 50%":
        {"reorder_pct": 25.0, "reorder_correlation_pct": 50.0},
    "tc qdisc change dev eth0 root netem reorder 25% gap 5 delay 10ms": {"reorder_gap": 5, "reorder_pct": 25.0},
    "tc qdisc add dev eth0 root netem rate 5kbit 20 100 5":
        {"rate_kbps": 5.0, "rate_overhead_bytes": 20, "rate_cell_bytes": 100, "rate_cell_overhead_bytes": 5},
    "tc qdisc add dev eth0 root handle 1:0 netem delay 100ms limit 5000": {"queue_limit": 5000},
    "netem delay 100ms 20ms 25% distribution paretonormal loss 0.3% 25%":
        {"delay": {"distribution": "paretonormal", "correlation_pct": 25.0}, "loss": {"p_pct": 0.3}},
    "netem delay 250ms 10ms loss gemodel 1% 10% 70% 0.1% duplicate 1% corrupt 0.1% reorder 25% 50% "
    "rate 1mbit limit 1000": {"loss": {"kind": "tc_gemodel", "p_pct": 1.0, "r_pct": 10.0,
                                       "one_minus_h_pct": 70.0, "one_minus_k_pct": 0.1},
                              "rate_kbps": 1000.0, "queue_limit": 1000, "corrupt": 0.001},
    "netem loss state 1% 30% 5% 40% 0.5%": {"loss": {"kind": "tc_state", "p13_pct": 1.0, "p31_pct": 30.0,
                                                   "p32_pct": 5.0, "p23_pct": 40.0, "p14_pct": 0.5}},
    "netem loss state 2%": {"loss": {"p31_pct": 98.0, "p32_pct": 0.0, "p23_pct": 100.0, "p14_pct": 0.0}},
    "netem loss gemodel 5%": {"loss": {"r_pct": 95.0, "one_minus_h_pct": 100.0, "one_minus_k_pct": 0.0}},
    "netem latency 1s 300ms drop 2% seed 42": {"delay": {"delay_ms": 1000.0}, "loss": {"p_pct": 2.0},
                                               "seed": 42},
    "netem del 100 dup 1%": {"delay": {"delay_ms": 0.0001}, "duplicate": 0.01},  # abbreviated; 100 is ns (6.9)
    "tc qdisc add dev eth0 root netem slot 800us 5ms packets 10":
        {"slot": {"min_ms": 0.8, "max_ms": 5.0, "packets": 10}},
    "netem delay 1ms slot distribution pareto 1ms 0.5ms packets 64 bytes 4096":
        {"slot": {"distribution": "pareto", "delay_ms": 1.0, "jitter_ms": 0.5, "packets": 64, "bytes": 4096}},
}


def subset(expected: dict, actual: dict) -> bool:
    return all(subset(v, actual[k]) if isinstance(v, dict) else actual[k] == v for k, v in expected.items())


@pytest.mark.parametrize("line", MAN_PAGE)
def test_every_man_page_example_becomes_the_documented_models(line):
    table = table_of(line) if "seed" not in line else to_table(build(LinkConfig, {"tc": line}, KEY))
    assert table["semantics"] == "tc"
    assert subset(MAN_PAGE[line], table), table


@pytest.mark.parametrize("line, token", [
    ("delay 100ms 10ms distribution normal ecn", "ecn"), ("delay 10ms slot 800us 5ms packets", "packets"),
    ("delay 100xs", "100xs"), ("delya 100ms", "delya"), ("loss 120%", "120%"), ("delay", "delay"),
    ("delay 100ms delay 200ms", "delay"), ("rate 10%", "10%"), ("limit many", "many"),
    ("loss gemodel", "gemodel"), ("delay nan", "nan"), ("seed -", "-"),
])
def test_a_malformed_line_gets_one_error_naming_its_token(line, token):
    with pytest.raises(ConfigError) as e:
        link_of(line)
    assert e.value.key.startswith(KEY) and repr(token) in str(e.value)


def test_what_tc_itself_refuses_is_refused_with_its_reason():
    with pytest.raises(ConfigError, match="distribution specified but no latency and jitter values"):
        link_of("delay 100ms distribution normal")
    with pytest.raises(ConfigError, match="reordering not possible without specifying some delay"):
        link_of("reorder 25%")
    # tc-netem(8)'s own example, which tc refuses:
    with pytest.raises(ConfigError, match="gap specified without reorder probability"):
        link_of("gap 5 delay 10ms")
    with pytest.raises(ConfigError, match="gap specified without reorder probability"):
        link_of("delay 10ms reorder 0% gap 5")
    with pytest.raises(ConfigError, match=r"'\.5%': is not a tc-netem keyword"):  # a number must start with a digit
        link_of("delay 10ms 5ms .5%")
    with pytest.raises(ConfigError, match=r"'\.5%': is not random, state, gemodel or a percentage"):
        link_of("loss .5%")
    with pytest.raises(ConfigError, match="shorter than the slot's minimum"):
        link_of("slot 5ms 2ms")
    with pytest.raises(ConfigError, match="not a positive jitter"):
        link_of("slot distribution normal 2ms 0ms")
    for line in ("delay 10ns", "delay 1e999ms", "delay 0x10ms", "delay 1_000us", "limit 4294967296", "gap 08",
                 "gap -1", "seed 18446744073709551616", "delay -5ms"):
        with pytest.raises(ConfigError):
            link_of(line, version="6.8") if line == "delay 10ns" else link_of(line)
    with pytest.raises(ConfigError, match="cannot go with loss"):
        build(LinkConfig, {"tc": "delay 10ms", "loss": {"kind": "bernoulli", "p": 0.1}}, KEY)


# The Linux kernel's own tc tests for netem (tools/testing/selftests/tc-testing/tc-tests/qdiscs/
# netem.json in torvalds/linux, at 779f966f16db): each case's options, and the pattern `tc qdisc
# show` must match (after "qdisc netem 1: root refcnt N "). Every case expects success. Two are
# not about the options (4502 deletes the qdisc; 0785 shows classes, which netem has none of).
KERNEL_CASES = [
    ("cb28", "", r"limit"),
    ("a089", "limit 200", r"limit 200"),
    ("3449", "delay 100ms", r".*delay 100ms"),
    ("3782", "delay 100ms 10ms distribution normal corrupt 1%", r".*delay 100ms  10ms corrupt 1%"),
    ("2b82", "delay 100ms 10ms distribution normal duplicate 1%", r".*delay 100ms  10ms duplicate 1%"),
    ("a932", "delay 100ms 10ms distribution pareto loss 1%", r".*delay 100ms  10ms loss 1%"),
    ("e01a", "delay 100ms 10ms distribution paretonormal loss state 1",
     r".*delay 100ms  10ms loss state p13 1% p31 99% p32 0% p23 100% p14 0%"),
    ("ba29", "loss gemodel 1%", r".*loss gemodel p 1%"),
    ("0492", "delay 100ms 10ms reorder 2% gap 100", r".*reorder 2%"),
    ("7862", "rate 20000", r".*rate 20Kbit"),
    ("7235", "slot 10 200 packets 2000 bytes 9000", r".*slot 10ns 200ns packets 2000 bytes 9000"),
    ("5439", "slot distribution pareto 1ms 0.1ms", r".*slot distribution 1ms 100us"),
    ("5029", "delay 100ms 10ms distribution normal loss 2%", r".*loss 2%"),  # `change`: the whole line
    ("3785", "delay 200ms 10ms", r".*delay 200ms  10ms"),  # `replace`: the whole line
]


@pytest.mark.parametrize("case, options, shown", KERNEL_CASES, ids=[c[0] for c in KERNEL_CASES])
def test_the_kernels_own_netem_tests_pass(case, options, shown):
    """Accepted as the kernel's test expects, and shown as `tc qdisc show` must show it."""
    table = table_of(f"tc qdisc add dev $DUMMY handle 1: root netem {options}")
    line = f"qdisc netem 1: root refcnt 2 {show_line(table)}"
    assert re.match(rf"qdisc netem 1: root refcnt [0-9]+ {shown}", line), line


def test_a_bare_delay_is_read_by_the_rule_of_the_iproute2_asked_for():
    assert table_of("delay 100")["delay"]["delay_ms"] == 0.0001  # 6.9 and later: get_time64, ns
    old = to_table(link_of("delay 100 10", version="6.8"))["delay"]  # before: get_time, µs
    assert (old["delay_ms"], old["jitter_ms"]) == (0.1, 0.01)
    assert table_of("slot 10 200")["slot"] == to_table(link_of("slot 10 200", version="6.8"))["slot"]  # ns in both
    assert show_line(to_table(link_of("delay 100 10", version="6.8")), "6.8") == "limit 1000 delay 100us  10us seed 1"
    with pytest.raises(ConfigError, match=r"tc_version: 'six' is not an iproute2 version"):
        link_of("delay 1ms", version="six")


def test_what_the_shell_would_do_to_a_pasted_line_is_done():
    pasted = "tc qdisc add dev eth0 root netem delay '100ms' \"10ms\" loss 1%  # lossy link"
    assert table_of(pasted) == table_of("delay 100ms 10ms loss 1%")
    with pytest.raises(ConfigError, match="cannot be read as a shell would read it"):
        link_of("delay '100ms")


def test_what_tc_accepts_telemu_accepts():
    assert table_of("delay 10ms reorder 0%")["reorder_pct"] == 0.0
    assert table_of("reorder 0%")["reorder_pct"] == 0.0  # tc needs a delay only for a non-zero probability
    overheads = table_of("rate 1mbit 20 100 -5")
    assert (overheads["rate_overhead_bytes"], overheads["rate_cell_bytes"], overheads["rate_cell_overhead_bytes"]) \
        == (20, 100, -5)
    assert table_of("rate 1mbit -4")["rate_overhead_bytes"] == -4
    assert to_table(build(LinkConfig, {"tc": "seed 18446744073709551615"}, KEY))["seed"] == 2**64 - 1
    assert table_of("limit 10k")["queue_limit"] == 10240  # get_size's suffixes, on limit too
    assert table_of("delay 1ms slot 800us 5ms bytes 64k")["slot"]["bytes"] == 65536
    assert table_of("delay 1ms reorder 5% gap 0x10")["reorder_gap"] == 16  # get_u32 in base 0
    assert table_of("delay 1ms reorder 5% gap 010")["reorder_gap"] == 8


def spelled(unit: str, draw) -> str:
    """`unit` in a random mixture of cases, as strcasecmp lets tc read it."""
    return "".join(c.upper() if draw(st.booleans()) else c.lower() for c in unit)


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_any_spelling_of_a_unit_reads_as_its_canonical_one(data):
    time_unit = data.draw(st.sampled_from(["s", "sec", "secs", "ms", "msec", "msecs", "us", "usec", "usecs",
                                           "ns", "nsec", "nsecs"]))
    rate_unit = data.draw(st.sampled_from(["bit", "kbit", "mbit", "gbit", "kibit", "mibit", "bps", "kbps", "mbps",
                                           "kibps", "mibps"]))
    size_unit = data.draw(st.sampled_from(["b", "k", "kb", "m", "mb", "kbit", "mbit"]))
    delay = data.draw(st.sampled_from(["1", "0.5", "250", "3.25", "12"]))
    rate = data.draw(st.sampled_from(["1", "2.5", "20", "100"]))
    size = data.draw(st.sampled_from(["1", "2", "16"]))
    def line(t: str, r: str, z: str) -> str:
        return f"delay {delay}{t} rate {rate}{r} slot 1ms 2ms bytes {size}{z}"

    def outcome(text: str):
        try:
            return table_of(text)
        except ConfigError as e:  # out of telemu's bounds (1 bit/s): refused the same way
            return str(e).replace(text, "")

    draw = data.draw
    assert outcome(line(spelled(time_unit, draw), spelled(rate_unit, draw), spelled(size_unit, draw))) \
        == outcome(line(time_unit, rate_unit, size_unit))


times = st.sampled_from(["100ms", "1.5s", "250", "20us", "0.25ms", "3ms", "7000ns"])
pcts = st.sampled_from(["0%", "0.1%", "1%", "25%", "50", "99.99%", "100%", "0.3%"])
options = st.lists(st.one_of(
    st.tuples(st.just("delay"), times, st.sampled_from(["", " 10ms", " 20ms 25%", " 5ms 0%"]),
              st.sampled_from(["", " distribution normal", " distribution pareto", " distribution paretonormal"])),
    st.tuples(st.just("loss"), st.sampled_from(["", "random ", "state ", "gemodel "]), pcts,
              st.sampled_from(["", " 30%", " 30% 2%", " 30% 2% 40% 0.1%"])),
    st.tuples(st.sampled_from(["duplicate", "corrupt"]), pcts, st.sampled_from(["", " 25%"])),
    st.tuples(st.just("rate"), st.sampled_from(["1mbit", "5kbit", "100kbps", "2gibit", "1000000"]),
              st.sampled_from(["", " 20", " -4 53", " 20 100 5"])),
    st.tuples(st.just("limit"), st.sampled_from(["1", "1000", "50000"])),
    st.tuples(st.just("seed"), st.sampled_from(["0", "7", "123456789"])),
    st.tuples(st.just("slot"), st.sampled_from(["800us", "2ms 5ms", "distribution normal 3ms 1ms"]),
              st.sampled_from(["", " packets 4", " bytes 500", " packets 2 bytes 3000"])),
), max_size=6, unique_by=lambda o: o[0])


def compose(parts) -> str:
    return " ".join(p[0] + " " + "".join(p[1:]) for p in parts)


@settings(max_examples=200, deadline=None)
@given(parts=options)
def test_a_line_its_toml_and_the_line_printed_back_agree(parts):
    line = compose(parts)
    try:
        first = to_table(build(LinkConfig, {"tc": line}, KEY))
    except ConfigError:
        return  # a combination tc refuses too (a distribution without jitter, a rate under 1 kbit/s)
    again = to_table(build(LinkConfig, {"tc": format_line(first)}, KEY))
    assert again == first
    assert format_line(again) == format_line(first)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.text(max_size=80),
                 st.lists(st.sampled_from(["delay", "loss", "state", "gemodel", "rate", "10ms", "5%", "-1",
                                           "1e309", "distribution", "gap", "reorder", "seed", "x", "∞",
                                           "limit", "0", "ecn", "slot", "random", "nan%"]),
                          max_size=12).map(" ".join)))
def test_fuzzed_lines_raise_nothing_but_the_config_error(line):
    try:
        build(LinkConfig, {"tc": line}, KEY)
    except ConfigError:
        pass


def test_a_preset_direction_is_replaced_by_a_tc_line_and_config_show_prints_it():
    config = preset("paper-asp-noload", f'{KEY}.tc="delay 80ms 10ms loss 1%"')
    assert config.netem.master_to_slave.delay == TcDelay(delay_ms=80.0, jitter_ms=10.0)
    assert config.netem.slave_to_master.semantics == "telemu"
    done = subprocess.run([sys.executable, "-m", "telemu.cli", "config", "show", "--set",
                           f'{KEY}.tc="delay 80ms 10ms loss 1%"'], capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    assert 'semantics = "tc"' in done.stdout and 'kind = "tc_random"' in done.stdout


def test_live_control_takes_a_tc_line_and_reads_no_file():
    endpoint = ControlEndpoint(pair())
    reply = ask(endpoint, {"op": "set", "direction": "master_to_slave",
                           "config": {"tc": "delay 50ms 5ms distribution normal loss state 1%"}})
    assert reply["ok"], reply
    link = endpoint.pair.links["master_to_slave"]
    assert link.config.semantics == "tc" and link.config.loss.kind == "tc_state"
    refused = ask(endpoint, {"op": "set", "direction": "master_to_slave",
                             "config": {"tc": "delay 50ms 5ms distribution experimental"}})
    assert not refused["ok"] and "reads no file" in refused["error"]
    bad = ask(endpoint, {"op": "set", "direction": "master_to_slave", "config": {"tc": "delay 5xs"}})
    assert not bad["ok"] and "'5xs'" in bad["error"]


# -- the tables ----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", dist_tables.GENERATED)
def test_generated_tables_are_iproute2s_entry_for_entry(name):
    table = dist_tables.generate(name)
    assert len(table) == 4096 and table.min() >= -32768 and table.max() <= 32767
    assert np.all(np.diff(table) >= 0)  # an inverse CDF
    shipped = SYSTEM / f"{name}.dist"
    if not shipped.is_file():
        pytest.skip("iproute2's tables are not installed here")
    assert np.array_equal(table, dist_tables.parse(shipped.read_text()))


def test_maketable_builds_what_normal_samples_imply_and_the_file_reads_back(tmp_path):
    rng = np.random.default_rng(5)
    table = dist_tables.make_table(100 + 20 * rng.standard_normal(200_000))
    assert len(table) == 4096 and np.all(np.diff(table) >= 0)
    normal = dist_tables.generate("normal")
    inner = slice(205, 3891)  # 5 % to 95 %: the tails of 200 000 samples are noisy
    assert np.max(np.abs(table[inner] - normal[inner])) < 0.03 * NETEM_DIST_SCALE
    text = dist_tables.format_table(table, "experimental")
    assert np.array_equal(dist_tables.parse(text), table)
    trace = tmp_path / "delays.csv"
    np.savetxt(trace, 50 + 5 * rng.standard_normal(10_000))
    done = subprocess.run([sys.executable, "-m", "telemu.cli", "maketable", str(trace)],
                          capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    (tmp_path / "mine.dist").write_text(done.stdout)
    link = link_of(f"delay 50ms 5ms distribution {tmp_path / 'mine.dist'}")
    assert len(link.delay.table) == 4096


def test_a_name_is_looked_up_as_tc_does_and_live_control_reads_no_file(tmp_path):
    mine = dist_tables.generate("pareto")[::-1].copy()  # a "normal.dist" of one's own
    (tmp_path / "normal.dist").write_text(dist_tables.format_table(mine, "normal"))
    assert np.array_equal(TcDelay(50.0, 5.0, 0.0, "normal", str(tmp_path)).table, mine)  # table_dir first
    # Without one: iproute2's file where installed, else generated; the two are the same table.
    assert np.array_equal(link_of("delay 50ms 5ms distribution normal").delay.table, dist_tables.generate("normal"))
    with dist_tables.without_files():
        assert np.array_equal(TcDelay(50.0, 5.0, 0.0, "normal", str(tmp_path)).table,
                              dist_tables.generate("normal"))
        with pytest.raises(ValueError, match="reads no file"):
            dist_tables.load("experimental")


def test_a_table_file_is_read_safely():
    with pytest.raises(ConfigError, match="not an integer") as e:
        link_of("delay 50ms 5ms distribution /etc/passwd")
    assert "root" not in str(e.value)  # never echoed
    with pytest.raises(ConfigError, match=r"no table nothere\.dist"):
        link_of("delay 50ms 5ms distribution nothere")


# -- the kernel's draws ---------------------------------------------------------------------------

def exact_delays(mu_ns: int, sigma_ns: int, table: np.ndarray) -> np.ndarray:
    """Every delay the kernel can draw, one per table entry, each as likely (2^32 % 4096 == 0)."""
    return np.array([max(0, tabledist(mu_ns, sigma_ns, i, table)) for i in range(len(table))])


def draws(line: str, n: int, seed: int = 3) -> np.ndarray:
    process = link_of(line).delay.start()
    rng = np.random.default_rng(seed)
    return np.array([process.sample_ns(rng) for _ in range(n)])


@pytest.mark.parametrize("name", ["normal", "pareto", "paretonormal"])
def test_delays_follow_the_kernel_formula_on_the_systems_table(name):
    path = SYSTEM / f"{name}.dist"
    source = str(path) if path.is_file() else name
    table = dist_tables.parse(path.read_text()) if path.is_file() else dist_tables.generate(name)
    drawn = draws(f"delay 100ms 20ms distribution {source}", 100_000)
    possible = exact_delays(100_000_000, 20_000_000, table)
    # The drawn values are table values, and their distribution is the table's: chi-square over
    # 64 equiprobable groups of entries.
    assert set(np.unique(drawn)) <= set(possible.tolist())
    edges = np.unique(np.quantile(possible, np.linspace(0, 1, 65)[1:-1], method="lower"))
    expected = np.bincount(np.searchsorted(edges, possible, side="right"), minlength=len(edges) + 1)
    observed = np.bincount(np.searchsorted(edges, drawn, side="right"), minlength=len(edges) + 1)
    chi = stats.chisquare(observed, expected / expected.sum() * len(drawn))
    assert chi.pvalue > 1e-4, chi
    # And Kolmogorov-Smirnov against the exact discrete CDF, at every value it can take: the
    # continuous critical value is conservative for a discrete law (alpha = 0.1 %).
    support = np.unique(possible)
    exact = np.searchsorted(np.sort(possible), support, side="right") / len(possible)
    empirical = np.searchsorted(np.sort(drawn), support, side="right") / len(drawn)
    assert np.max(np.abs(empirical - exact)) < 1.95 / np.sqrt(len(drawn))
    assert abs(drawn.mean() - possible.mean()) < 5 * possible.std() / np.sqrt(len(drawn))


def test_the_kernel_rounding_by_hand():
    table = np.array([-8192, -1, 0, 1, 4096, 32767])
    # mu + sigma * t / 8192 with the kernel's split and its round-half-away on the remainder
    assert [tabledist(1000, 8192, i, table) for i in range(6)] == [-7192, 999, 1000, 1001, 5096, 33767]
    assert tabledist(0, 3, 5, table) == (3 * 32767 + 4096) // 8192  # 12: one remainder term
    assert tabledist(0, 3, 1, table) == 0  # -3/8192 rounds to 0, toward zero after the bias
    assert tabledist(500, 0, 7, table) == 500
    assert [tabledist(10, 4, r, None) for r in (0, 1, 7, 8)] == [6, 7, 13, 6]  # uniform: rnd % 2 sigma


def test_correlation_is_tcs_recurrence_and_does_what_tc_documents():
    rng = np.random.default_rng(9)
    source = CRandom(75.0, rng)
    u = np.array([source.next(rng) for _ in range(100_000)], dtype=float) / 2**32
    c = (round(0.75 * (2**32 - 1)) + 1) / 2**32
    lag1 = np.corrcoef(u[:-1], u[1:])[0, 1]
    assert abs(lag1 - c) < 0.01  # an AR(1) of the uniform draws, coefficient rho
    assert abs(u.std() - np.sqrt((1 - c) / (1 + c)) / np.sqrt(12)) < 0.002  # and narrowed by it
    # Through `rnd % (2 sigma)` or `rnd % table size` the draws' correlation all but vanishes from
    # the delays: docs/netem.md gives these numbers.
    for line in ("delay 100ms 10ms 75%", "delay 100ms 10ms 75% distribution normal"):
        d = draws(line, 50_000).astype(float)
        assert abs(np.corrcoef(d[:-1], d[1:])[0, 1]) < 0.03, line


# -- the loss chains -----------------------------------------------------------------------------

def losses(loss, n: int = 200_000, seed: int = 11) -> np.ndarray:
    process = loss.start()
    rng = np.random.default_rng(seed)
    return np.array([process.lost(rng) for _ in range(n)])


def bursts(lost: np.ndarray) -> np.ndarray:
    edges = np.diff(np.concatenate([[0], lost.astype(int), [0]]))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def stationary(T: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eig(T.T)
    pi = np.real(v[:, np.argmin(np.abs(w - 1))])
    return pi / pi.sum()


def check_rate_and_bursts(lost, p_loss, mean_burst):
    n = len(lost)
    assert abs(lost.mean() - p_loss) < 5 * np.sqrt(p_loss * (1 - p_loss) / n) * 3  # bursts inflate the variance
    b = bursts(lost)
    assert abs(b.mean() - mean_burst) < 5 * b.std() / np.sqrt(len(b)) + 1e-9


@pytest.mark.parametrize("line", ["loss state 1% 30% 5% 40% 0.5%", "loss state 2%", "loss state 5% 10% 20% 50% 1%"])
def test_the_4_state_chain_meets_its_closed_forms(line):
    model = link_of(line).loss
    assert isinstance(model, TcStateLoss)
    T = model.transitions()
    pi = stationary(T)
    lossy = [2, 3]  # states 3 and 4
    p_loss = pi[lossy].sum()
    ends = sum(pi[s] * T[s, [0, 1]].sum() for s in lossy)  # a loss followed by a packet through
    check_rate_and_bursts(losses(model), p_loss, p_loss / ends)


@pytest.mark.slow
@pytest.mark.parametrize("line", ["loss gemodel 1% 10% 70% 0.1%", "loss gemodel 5%", "loss gemodel 2% 30% 100% 1%"])
def test_gilbert_elliott_meets_its_closed_forms_as_the_kernel_runs_it(line):
    model = link_of(line).loss
    assert isinstance(model, TcGemodelLoss)
    p, r = model.p_pct / 100, model.r_pct / 100
    loss_in = np.array([model.one_minus_k_pct, model.one_minus_h_pct]) / 100  # good, bad
    T = np.array([[1 - p, p], [r, 1 - r]])
    pi = stationary(T)
    # The kernel decides a packet by the state it finds (before the move); the next packet's
    # state is the moved one.
    p_loss = float(pi @ loss_in)
    ends = sum(pi[s] * loss_in[s] * (T[s] @ (1 - loss_in)) for s in range(2))
    check_rate_and_bursts(losses(model), p_loss, p_loss / ends)


# -- the packet path -----------------------------------------------------------------------------

def through(line: str, arrivals_ns, size: int = 100) -> Link:
    link = Link("master_to_slave", link_of(line), 1)
    for t in arrivals_ns:
        link.submit(bytes(size), t)
    return link


def test_a_duplicate_and_a_loss_leave_one_copy_as_in_the_kernel():
    link = through("delay 1ms loss 100% duplicate 100%", range(0, 10_000_000, 1_000_000))
    assert [f.outcome for f in link.fates] == []  # nothing decided as lost
    released = link.release_due(10**12)
    assert len(released) == 10 and link.stats.duplicated == 0  # the copy took the loss


def test_reorder_with_a_gap_sends_every_fifth_packet_at_once():
    link = through("delay 10ms reorder 100% gap 5", range(0, 20_000_000, 1_000_000))
    link.release_due(10**12)
    immediate = [f.index for f in sorted(link.fates, key=lambda f: f.index) if f.scheduled_ns == f.arrival_ns]
    assert immediate == [4, 9, 14, 19]
    assert link.min_delay_ns() == 0  # so the real-time shell wakes for each arrival


def test_rate_spaces_packets_by_their_transmission_time_with_headers_and_overhead():
    link = through("rate 1mbit 8", [0] * 5)
    link.release_due(10**12)
    times = sorted(f.scheduled_ns for f in link.fates)
    per_packet = (100 + 42 + 8) * 8 * 1000  # ns at 1 Mbit/s
    assert np.diff(times).tolist() == [per_packet] * 4 and times[0] == per_packet
    cells = through("rate 1mbit 0 53 5", [0])
    cells.release_due(10**12)
    assert cells.fates[0].scheduled_ns == 3 * (53 + 5) * 8 * 1000  # 142 bytes in 3 cells of 53 + 5


def test_limit_drops_what_finds_the_queue_full():
    link = through("delay 1s limit 5", [0] * 8)
    assert [f.outcome for f in link.fates] == [Outcome.DROPPED] * 3
    assert link.stats.dropped == 3 and len(link.release_due(10**12)) == 5


def drain(link: Link, until_ns: int = 10**10) -> list[int]:
    """Release everything as the shells do, waking at each next release; the release times."""
    times = []
    while link.next_release_ns() is not None and link.next_release_ns() < until_ns:
        now = link.next_release_ns()
        times += [now] * len(link.release_due(now))
    return times


def test_slots_let_packets_out_in_bursts_of_their_allowance():
    link = through("slot 20ms packets 3", range(0, 30_000_000, 1_000_000))
    times = drain(link)
    assert len(times) == 30 and sorted(set(times)) == [20_000_000 * k for k in range(1, 11)]
    assert all(times.count(t) == 3 for t in set(times))
    by_bytes = through("slot 10ms bytes 300", [0] * 6)  # 100 + 42 bytes each: the third empties the slot
    times = drain(by_bytes)
    assert [times.count(t) for t in sorted(set(times))] == [3, 3]
    spread = drain(through("slot 2ms 6ms packets 1", range(0, 400_000_000, 1_000_000)))
    gaps = np.diff(spread)
    assert gaps.min() >= 2_000_000 and gaps.max() <= 6_000_000 and abs(gaps.mean() - 4e6) < 2e5


# -- end to end ------------------------------------------------------------------------------------

@pytest.mark.realtime
def test_a_real_time_run_given_only_tc_lines_runs_and_replays_exactly(tmp_path):
    run = tmp_path / "run"
    lines = {"master_to_slave": "delay 150ms 50ms 25% distribution paretonormal loss 0.3% 25% duplicate 1%",
             "slave_to_master": "delay 200ms 20ms distribution normal loss gemodel 1% 30% 70% 0.1% reorder 5% gap 3"}
    sets = [a for d, line in lines.items() for a in ("--set", f'netem.{d}.tc="{line}"')]
    done = subprocess.run([sys.executable, "-m", "telemu.cli", "run", "paper-asp-noload", "--headless",
                           "--set", "run.late_tick_limit=1.0",
                           "--duration", "5", "--out", str(run), "--set", "regulator.control_delay_ms=400",
                           *sets], capture_output=True, text=True, timeout=90)
    assert done.returncode == 0, done.stderr + done.stdout
    stats = json.loads((run / "netem_stats.json").read_text())["links"]
    assert stats["slave_to_master"]["lost"] > 0 and stats["master_to_slave"]["delivered"] > 4000
    replayed = telemu_here("sim", "--replay", str(run), "--out", str(tmp_path / "replay"))
    assert replayed.returncode == 0, replayed.stderr
    assert "max |theta_act - recorded| = 0.000e+00 rad" in replayed.stdout
