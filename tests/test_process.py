"""What the process shells share and take from outside: addresses, sockets, keys."""

import argparse
import os

import pytest

from telemu.common.auth import KEY_ENV, read_key
from telemu.common.process import StartupError, parse_address, parse_bind, udp_socket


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


def _pair():
    import socket

    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b = udp_socket(("127.0.0.1", 0), "--bind")
    return a, b


def test_a_reader_hears_only_its_peer_and_an_empty_socket_is_no_error():
    import socket

    from telemu.common.process import DatagramReader

    peer, sock = _pair()
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    counts = {"foreign": 0, "recv_errors": 0}
    reader = DatagramReader(sock, peer.getsockname(), counts)
    assert list(reader.read()) == []
    to = sock.getsockname()
    peer.sendto(b"one", to)
    stranger.sendto(b"forged", to)
    peer.sendto(b"two", to)
    import time

    time.sleep(0.05)
    assert list(reader.read()) == [b"one", b"two"] and counts == {"foreign": 1, "recv_errors": 0}
    assert list(reader.read()) == []


@pytest.mark.skipif(os.uname().sysname != "Linux", reason="SO_TIMESTAMPNS is Linux's")
def test_a_stamped_reader_knows_when_a_datagram_came_however_late_it_reads():
    import time

    from telemu.common.process import DatagramReader

    peer, sock = _pair()
    reader = DatagramReader(sock, peer.getsockname(), {"foreign": 0, "recv_errors": 0}, stamped=True)
    assert reader.stamped
    # Linux turns stamping on for the whole stack asynchronously (net_enable_timestamp defers
    # it): a datagram in the first moments is stamped when it is read, as if it came then.
    time.sleep(0.1)
    sent = time.monotonic_ns()
    peer.sendto(b"x", sock.getsockname())
    time.sleep(0.2)  # read 200 ms after it came
    [(data, arrival)] = list(reader.read_stamped(time.monotonic_ns))
    assert data == b"x"
    assert 0 <= arrival - sent < 20_000_000, (arrival - sent) / 1e6  # not the read time, 200 ms on
