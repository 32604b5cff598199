"""The launcher's side of telemetry: what the three processes report, checked field by field.

Telemetry is untrusted input like any datagram (docs/security.md). The
launcher hears only the three sockets it handed its children, and when
keyed only sealed messages. `decode` never raises: a message that is not
msgpack, not a map, too large, or holds a field of the wrong type, a
non-finite number or an unknown state is refused whole, and counted by the
caller.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import msgpack

from telemu.common import auth
from telemu.common.directions import DIRECTIONS

MAX_BYTES = 4096
PROCESSES = ("master", "slave", "netem")
STATES = frozenset({"RUNNING", "DEGRADED", "SAFE_HOLD"})
EVENTS = frozenset({"preparing", "ready", "armed", "done"})
"""The start's events (common/readiness.py), and a process's last word."""
MAX_INT = 2**63


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and -MAX_INT < v < MAX_INT


def _float(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _line(v: Any) -> bool:
    """One line of text for the operator (what a process is preparing, which loop it runs)."""
    return isinstance(v, str) and len(v) <= 240 and v.isprintable()


LINK_KEYS = frozenset({"seed", "received", "delivered", "lost", "duplicated", "corrupted", "dropped",
                       "reordered", "queued", "last_delay_ms", "min_delay_ms", "max_delay_ms",
                       "sum_delay_ms", "mean_delay_ms"})


def _links(v: Any) -> bool:
    return (isinstance(v, dict) and set(v) <= set(DIRECTIONS)
            and all(isinstance(s, dict) and set(s) <= LINK_KEYS and all(_float(x) for x in s.values())
                    for s in v.values()))


FIELDS: dict[str, Callable[[Any], bool]] = {
    "k": _int, "t": _float, "late_p99_us": _float, "overruns": _int, "pid": _int, "ticks": _int,
    "state": lambda v: v in STATES, "event": lambda v: v in EVENTS,
    "L_ticks": _int, "occupancy": _int, "underruns": _int, "late": _int, "rescued": _int,
    "received": _int, "duplicates": _int, "rejected": _int, "sent": _int, "invalid_ticks": _int,
    "delay_ms": _float, "floor_second": _int, "floor_ms": _float,
    "r": _float, "y_fb": _float, "theta_hat": _float, "u": _float,
    "theta_ideal": _float, "operator": lambda v: v is None or _float(v),
    "u_slv": _float, "theta_model": _float, "theta_act": _float, "u_aux": _float, "load": _float,
    "contact_Nm": _float,
    "mtc_rms": _float, "release_p99_us": _float, "early": _int, "foreign": _int, "control": _int,
    "links": _links, "what": _line, "loop": _line, "note": _line,
}
"""Every field a process may send, and what its value must be."""


def decode(data: bytes, key: bytes | None = None) -> dict[str, Any] | None:
    """The message in `data`, every field checked; None if anything about it is wrong."""
    try:
        if len(data) > MAX_BYTES:
            return None
        body = auth.unseal(key, data)
        if body is None:
            return None
        message = msgpack.unpackb(body, raw=False, strict_map_key=True)
        if not isinstance(message, dict) or message.get("p") not in PROCESSES:
            return None
        for name, value in message.items():
            if name != "p" and not (name in FIELDS and FIELDS[name](value)):
                return None
        return message
    except Exception:  # whatever msgpack makes of junk: refused, never raised
        return None
