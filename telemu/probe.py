"""`telemu probe`: measure a real link, then emulate it (docs/netem.md, "Measure a link, then emulate it").

`telemu probe --listen HOST:PORT --peer HOST:PORT` on one host answers every probe from its peer;
`telemu probe HOST:PORT --duration S --out DIR` on the other sends probes of a control datagram's
size at the run's tick for S seconds, and the listener answers each with a reply of a feedback
datagram's size: both ways, at the run's rate. The measurement (telemu/probe_analysis.py) goes
into DIR as traces netem replays, `.dist` tables, a report and a histogram, and a config that
emulates the link. `--from-ping FILE` and `--from-irtt FILE` make the same from records a user
already has.

A probe or reply is parsed field by field and anything else is counted and dropped; the listener
answers its one --peer only, so it cannot be turned on a third party. With --key-file (the same on
both hosts) every probe and reply ends in an HMAC tag under the probe key and one without a valid
tag is refused; its size stays the run's.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import socket
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np

from telemu.common import auth, codec
from telemu.common import recording as rec
from telemu.common.process import DatagramReader, StartupError, parse_address, resolve, udp_socket
from telemu.manifest import PROBE_FILES
from telemu.probe_analysis import WINDOW_BITS, Measurement, Reply, analyse, from_irtt, from_ping

MAGIC = b"TMP1"
PROBE, REPLY = 1, 2
PROBE_HEAD = struct.Struct("<4sB3xQq")
"""magic, kind, the probe's number, its send time (ns, the prober's clock)."""
REPLY_HEAD = struct.Struct("<4sB3xQqQqQ")
"""magic, kind, the reply's number, its send time (the listener's clock), the probe it answers, when
that arrived (the listener's clock), which of the 64 probes up to it arrived."""
FORWARD_BYTES = codec.HEADER_BYTES + 8 * codec.SAMPLE_WIDTH[codec.Kind.CONTROL] * codec.MAX_SAMPLES + codec.CRC_BYTES
REVERSE_BYTES = codec.HEADER_BYTES + 8 * codec.SAMPLE_WIDTH[codec.Kind.FEEDBACK] * codec.MAX_SAMPLES + codec.CRC_BYTES
"""A full control datagram's size, and a full feedback datagram's (docs/protocol.md)."""
MAX_PROBES = 10_000_000
MAX_HOLD_NS = 10_000_000_000
"""A reply that says it was sent before its probe arrived, or held longer than this, is refused."""
IDLE_S = 5.0
"""The listener ends this long after the last probe it heard."""
FILES = PROBE_FILES


def seal(buf: bytearray, key: bytes | None) -> bytes:
    """A probe or reply of its full size: with a key its last TAG_BYTES are the tag of the rest."""
    if key is None:
        return bytes(buf)
    return auth.seal(key, bytes(buf[:-auth.TAG_BYTES]))


def _opened(data: bytes, size: int, key: bytes | None) -> bytes | None:
    if len(data) != size or not data.startswith(MAGIC):
        return None
    return auth.unseal(key, data) if key is not None else data


def read_probe(data: bytes, key: bytes | None = None) -> tuple[int, int] | None:
    """(number, send time) of a probe; None for anything else."""
    body = _opened(data, FORWARD_BYTES, key)
    if body is None:
        return None
    _, kind, seq, sent = PROBE_HEAD.unpack_from(body)
    return (seq, sent) if kind == PROBE and 0 <= seq < MAX_PROBES else None


def read_reply(data: bytes, key: bytes | None = None) -> tuple[int, int, int, int, int] | None:
    """(reply number, its send time, the probe it answers, that probe's arrival, window) or None."""
    body = _opened(data, REVERSE_BYTES, key)
    if body is None:
        return None
    _, kind, seq, sent, echo, arrived, window = REPLY_HEAD.unpack_from(body)
    if kind != REPLY or not (seq < 2 * MAX_PROBES and echo < MAX_PROBES and 0 <= sent - arrived <= MAX_HOLD_NS):
        return None
    return seq, sent, echo, arrived, window


def listen(sock: socket.socket, peer: tuple[str, int], bound_s: float, say: Any,
           key: bytes | None = None) -> dict[str, int]:
    """Answer every probe from `peer` until IDLE_S after the last one, or bound_s with none; counts."""
    counts = {"foreign": 0, "recv_errors": 0, "send_errors": 0, "refused": 0, "answered": 0}
    reader = DatagramReader(sock, peer, counts, stamped=True)
    poller = select.poll()
    poller.register(sock, select.POLLIN)
    seen: set[int] = set()
    newest, replies = -1, 0
    give_up = time.monotonic() + bound_s
    buf = bytearray(REVERSE_BYTES)
    say(f"listening on {sock.getsockname()[0]}:{sock.getsockname()[1]} for probes from {peer[0]}:{peer[1]}")
    while time.monotonic() < give_up:
        if not poller.poll(100):
            continue
        for data, arrived in reader.read_stamped(time.time_ns):
            probe = read_probe(data, key)
            if probe is None:
                counts["refused"] += 1
                continue
            seq = probe[0]
            seen.add(seq)
            newest = max(newest, seq)
            if len(seen) > 4 * WINDOW_BITS:  # only the window behind the newest is ever asked for
                seen.difference_update([s for s in seen if s <= newest - WINDOW_BITS])
            window = sum(1 << i for i in range(min(WINDOW_BITS, seq + 1)) if seq - i in seen)
            REPLY_HEAD.pack_into(buf, 0, MAGIC, REPLY, replies, time.time_ns(), seq, arrived, window)
            try:
                sock.sendto(seal(buf, key), peer)
            except OSError:
                counts["send_errors"] += 1
            replies += 1
            counts["answered"] = replies
            give_up = time.monotonic() + IDLE_S
    return counts


def probe(sock: socket.socket, listener: tuple[str, int], duration_s: float, tick_s: float,
          linger_s: float, key: bytes | None = None) -> tuple[np.ndarray, list[Reply], dict[str, int]]:
    """Send a probe every tick_s for duration_s, and read the replies until linger_s after the last."""
    counts = {"foreign": 0, "recv_errors": 0, "send_errors": 0, "refused": 0}
    reader = DatagramReader(sock, listener, counts, stamped=True)
    poller = select.poll()
    poller.register(sock, select.POLLIN)
    n = max(1, round(duration_s / tick_s))
    t1 = np.zeros(n, np.int64)
    replies: list[Reply] = []
    buf = bytearray(FORWARD_BYTES)
    period = round(tick_s * 1e9)
    start = time.monotonic_ns() + period

    def read_replies() -> None:
        for data, arrived in reader.read_stamped(time.time_ns):
            reply = read_reply(data, key)
            if reply is None:
                counts["refused"] += 1
                continue
            seq, sent, echo, at, window = reply
            replies.append(Reply(seq, echo, at, sent, arrived, window))

    for k in range(n):
        deadline = start + k * period
        while (wait := deadline - time.monotonic_ns()) > 0:
            if poller.poll(max(0, math.ceil(wait / 1e6) - 1)):
                read_replies()
            elif wait < 1_000_000:
                time.sleep(wait / 1e9)
        t1[k] = time.time_ns()
        PROBE_HEAD.pack_into(buf, 0, MAGIC, PROBE, k, t1[k])
        try:
            sock.sendto(seal(buf, key), listener)
        except OSError:
            counts["send_errors"] += 1
        read_replies()
    end = time.monotonic_ns() + round(linger_s * 1e9)
    while (wait := end - time.monotonic_ns()) > 0:
        if poller.poll(max(1, math.ceil(wait / 1e6))):
            read_replies()
    return t1, replies, counts


def write(out: Path, m: Measurement, base: str) -> None:
    """The measurement's files in `out` (FILES), each direction's trace in send order."""
    for name, d in (("forward", m.forward), ("reverse", m.reverse)):
        lines = ["delay_ms\r\n"] + [f"{v!r}\r\n" for v in d.delays_ms.tolist()]
        rec.write_atomic(out / f"{name}.csv", "".join(lines).encode())
        if len(d.delays_ms) >= 2:
            from telemu.netem.dist_tables import format_table, make_table

            rec.write_atomic(out / f"{name}.dist", format_table(make_table(d.delays_ms), "experimental").encode())
    report = m.table()
    rec.write_json(out / "probe.json", report)
    rec.write_atomic(out / "emulate.toml", emulate_toml(out, m, base).encode())
    rec.write_figure(histogram(m), out / "histogram.png")


def emulate_toml(out: Path, m: Measurement, base: str) -> str:
    """A config that runs `base` over the measured link: each direction's trace and loss rate."""
    lines = [f"# The link telemu probe measured ({m.source}); run it with  telemu run {out.resolve() / 'emulate.toml'}",
             "# Each direction replays its measured delays in order (cycling) and loses packets at its rate;",
             "# netem's Bernoulli loss does not keep the bursts probe.json counts.",
             f"base = {json.dumps(base)}", ""]
    for section, name, d in (("master_to_slave", "forward", m.forward), ("slave_to_master", "reverse", m.reverse)):
        measured = d.sent - d.unknown
        p = d.lost / measured if measured > 0 else 0.0
        lines += [f"[netem.{section}]",
                  f"delay = {{ kind = \"trace\", path = {json.dumps(str((out / f'{name}.csv').resolve()))} }}",
                  f"loss = {{ kind = \"bernoulli\", p = {p!r} }}", 'reorder = "allow"', ""]
    return "\n".join(lines)


def histogram(m: Measurement) -> Any:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 3.5))
    ax = fig.add_subplot(1, 1, 1)
    for name, d in (("forward", m.forward), ("reverse", m.reverse)):
        if len(d.delays_ms):
            ax.hist(d.delays_ms, bins=80, histtype="step", label=f"{name} ({len(d.delays_ms)} packets)")
    o = m.offset
    ax.set_xlabel("one-way delay, ms" + (f" (clock offset {o.offset_ms:+.3f} +- {o.uncertainty_ms:.3f} ms taken out)"
                                          if o is not None else ""))
    ax.set_ylabel("packets")
    ax.set_title(f"telemu probe: {m.source}", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def summary_lines(m: Measurement) -> list[str]:
    out = []
    if m.caveat:
        out.append(f"note: {m.caveat}")
    if m.offset is not None:
        o = m.offset
        out.append(f"clock offset, listener minus prober: {o.offset_ms:+.3f} +- {o.uncertainty_ms:.3f} ms "
                   f"(within +-{o.bound_ms:.1f} ms if the paths' floors differ); taken out of the delays")
    for name, d in (("forward", m.forward), ("reverse", m.reverse)):
        t = d.table()
        delay = t["delay_ms"]
        low, high = d.loss_interval()
        shown = (f"delay ms min {delay['min']:.3f} p50 {delay['p50']:.3f} p99 {delay['p99']:.3f} max {delay['max']:.3f}"
                 if delay else "no delays")
        rate = t["loss_rate"]
        out.append(f"{name}: {t['delivered']} of {t['sent']} delivered; {shown}; loss "
                   + (f"{100 * rate:.2f} % (99.9 %: {100 * low:.2f}-{100 * high:.2f})" if rate is not None else "-")
                   + f"; reordered {t['reordered']}, duplicates {t['duplicates']}")
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("listener", nargs="?", type=parse_address, metavar="HOST:PORT",
                   help="the listener to probe (telemu probe --listen on the other host)")
    p.add_argument("--listen", type=parse_address, metavar="HOST:PORT", help="answer probes here instead")
    p.add_argument("--peer", type=parse_address, metavar="HOST:PORT",
                   help="with --listen: the one address probes are taken from and replies sent to")
    p.add_argument("--bind", type=parse_address, default=("0.0.0.0", 0), metavar="HOST:PORT",
                   help="the prober's own address (default: any)")
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="how long to probe (default 10 s)")
    p.add_argument("--linger", type=float, default=3.0, metavar="S",
                   help="how long to wait for the last replies (default 3 s: longer than the link's round trip)")
    p.add_argument("--config", default=None, metavar="CONFIG",
                   help="the run whose tick sets the rate, and the base of emulate.toml (default: the default preset)")
    p.add_argument("--from-ping", type=Path, metavar="FILE", help="make the files from a ping output instead")
    p.add_argument("--from-irtt", type=Path, metavar="FILE", help="make the files from irtt's JSON instead")
    p.add_argument("--out", type=Path, metavar="DIR", help="where the files go (a new or empty directory)")
    p.add_argument("--force", action="store_true", help="replace the files of an earlier probe in --out")
    p.add_argument("--key-file", type=Path, default=None, metavar="PATH",
                   help=f"authenticate every probe and reply with this shared secret (or set ${auth.KEY_ENV})")


