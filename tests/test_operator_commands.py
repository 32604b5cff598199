"""Operator commands (master/operator.py): what the keyboard may send, and everything it may not."""

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from telemu.common import auth
from telemu.master.operator import HOLD, INVALID, OperatorCommands, encode


@pytest.mark.parametrize("r, expected", [(0.5, 0.5), (-2, -2.0), (None, None), ("hold", HOLD)])
def test_operator_commands(r, expected):
    assert OperatorCommands().decode(encode(1, r)) == expected


@pytest.mark.parametrize("data", [
    b"", b"\xff\xfe", msgpack.packb([1, 2]), msgpack.packb({"x": 1}), msgpack.packb({"n": 1, "r": True}),
    msgpack.packb({"n": 1, "r": float("nan")}), msgpack.packb({"n": 1, "r": 1e9}),
    msgpack.packb({"n": 1, "r": "up"}), msgpack.packb({"r": 0.5}), msgpack.packb({"n": "1", "r": 0.5}),
    b"\x91" * 300,
])
def test_bad_operator_commands_are_refused_without_raising(data):
    commands = OperatorCommands()
    assert commands.decode(data) is INVALID and commands.rejected == 1


def test_a_command_seen_once_is_not_taken_again():
    commands = OperatorCommands()
    first = encode(5, 0.5)
    assert commands.decode(first) == 0.5
    assert commands.decode(first) is INVALID  # replayed
    assert commands.decode(encode(3, 1.0)) is INVALID  # older
    assert commands.decode(encode(6, 1.0)) == 1.0


def test_with_a_key_only_sealed_commands_count():
    key = auth.derive(b"secret", "local", 123)
    commands = OperatorCommands(key)
    assert commands.decode(encode(1, 0.5)) is INVALID
    assert commands.decode(encode(2, 0.5, auth.derive(b"secret", "local", 999))) is INVALID
    assert commands.decode(encode(3, 0.5, key)) == 0.5


@settings(max_examples=500)
@given(st.binary(max_size=400) | st.builds(lambda n, r: msgpack.packb({"n": n, "r": r}),
                                            st.integers(-2**63, 2**64 - 1) | st.floats() | st.none(),
                                            st.floats() | st.integers(-2**63, 2**64 - 1) | st.text(max_size=8)
                                            | st.none()))
def test_fuzzed_commands_never_raise_and_never_give_an_absurd_r(data):
    command = OperatorCommands().decode(data)
    assert command is INVALID or command is None or command == HOLD or abs(command) <= 100.0
