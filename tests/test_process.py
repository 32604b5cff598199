"""What the process shells share and take from outside: addresses, sockets, keys."""

import argparse
import os

import pytest

from common.auth import KEY_ENV, read_key
from common.process import StartupError, parse_address, parse_bind, udp_socket


def test_addresses():
    assert parse_address("127.0.0.1:9000") == ("127.0.0.1", 9000)
    for bad in ("9000", "host:", ":1", "h:99999", "h:x"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_address(bad)
    assert parse_bind("fd:7") == 7 and parse_bind("h:1") == ("h", 1)
    with pytest.raises(argparse.ArgumentTypeError):
        parse_bind("fd:x")


def test_a_port_in_use_is_one_line_naming_the_flag():
    first = udp_socket(("127.0.0.1", 0), "--bind")
    taken = first.getsockname()
    with pytest.raises(StartupError) as info:
        udp_socket(taken, "--bind")
    assert str(info.value) == f"--bind: cannot use 127.0.0.1:{taken[1]}: the address is already in use"
    first.close()


def test_an_inherited_socket_is_used_as_it_is():
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    fd = os.dup(s.fileno())
    inherited = udp_socket(fd, "--bind")
    assert inherited.getsockname() == s.getsockname()
    inherited.close()
    s.close()


def test_keys_come_from_a_file_or_the_environment(tmp_path, monkeypatch):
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
    os.mkfifo(tmp_path / "fifo")
    with pytest.raises(ValueError, match="regular file"):
        read_key(tmp_path / "fifo")
