"""Where a real-time process's CPU goes: thread time around the calls that matter (docs/performance.md).

Runs a headless `telemu run` with a sitecustomize (on PYTHONPATH, so every
process gets it) that wraps a few methods in `time.thread_time_ns` and, at
exit, writes each process's totals: the compiled loop's calls, the core's
receive and tick (run.loop = "python"), the records, the
lateness, the telemetry, netem's pair. Then prints them beside each
process's CPU from its stats file. The wrapping costs about a microsecond a
call, so the figures are a little high; compare them within one run.

    python scripts/thread_time.py [--duration 30] [--preset paper-asp-noload] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

WRAPPED = {
    "telemu.common.compiled_side": [("CompiledSide", "_call", "compiled loop")],
    "telemu.common.compiled_records": [("CompiledEndpoint", "arrival_records", "arrival records"),
                                ("CompiledEndpoint", "row_records", "row records")],
    "telemu.common.endpoint": [("EndpointCore", "receive", "core receive")],
    "telemu.master.core": [("MasterCore", "tick", "core tick")],
    "telemu.slave.core": [("SlaveCore", "tick", "core tick")],
    "telemu.common.recording": [("CsvLog", "write", "rows write"), ("CsvLog", "write_many", "rows write_many")],
    "telemu.common.ticker": [("Lateness", "add", "lateness"), ("Lateness", "add_many", "lateness")],
    "telemu.common.process": [("Telemetry", "send", "telemetry send")],
    "telemu.netem.compiled_loop": [("CompiledNetem", "run", "compiled loop"),
                                   ("CompiledNetem", "fates_in_order", "fates")],
    "telemu.netem.pair": [("NetemPair", "submit", "pair submit"), ("NetemPair", "release_due", "pair release_due")],
}

SITECUSTOMIZE = '''
import atexit, importlib.abc, importlib.machinery, json, os, sys, time
WRAPPED = %r
OUT = %r
totals = {}
def wrap(cls, name, label):
    inner = getattr(cls, name)
    def timed(*args, **kwargs):
        start = time.thread_time_ns()
        try:
            return inner(*args, **kwargs)
        finally:
            entry = totals.setdefault(label, [0, 0])
            entry[0] += time.thread_time_ns() - start
            entry[1] += 1
    setattr(cls, name, timed)
class Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name not in WRAPPED:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None:
            return None
        execute = spec.loader.exec_module
        def exec_module(module):
            execute(module)
            for cls, method, label in WRAPPED[name]:
                wrap(getattr(module, cls), method, label)
        spec.loader.exec_module = exec_module
        return spec
sys.meta_path.insert(0, Finder())
def report():
    name = os.path.basename(os.path.dirname(sys.argv[0])) if sys.argv and sys.argv[0] else "?"
    with open(os.path.join(OUT, f"{name}.{os.getpid()}.json"), "w") as f:
        json.dump(totals, f)
atexit.register(report)
'''


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--preset", default="paper-asp-noload")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        site, out, run = Path(tmp) / "site", Path(tmp) / "out", Path(tmp) / "run"
        site.mkdir()
        out.mkdir()
        (site / "sitecustomize.py").write_text(SITECUSTOMIZE % (WRAPPED, str(out)))
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
        sets = [x for s in ["run.late_tick_limit=1.0", *args.set] for x in ("--set", s)]
        done = subprocess.run([sys.executable, "-m", "telemu.cli", "run", args.preset, "--headless",
                               "--duration", str(args.duration), "--out", str(run), *sets],
                              env=env, capture_output=True, text=True)
        if done.returncode != 0:
            print(done.stdout + done.stderr, file=sys.stderr)
            return 1
        for report in sorted(out.glob("*.json")):
            process = report.name.split(".")[0]
            if process not in ("master", "slave", "netem"):
                continue
            stats = json.loads((run / f"{process}_stats.json").read_text())
            print(f"{process}: CPU {stats['cpu_s']:.2f} s in {stats['wall_s']:.1f} s "
                  f"({100 * stats['cpu_s'] / stats['wall_s']:.1f} % of a core); loop {stats['loop']}")
            for label, (ns, calls) in sorted(json.loads(report.read_text()).items(), key=lambda x: -x[1][0]):
                print(f"  {label:20s} {ns / 1e9:7.3f} s {calls:9d} calls {ns / max(calls, 1) / 1e3:8.2f} µs a call")
    return 0


if __name__ == "__main__":
    sys.exit(main())
