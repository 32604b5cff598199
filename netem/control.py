"""netem's live control protocol (SPEC §8): read stats, change impairments while running.

One JSON object per UDP datagram, one JSON reply:

    {"op": "stats"}
        -> {"ok": true, "links": {direction: {"seed": …, "config": {…}, "stats": {…}}}}
    {"op": "set", "direction": "master_to_slave", "config": {"loss": {"kind": "bernoulli", "p": 0.5}}}
        -> {"ok": true, "config": {…the direction's whole new config…}}
        or {"ok": false, "error": "config error: netem.master_to_slave.loss.p: must be in [0, 1]"}

A `set` is merged over the direction's current config, validated as a whole
like a config file, and only then applied, atomically, to the packets that
arrive from then on. A bad request changes nothing. This module is
sans-I/O: bytes and links in, bytes out.
"""

from __future__ import annotations

import json
from typing import Any

from common.config import merge
from common.schema import ConfigError, build, to_table
from netem.core import Link, LinkConfig

MAX_REQUEST_BYTES = 8192


def handle(request: bytes, links: dict[str, Link]) -> bytes:
    """The reply to one request; never raises."""
    try:
        reply = _handle(request, links)
    except ConfigError as e:
        reply = {"ok": False, "error": str(e)}
    except (ValueError, TypeError, KeyError) as e:
        reply = {"ok": False, "error": f"bad request: {e}"}
    return json.dumps(reply, default=float).encode()


def _handle(request: bytes, links: dict[str, Link]) -> dict[str, Any]:
    if len(request) > MAX_REQUEST_BYTES:
        raise ValueError(f"over {MAX_REQUEST_BYTES} bytes")
    message = json.loads(request)
    if not isinstance(message, dict):
        raise ValueError("expected a JSON object")
    op = message.get("op")
    if op == "stats":
        return {"ok": True, "links": {d: describe(link) for d, link in links.items()}}
    if op == "set":
        direction = message.get("direction")
        if direction not in links:
            raise ValueError(f"direction must be one of {sorted(links)}, got {direction!r}")
        change = message.get("config")
        if not isinstance(change, dict):
            raise ValueError('"config" must be an object')
        if "seed" in change:
            raise ValueError("the seed cannot change while running")
        link = links[direction]
        new = build(LinkConfig, merge(to_table(link.config), change), f"netem.{direction}")
        link.reconfigure(new)
        return {"ok": True, "config": to_table(new)}
    raise ValueError(f'"op" must be "stats" or "set", got {op!r}')


def describe(link: Link) -> dict[str, Any]:
    return {"seed": link.seed, "config": to_table(link.config),
            "stats": link.stats.as_dict()}
