"""Golden run directories: the digest of every file a preset's run writes, on each engine.

    python scripts/goldens.py record FILE [--duration S] [--presets a,b]   write the digests
    python scripts/goldens.py check FILE [--without-columns a,b]            rerun and compare

`record` runs every preset (`telemu sim PRESET --engine E`) on each engine that
can run it, for its own duration or --duration, and writes the SHA-256 of each
file of its run directory; meta.json is compared without the fields that name
the machine or the command line (argv, versions, platform). `check` reruns
what FILE recorded and lists every file that differs (a run an engine refused
then and runs now is held to the other engine's recorded run). A change that must not
change results (a speed-up, a refactoring) is checked against the digests
recorded before it (docs/performance.md). A change that adds columns and
nothing else is checked with `--without-columns`: each CSV is digested as
it would read without them, so every other byte must still be the same.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ENGINES = ("cores", "compiled")
VOLATILE_META = ("argv", "numpy", "platform", "python", "telemu", "telemu_version")
"""meta.json's fields that say where and how a run was made, not what it computed."""
VOLATILE_FILES = ("manifest.json",)
"""A run's files that say how it was written, not what it computed: the manifest hashes meta.json,
whose argv holds the run's own path."""


def without_columns(data: bytes, names: set[str]) -> bytes:
    """A CSV's bytes with the named columns taken out (telemu's CSVs quote nothing), line ends kept."""
    lines = data.splitlines(keepends=True)
    if not lines or not names:
        return data
    header = lines[0].rstrip(b"\r\n").split(b",")
    drop = {i for i, column in enumerate(header) if column.decode() in names}
    if not drop:
        return data
    out = []
    for line in lines:
        body = line.rstrip(b"\r\n")
        fields = body.split(b",")
        out.append(b",".join(f for i, f in enumerate(fields) if i not in drop) + line[len(body):])
    return b"".join(out)


def digest(path: Path, without: set[str] = frozenset()) -> str:
    if path.name == "meta.json":
        meta = json.loads(path.read_text())
        for key in VOLATILE_META:
            meta.pop(key, None)
        data = json.dumps(meta, sort_keys=True).encode()
    elif path.suffix == ".csv":
        data = without_columns(path.read_bytes(), without)
    else:
        data = path.read_bytes()
    return hashlib.sha256(data).hexdigest()


def run_digests(preset: str, engine: str, duration: float | None,
                without: set[str] = frozenset()) -> dict[str, str] | str:
    """{file: digest} of the preset's run on `engine`, or why that engine cannot run it."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        args = [sys.executable, "-m", "telemu.cli", "sim", preset, "--engine", engine, "--out", str(out)]
        if duration is not None:
            args += ["--duration", str(duration)]
        done = subprocess.run(args, capture_output=True, text=True)
        if done.returncode != 0:
            return f"exit {done.returncode}: {done.stderr.strip().splitlines()[-1:]}"
        return {p.name: digest(p, without) for p in sorted(out.iterdir())
                if p.is_file() and p.name not in VOLATILE_FILES}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("action", choices=("record", "check"))
    p.add_argument("file", type=Path)
    p.add_argument("--duration", type=float, default=None, help="every run this long (default: each preset's)")
    p.add_argument("--presets", default=None, help="comma-separated (default: every preset)")
    p.add_argument("--without-columns", default="", metavar="A,B",
                   help="check: digest each CSV without these columns (a change that only adds them)")
    args = p.parse_args()
    without = set(filter(None, args.without_columns.split(",")))
    if args.action == "record":
        from telemu.common.config_files import preset_names

        presets = args.presets.split(",") if args.presets else preset_names()
        goldens = {"duration_s": args.duration, "runs": {}}
        for preset in presets:
            for engine in ENGINES:
                result = run_digests(preset, engine, args.duration)
                goldens["runs"][f"{preset}/{engine}"] = result
                print(f"{preset:28s} {engine:9s} {'ok' if isinstance(result, dict) else result}", flush=True)
        args.file.write_text(json.dumps(goldens, indent=1, sort_keys=True) + "\n")
        return 0
    goldens = json.loads(args.file.read_text())
    differ = 0
    for name, want in goldens["runs"].items():
        preset, engine = name.split("/")
        got = run_digests(preset, engine, goldens["duration_s"], without)
        if got == want:
            print(f"{name:40s} identical", flush=True)
            continue
        others = [e for e in ENGINES if e != engine and isinstance(goldens["runs"].get(f"{preset}/{e}"), dict)]
        if isinstance(want, str) and others and got == goldens["runs"][f"{preset}/{others[0]}"]:
            print(f"{name:40s} runs now, identical to the recorded {others[0]} run", flush=True)
            continue
        differ += 1
        if isinstance(want, str) or isinstance(got, str):
            print(f"{name:40s} was {want!r}, now {got!r}", flush=True)
            continue
        changed = sorted(f for f in set(want) | set(got) if want.get(f) != got.get(f))
        print(f"{name:40s} DIFFERS: {', '.join(changed)}", flush=True)
    print(f"{differ} of {len(goldens['runs'])} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
