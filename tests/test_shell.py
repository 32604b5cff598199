"""Pieces of the process shells that take input from outside."""

import argparse

import msgpack
import pytest

from common.shell import INVALID, parse_address, parse_operator_command


@pytest.mark.parametrize("data, expected", [
    (msgpack.packb({"r": 0.5}), 0.5),
    (msgpack.packb({"r": -2}), -2.0),
    (msgpack.packb({"r": None}), None),
    (msgpack.packb({"r": "hold"}), "hold"),
])
def test_operator_commands(data, expected):
    assert parse_operator_command(data) == expected


@pytest.mark.parametrize("data", [
    b"", b"\xff\xfe", msgpack.packb([1, 2]), msgpack.packb({"x": 1}), msgpack.packb({"r": True}),
    msgpack.packb({"r": float("nan")}), msgpack.packb({"r": 1e9}), msgpack.packb({"r": "up"}),
])
def test_bad_operator_commands_are_refused_without_raising(data):
    assert parse_operator_command(data) is INVALID


def test_addresses():
    assert parse_address("127.0.0.1:9000") == ("127.0.0.1", 9000)
    for bad in ("9000", "host:", ":1", "h:99999", "h:x"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_address(bad)


def test_keys_come_from_a_file_or_the_environment(tmp_path, monkeypatch):
    from common.shell import KEY_ENV, read_key

    monkeypatch.delenv(KEY_ENV, raising=False)
    assert read_key(None) is None
    monkeypatch.setenv(KEY_ENV, "from env")
    assert read_key(None) == b"from env"
    path = tmp_path / "key"
    path.write_bytes(b"from file\n")
    assert read_key(path) == b"from file"
    path.write_bytes(b"\n")
    with pytest.raises(ValueError):
        read_key(path)
