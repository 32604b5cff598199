"""netem's live control protocol (docs/netem.md): read stats, change impairments while running.

One JSON object per UDP datagram, one JSON reply:

    {"op": "stats"}
        -> {"ok": true, "links": {direction: {"seed": …, "config": {…}, "stats": {…}}}}
    {"op": "set", "direction": "master_to_slave", "config": {"loss": {"kind": "bernoulli", "p": 0.5}}}
        -> {"ok": true, "config": {…the direction's whole new config…}}
        or {"ok": false, "error": "config error: netem.master_to_slave.loss.p: must be in [0, 1]"}

A `set` is merged over the direction's current config, validated as a whole
like a config file, and only then applied, atomically, to the packets that
arrive from then on. A bad request changes nothing.

Every request is untrusted (docs/security.md):
- `handle` never raises: whatever the bytes, the answer is a reply or none;
- at most RATE_PER_S requests a second are served (BURST at once); the rest
  are dropped unanswered, so a flood cannot starve packet release;
- without a key, a reply is at most AMPLIFICATION times the request (as
  QUIC's anti-amplification limit, RFC 9000 §8): `telemu ctl` pads its
  requests. With a key, requests and replies are sealed with the control
  key, and a request must carry a wall-clock time within FRESH_S and a
  nonce not seen before, so a recorded request cannot be replayed;
- a running netem reads no file: a trace delay can only be set at start-up.

This module is sans-I/O: bytes, links and times in, bytes out.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import replace
from typing import Any

from telemu.common import auth
from telemu.common.config_files import merge
from telemu.common.schema import ConfigError, build, to_table
from telemu.netem.config import LinkConfig
from telemu.netem.dist_tables import without_files
from telemu.netem.pair import NetemPair

MAX_REQUEST_BYTES = 1400
RATE_PER_S = 20.0
BURST = 40.0
AMPLIFICATION = 3
FRESH_S = 30.0
NONCES_KEPT = 4096
_TOO_BIG = b'{"ok":false,"error":"pad"}'
"""The short reply to an unkeyed request too small for its real reply."""


class ControlEndpoint:
    def __init__(self, pair: NetemPair, key: bytes | None = None):
        self.pair = pair
        self.key = key
        self._tokens = BURST
        self._last_ns: int | None = None
        self._nonces: OrderedDict[str, int] = OrderedDict()
        self.counts = {"served": 0, "refused": 0, "rate_limited": 0, "unauthenticated": 0}

    def handle(self, request: bytes, now_ns: int, wall_ns: int) -> bytes | None:
        """The reply to one request (None: send nothing). `now_ns` paces requests;
        `wall_ns` is the wall clock, against which a keyed request's time is checked."""
        try:
            if not self._admit(now_ns):
                self.counts["rate_limited"] += 1
                return None
            body = auth.unseal(self.key, request)
            if body is None or len(request) > MAX_REQUEST_BYTES:
                self.counts["unauthenticated" if body is None else "refused"] += 1
                return None
            try:
                reply = self._handle(body, wall_ns)
                self.counts["served"] += 1
            except (ConfigError, ValueError, TypeError, KeyError, RecursionError) as e:
                self.counts["refused"] += 1
                reply = {"ok": False, "error": str(e) if isinstance(e, ConfigError) else f"bad request: {e}"}
            return self._reply(reply, len(request))
        except Exception as e:  # never let a request end netem; say what happened instead
            self.counts["refused"] += 1
            return self._reply({"ok": False, "error": f"internal error: {type(e).__name__}"}, len(request))

    def _admit(self, now_ns: int) -> bool:
        """A token bucket: RATE_PER_S requests a second, BURST at once."""
        if self._last_ns is not None:
            self._tokens = min(BURST, self._tokens + (now_ns - self._last_ns) / 1e9 * RATE_PER_S)
        self._last_ns = now_ns
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True

    def _reply(self, reply: dict[str, Any], request_bytes: int) -> bytes | None:
        data = json.dumps(reply, default=float, allow_nan=False).encode()
        if self.key is not None:
            return auth.seal(self.key, data)
        if len(data) <= AMPLIFICATION * request_bytes:
            return data
        return _TOO_BIG if len(_TOO_BIG) <= AMPLIFICATION * request_bytes else None

    def _handle(self, body: bytes, wall_ns: int) -> dict[str, Any]:
        message = json.loads(body)
        if not isinstance(message, dict):
            raise ValueError("expected a JSON object")
        if self.key is not None:
            self._check_fresh(message, wall_ns)
        op = message.get("op")
        if op == "stats":
            return {"ok": True, "links": self.describe()}
        if op == "set":
            return self._set(message)
        raise ValueError(f'"op" must be "stats" or "set", got {str(op)[:40]!r}')

    def _check_fresh(self, message: dict[str, Any], wall_ns: int) -> None:
        sent, nonce = message.get("t_ns"), message.get("nonce")
        if not isinstance(sent, int) or abs(wall_ns - sent) > FRESH_S * 1e9:
            raise ValueError(f"t_ns must be the sender's wall clock, within {FRESH_S:g} s of netem's")
        if not isinstance(nonce, str) or not 8 <= len(nonce) <= 64 or nonce in self._nonces:
            raise ValueError("nonce must be a new string of 8 to 64 characters")
        self._nonces[nonce] = sent
        while len(self._nonces) > NONCES_KEPT:
            self._nonces.popitem(last=False)

    def _set(self, message: dict[str, Any]) -> dict[str, Any]:
        links = self.pair.links
        direction = message.get("direction")
        if direction not in links:
            raise ValueError(f"direction must be one of {sorted(links)}, got {str(direction)[:40]!r}")
        change = message.get("config")
        if not isinstance(change, dict):
            raise ValueError('"config" must be an object')
        if "seed" in change:
            raise ValueError("the seed cannot change while running")
        link = links[direction]
        current = to_table(link.config)
        key = f"netem.{direction}"
        if "tc" in change:  # a tc line replaces the whole direction
            merged = self._from_tc_line(change, key)
        else:
            merged = merge(current, change)
        with without_files():
            return self._apply(link, current, merged, key)

    def _apply(self, link, current: dict[str, Any], merged: dict[str, Any], key: str) -> dict[str, Any]:
        delay = merged.get("delay")
        if delay == current.get("delay"):
            # The delay model is unchanged: keep the object (a trace keeps what it read).
            rest = build(LinkConfig, {k: v for k, v in merged.items() if k != "delay"}, key)
            new = replace(rest, delay=link.config.delay)
        elif isinstance(delay, dict) and delay.get("kind") == "trace":
            raise ValueError("a running netem reads no file: set a trace delay at start-up")
        else:
            new = build(LinkConfig, merged, key)
        link.reconfigure(new)
        return {"ok": True, "config": to_table(new)}

    @staticmethod
    def _from_tc_line(change: dict[str, Any], key: str) -> dict[str, Any]:
        from telemu.netem.tc import DEFAULT_TC_VERSION, parse_line

        if not set(change) <= {"tc", "tc_version"}:
            raise ValueError("tc stands for the whole direction; send it alone (or with tc_version)")
        if not isinstance(change["tc"], str) or not isinstance(change.get("tc_version", ""), str):
            raise ValueError("tc must be a tc netem line, and tc_version an iproute2 version (strings)")
        parsed = parse_line(change["tc"], f"{key}.tc", change.get("tc_version", DEFAULT_TC_VERSION))
        if "seed" in parsed:
            raise ValueError("the seed cannot change while running")
        return parsed  # its tables are generated, never read: `_set` builds it without_files()

    def describe(self) -> dict[str, Any]:
        stats = self.pair.stats()
        return {d: {"seed": link.seed, "config": to_table(link.config), "stats": stats[d]}
                for d, link in self.pair.links.items()}