def main(args: argparse.Namespace) -> int:
    """`telemu probe`: listen, probe, or read a record; the exit status."""
    from telemu.common.config_files import DEFAULT_PRESET
    from telemu.common.process import say
    from telemu.common.tables import read_regular_file
    from telemu.config import load_config

    config = load_config(args.config)
    try:
        key = auth.derive(auth.read_key(args.key_file), "probe")
    except ValueError as e:
        raise StartupError("--key-file", str(e)) from None
    if args.listen is not None:
        if args.peer is None:
            raise StartupError("--peer", "a listener answers one peer only: give the prober's HOST:PORT")
        counts = listen(udp_socket(args.listen, "--listen"), resolve(args.peer, "--peer"),
                        max(args.duration, 1.0) + 600.0, lambda line: say("telemu probe", line), key)
        say("telemu probe", f"answered {counts['answered']} probes; refused {counts['refused']}, "
                            f"foreign {counts['foreign']}")
        return 0
    sources = [x for x in (args.listener, args.from_ping, args.from_irtt) if x is not None]
    if len(sources) != 1:
        raise StartupError("HOST:PORT", "give one of a listener's HOST:PORT, --from-ping FILE or --from-irtt FILE")
    if args.out is None:
        raise StartupError("--out", "give the directory the measurement goes into")
    if not (math.isfinite(args.duration) and 0 < args.duration <= 3600):
        raise StartupError("--duration", "must be in (0, 3600] s")
    if not (math.isfinite(args.linger) and 0 <= args.linger <= 60):
        raise StartupError("--linger", "must be in [0, 60] s")
    try:
        if args.from_ping is not None:
            m = from_ping(read_regular_file(args.from_ping).decode(errors="replace"))
        elif args.from_irtt is not None:
            m = from_irtt(json.loads(read_regular_file(args.from_irtt)))
        else:
            m = None
    except (OSError, ValueError) as e:
        flag = "--from-ping" if args.from_ping is not None else "--from-irtt"
        raise StartupError(flag, f"{getattr(e, 'strerror', None) or e}") from None
    from telemu import rundir

    rundir.prepare(args.out, args.force)
    if m is None:
        sock = udp_socket(args.bind, "--bind")
        t1, replies, counts = probe(sock, resolve(args.listener, "HOST:PORT"), args.duration, config.T, args.linger,
                                    key)
        if not replies:
            say("telemu probe", f"no reply from {args.listener[0]}:{args.listener[1]} (is telemu probe --listen "
                                "running there, with this host as its --peer?)")
            return 1
        m = analyse(t1, replies, config.T)
    write(args.out, m, args.config or DEFAULT_PRESET)
    from telemu import manifest

    manifest.close_run(args.out)
    for line in summary_lines(m):
        print(line)
    print(f"files: {args.out} ({', '.join(f for f in FILES if (args.out / f).exists())})")
    return 0
