"""`telemu ctl`: read a running netem's stats, or change its impairments (netem/control.py).

Without a key, requests are padded so that netem's anti-amplification limit
lets the whole reply through. With a key (--key-file or $TELEMU_KEY, the
run's own), requests carry the wall-clock time and a fresh nonce and are
sealed with the control key; replies are checked the same way.
"""

from __future__ import annotations

import argparse
import json
import secrets
import socket
import sys
import time
from pathlib import Path

from telemu.common import auth
from telemu.common.config_files import apply_overrides
from telemu.common.process import StartupError, parse_address

PAD_TO_BYTES = 1200
"""Unkeyed requests are padded to this size: netem answers at most 3x a request's size."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("address", type=parse_address, metavar="HOST:PORT",
                   help="netem's --control address (telemu run shows it on the dashboard)")
    p.add_argument("op", choices=("stats", "set"), help="read the stats, or change a direction")
    p.add_argument("direction", nargs="?", choices=("master_to_slave", "slave_to_master"),
                   help="for set: the direction to change")
    p.add_argument("changes", nargs="*", metavar="KEY=VALUE",
                   help="for set: e.g. loss.p=0.3  'delay={kind=\"constant\", delay_ms=200}'")
    p.add_argument("--key-file", type=Path, metavar="PATH",
                   help="the run's shared secret (or set $TELEMU_KEY), when it is keyed")
    p.add_argument("--timeout", type=float, default=2.0, metavar="S",
                   help="seconds to wait for netem's reply (default: 2)")


def request_bytes(request: dict, key: bytes | None) -> bytes:
    if key is not None:
        request = {**request, "t_ns": time.time_ns(), "nonce": secrets.token_hex(16)}
        return auth.seal(key, json.dumps(request).encode())
    data = json.dumps(request).encode()
    pad = PAD_TO_BYTES - len(data) - len(', "pad": ""')
    if pad > 0:
        data = json.dumps({**request, "pad": "." * pad}).encode()
    return data


def ask(address: tuple[str, int], request: dict, key: bytes | None, timeout_s: float) -> dict | str:
    """Send one request to a netem's control endpoint: its reply, or why there is none (one line)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(timeout_s)
        try:
            sock.sendto(request_bytes(request, key), address)
            data = sock.recv(65536)
        except TimeoutError:
            return f"no reply from {address[0]}:{address[1]} in {timeout_s} s"
        except OSError as e:
            return f"{address[0]}:{address[1]}: {e.strerror}"
    body = auth.unseal(key, data)
    try:
        reply = json.loads(body) if body is not None else None
    except ValueError:
        reply = None
    return reply if isinstance(reply, dict) else "the reply was not netem's (wrong key?)"


def ctl(args: argparse.Namespace) -> int:
    if args.op == "stats":
        request: dict = {"op": "stats"}
    else:
        if not args.direction or not args.changes:
            raise StartupError("set", "needs a direction and KEY=VALUE changes")
        request = {"op": "set", "direction": args.direction,
                   "config": apply_overrides({}, args.changes)}
    try:
        key = auth.derive(auth.read_key(args.key_file), "control")
    except ValueError as e:
        raise StartupError("--key-file", str(e)) from None
    reply = ask(args.address, request, key, args.timeout)
    if isinstance(reply, str):
        print(f"telemu ctl: {reply}", file=sys.stderr)
        return 1
    print(json.dumps(reply, indent=2, sort_keys=True))
    return 0 if reply.get("ok") else 1
