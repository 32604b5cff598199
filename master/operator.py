"""The operator at the keyboard of `telemu run` (docs/realtime.md): commands in, r out. Sans-I/O.

A command is msgpack {"n": counter, "r": rad | "hold" | None}, sealed with
the run's local key when keyed (common/auth.py). "hold" takes r over where
it is, a number sets it, None hands it back to the preset's reference. The
counter must grow from one command to the next, so a recorded command
replayed later is refused. Anything else is counted and refused; nothing
here raises.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack

from telemu.common import auth

MAX_OPERATOR_RAD = 100.0
"""Operator references beyond this many rad are refused."""
MAX_COMMAND_BYTES = 256
HOLD = "hold"
INVALID = object()
"""What `OperatorCommands.decode` returns for anything that is not a fresh, valid command."""


class OperatorCommands:
    def __init__(self, key: bytes | None = None):
        self.key = key
        self._last_n = -1
        self.accepted = 0
        self.rejected = 0

    def decode(self, data: bytes) -> Any:
        """The command in `data`: a float (rad), HOLD, None (hand back), or INVALID."""
        command = self._decode(data)
        if command is INVALID:
            self.rejected += 1
        else:
            self.accepted += 1
        return command

    def _decode(self, data: bytes) -> Any:
        if len(data) > MAX_COMMAND_BYTES:
            return INVALID
        body = auth.unseal(self.key, data)
        if body is None:
            return INVALID
        try:
            message = msgpack.unpackb(body, raw=False, strict_map_key=True)
        except Exception:  # junk from a local process is refused, never crashes the tick loop
            return INVALID
        if not isinstance(message, dict) or set(message) != {"n", "r"}:
            return INVALID
        n, r = message["n"], message["r"]
        if not isinstance(n, int) or isinstance(n, bool) or n <= self._last_n:
            return INVALID
        if r is None or r == HOLD:
            command = r
        elif isinstance(r, (int, float)) and not isinstance(r, bool) and math.isfinite(r) \
                and abs(r) <= MAX_OPERATOR_RAD:
            command = float(r)
        else:
            return INVALID
        self._last_n = n
        return command


def encode(n: int, r: float | str | None, key: bytes | None = None) -> bytes:
    """The datagram of command number n (the keyboard's side)."""
    return auth.seal(key, msgpack.packb({"n": n, "r": r}, use_bin_type=True))
