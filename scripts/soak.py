"""Memory over a long real-time run: the resident set of master, slave and netem, sampled.

    python scripts/soak.py [--duration 600] [--every 10] [--junk] [--unkeyed] [--json FILE]

It runs `telemu run --headless` (keyed, so master and slave run their Python
loops; with --unkeyed all three run their compiled loops, docs/realtime.md)
for --duration seconds and reads each
child's VmRSS every --every seconds. Growth is measured from the first sample
after a minute of warm-up (allocator pools, the first flushes) to the last.
With --junk, a stranger sends random datagrams to every port throughout.
The target (docs/security.md, docs/performance.md): under 10 MiB per process.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.harness import rss_kib

WARM_UP_S = 60.0
TARGET_MIB = 10.0


def junk_forever(ports: list[int], stop: threading.Event) -> int:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    while not stop.is_set():
        for port in ports:
            sock.sendto(os.urandom(100), ("127.0.0.1", port))
            sent += 1
        time.sleep(0.001)
    return sent


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=600.0, metavar="S")
    p.add_argument("--every", type=float, default=10.0, metavar="S")
    p.add_argument("--junk", action="store_true", help="send random datagrams to every port meanwhile")
    p.add_argument("--unkeyed", action="store_true", help="no key: master and slave run compiled")
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        key = Path(tmp) / "key"
        key.write_bytes(os.urandom(32))
        run = Path(tmp) / "run"
        keyed = [] if args.unkeyed else ["--key-file", str(key)]
        proc = subprocess.Popen([sys.executable, "-m", "telemu.cli", "run", "--headless", "--duration",
                                 str(args.duration), *keyed, "--set", "run.late_tick_limit=1", "--out", str(run)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while not (run / "processes.json").is_file():
            time.sleep(0.1)
        info = json.loads((run / "processes.json").read_text())
        pids = {n: info[n] for n in ("master", "slave", "netem")}
        stop = threading.Event()
        if args.junk:
            ports = [info["ports"][n] for n in ("master", "slave", "netem_master", "netem_slave",
                                                  "netem_control", "operator")] + [info["telemetry_port"]]
            threading.Thread(target=junk_forever, args=(ports, stop), daemon=True).start()
        samples: list[tuple[float, dict[str, int]]] = []
        start = time.monotonic()
        while proc.poll() is None:
            samples.append((time.monotonic() - start, {n: rss_kib(pid) for n, pid in pids.items()}))
            time.sleep(args.every)
        stop.set()
        summary = json.loads((run / "summary.json").read_text())
        loops = {n: json.loads((run / f"{n}_stats.json").read_text())["loop"]["compiled"] for n in pids}
    warm = [s for s in samples if s[0] >= WARM_UP_S and all(s[1].values())]
    if len(warm) < 2:
        print("soak: too short to measure growth after the warm-up", file=sys.stderr)
        return 1
    first, last = warm[0], warm[-1]
    print(f"RSS over {last[0] - first[0]:.0f} s of a {args.duration:g} s {'unkeyed' if args.unkeyed else 'keyed'} run"
          f"{' under a junk flood' if args.junk else ''} (after {WARM_UP_S:g} s of warm-up):")
    print(f"{'process':10s} {'first MiB':>10s} {'last MiB':>10s} {'growth MiB':>11s} {'target':>8s}")
    growth = {}
    for n in pids:
        a, b = first[1][n] / 1024, last[1][n] / 1024
        growth[n] = b - a
        print(f"{n:10s} {a:10.1f} {b:10.1f} {b - a:+11.2f} {'< ' + str(TARGET_MIB):>8s}")
    print(f"ticks: {summary['ticks_executed']}, exit codes: {summary['exit_codes']}, compiled loops: {loops}")
    if args.json:
        args.json.write_text(json.dumps({"duration_s": args.duration, "junk": args.junk,
                                         "samples": samples, "growth_mib": growth}, indent=2))
    return 0 if all(g < TARGET_MIB for g in growth.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
