"""The launcher's telemetry decoder (telemu/telemetry.py), and the dashboard fed the worst of it."""

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from telemu.common import auth
from telemu.dashboard import Board, plain_line
from telemu.launcher import dashboard_text
from telemu.telemetry import FIELDS, decode


def packed(message, key=None):
    return auth.seal(key, msgpack.packb(message, use_bin_type=True))


def test_what_the_processes_send_is_accepted():
    message = {"p": "slave", "k": 10, "t": 0.01, "state": "RUNNING", "theta_act": 0.5, "underruns": 0}
    assert decode(packed(message)) == message


@pytest.mark.parametrize("preset", ["paper-asp-noload", "contact-asp-wall"])
def test_every_field_the_cores_report_is_one_the_launcher_accepts(preset):
    """A field missing from FIELDS would have the whole message refused, and the dashboard blank."""
    from telemu.config import load_config
    from telemu.master.core import MasterCore
    from telemu.slave.core import SlaveCore

    config = load_config(preset)
    for core in (MasterCore(config.master_setup, 1), SlaveCore(config.slave_setup, 2)):
        for k in range(3):
            core.tick(k, k * 1_000_000)
        message = {"p": core.name, **core.telemetry()}
        assert decode(packed(message)) == message, sorted(set(message) - set(FIELDS))


@pytest.mark.parametrize("message", [
    {"p": "slave", "k": 1, "underruns": 1.5},
    {"p": "slave", "theta_act": math.nan},
    {"p": "slave", "theta_act": math.inf},
    {"p": "slave", "state": "HACKED"},
    {"p": "master", "r": "1"},
    {"p": "master", "k": True},
    {"p": "master", "whatever": 1},
    {"p": "intruder"},
    {"p": "netem", "links": {"sideways": {}}},
    {"p": "netem", "links": {"master_to_slave": {"lost": math.nan}}},
    [1, 2, 3],
])
def test_a_message_with_anything_wrong_is_refused_whole(message):
    assert decode(packed(message)) is None


def test_with_a_key_only_sealed_messages_count():
    key = auth.derive(b"secret", "local", 5)
    message = {"p": "master", "k": 1}
    assert decode(packed(message), key) is None
    assert decode(packed(message, auth.derive(b"secret", "local", 6)), key) is None
    assert decode(packed(message, key), key) == message


values = (st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=10)
          | st.binary(max_size=10))


@pytest.mark.slow
@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=5000) | st.dictionaries(
    st.sampled_from(["p", *FIELDS]) | st.text(max_size=4),
    values | st.lists(values, max_size=3) | st.dictionaries(st.text(max_size=4), values, max_size=3),
    max_size=8).map(lambda m: msgpack.packb(m, use_bin_type=True)))
def test_fuzzed_telemetry_never_raises_and_never_breaks_the_dashboard(data):
    message = decode(data)
    board = Board("t", "asp", 10.0)
    if message is not None:
        board.update(message)
    dashboard_text(board)
    plain_line(board)


def test_the_dashboard_renders_absurd_values_as_text():
    board = Board("t", "asp", 10.0)
    for name in ("master", "slave"):
        board.processes[name] = {"p": name, "k": 1, "r": math.nan, "theta_hat": math.inf,
                                 "theta_model": 1e308, "theta_act": -1e308, "underruns": 1.5,
                                 "state": "RUNNING", "late_p99_us": math.nan}
        board.history["theta_act"].extend([(0.0, math.nan), (0.1, 1.0), (0.2, math.inf), (0.3, 2.0)])
    frame = dashboard_text(board, now=0.0)
    assert "RUNNING" in frame and "nan" not in frame.lower()
    plain_line(board)
