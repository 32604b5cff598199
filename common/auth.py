"""Keyed authentication (docs/security.md): the shared key, the keys derived from it, tags,
and the anti-replay window.

One shared secret (a file, or $TELEMU_KEY) is never used directly. Each use
gets its own key, HMAC-SHA256(secret, label):

- `data`: the master-slave datagrams, bound to the run (its run id, which
  `telemu run` draws at random, or else its epoch), so that a datagram
  recorded in another run never authenticates in this one;
- `local`: the launcher's operator commands, the processes' telemetry and
  the start's ready and go (common/readiness.py), also bound to the run;
- `control`: netem's live control requests and replies (`telemu ctl`
  does not know the epoch; its requests carry a time and a nonce instead).

A sealed message is `body || tag`, the tag being the first 16 bytes of
HMAC-SHA256(derived key, body).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
from pathlib import Path

KEY_ENV = "TELEMU_KEY"
TAG_BYTES = 16
MAX_KEY_BYTES = 4096


def read_key(path: Path | None) -> bytes | None:
    """The shared secret: the file's bytes (one trailing newline dropped), else $TELEMU_KEY,
    else None (no authentication). An empty key, or a file that is not a small regular
    file, is a ValueError."""
    if path is not None:
        try:
            info = os.stat(path)
        except OSError as e:
            raise ValueError(f"cannot read {path}: {e.strerror}") from None
        if not stat.S_ISREG(info.st_mode) or info.st_size > MAX_KEY_BYTES:
            raise ValueError(f"{path} is not a regular file of at most {MAX_KEY_BYTES} bytes")
        with open(path, "rb") as f:
            key = f.read(MAX_KEY_BYTES + 1)
        key = key[:-1] if key.endswith(b"\n") else key
    elif os.environ.get(KEY_ENV):
        key = os.environ[KEY_ENV].encode()
    else:
        return None
    if not key:
        raise ValueError(f"the key in {path or '$' + KEY_ENV} is empty")
    return key


def derive(secret: bytes | None, purpose: str, epoch_ns: int | None = None,
           run_id: str | None = None) -> bytes | None:
    """The key for one purpose (and one run, given its run id or else its epoch); None without
    a secret."""
    if secret is None:
        return None
    label = f"telemu/{purpose}"
    if run_id is not None:
        label += f"/run={run_id}"
    elif epoch_ns is not None:
        label += f"/epoch={epoch_ns}"
    return hmac.new(secret, label.encode(), hashlib.sha256).digest()


def tag(key: bytes, body: bytes) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()[:TAG_BYTES]


def seal(key: bytes | None, body: bytes) -> bytes:
    """`body`, with its tag appended when there is a key."""
    return body if key is None else body + tag(key, body)


def unseal(key: bytes | None, data: bytes) -> bytes | None:
    """The body of a sealed message, or None if its tag is missing or wrong."""
    if key is None:
        return data
    if len(data) < TAG_BYTES:
        return None
    body = data[:-TAG_BYTES]
    return body if hmac.compare_digest(data[-TAG_BYTES:], tag(key, body)) else None


class ReplayWindow:
    """The sliding window of RFC 4303 §3.4.3 and RFC 6347 §4.1.2.6 over sequence ids.

    `check(seq)` says whether seq is new: above every id seen, or inside the
    window and not seen yet. Ids below the window are too old to tell, and are
    refused. Only authenticated datagrams may be checked: the window moves on
    every new highest id.
    """

    NEW, DUPLICATE, TOO_OLD = "new", "duplicate", "too_old"

    __slots__ = ("_full", "_seen", "highest", "size")

    def __init__(self, size: int):
        self.size = size
        self.highest = -1
        self._seen = 0
        """Bit i set: highest - i has been seen."""
        self._full = (1 << size) - 1

    def check(self, seq: int) -> str:
        if seq > self.highest:
            shift = seq - self.highest
            self._seen = ((self._seen << shift) | 1) & self._full if shift < self.size else 1
            self.highest = seq
            return self.NEW
        offset = self.highest - seq
        if offset >= self.size:
            return self.TOO_OLD
        bit = 1 << offset
        if self._seen & bit:
            return self.DUPLICATE
        self._seen |= bit
        return self.NEW
