"""A run directory's manifest (docs/recording.md, docs/security.md): which files telemu wrote there.

`open_run` writes manifest.json "open", naming every file the run may write; `close_run` rewrites
it "closed", with the size and SHA-256 of each file the run did write; `add` names files written
later (`telemu plot`'s figures). `--force` removes the files a manifest names and nothing else, and
only files of the names telemu writes (`RUN_FILES`), so a manifest edited or forged cannot make
telemu delete anything else. `changes` compares a closed run's files with their manifest
(`telemu report --verify`).
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path
from typing import Any

from telemu import __version__
from telemu.common import recording as rec

PROBE_FILES = ("forward.csv", "reverse.csv", "forward.dist", "reverse.dist", "probe.json", "histogram.png",
               "emulate.toml")
"""What `telemu probe --out DIR` writes (telemu/probe.py)."""

MANIFEST_JSON = "manifest.json"
FORMAT = 1
"""manifest.json's format; a manifest of another format is not read as one."""
WRITTEN_BY = f"telemu {__version__}"
MAX_BYTES = 1 << 16
"""A manifest is a few hundred bytes; a larger one is not telemu's."""

_STEMS = (rec.MASTER, rec.SLAVE, rec.NETEM, *rec.ARRIVALS.values(), f"{rec.NETEM}.part")
RUN_FILES = frozenset(
    {f"{stem}{suffix}" for stem in _STEMS for suffix in rec.FILE_FORMATS.values()}
    | {rec.CONFIG_TOML, rec.META_JSON, rec.SUMMARY_JSON, "processes.json", "dashboard.txt", "clock_offset.csv"}
    | {f"{name}{end}" for name in (rec.MASTER, rec.SLAVE, rec.NETEM) for end in (".log", "_stats.json")}
    | {"tracking.png", "errors.png", "network.png", "lateness.png", "contact.png"}
    | set(PROBE_FILES))
"""Every name telemu writes into a run directory (netem.part.* only until the run closes)."""
_LEFTOVER = re.compile(r"\.(?P<name>[\w.]+)\.\d+\.tmp|\.telemu-probe-\d+")
"""A temporary file of ours that a killed process can leave: `.NAME.PID.tmp` (common/recording.py's
write_atomic) or check_writable's probe."""


class Manifest:
    """What manifest.json says: whether the run closed, and its files (name: None while open, else
    {"bytes": size, "sha256": hex})."""

    def __init__(self, closed: bool, files: dict[str, dict[str, Any] | None], written_by: str = WRITTEN_BY):
        self.closed = closed
        self.files = files
        self.written_by = written_by

    def table(self) -> dict[str, Any]:
        return {"telemu_manifest": FORMAT, "state": "closed" if self.closed else "open",
                "written_by": self.written_by, "files": self.files}


def read(run_dir: Path) -> Manifest | None:
    """`run_dir`'s manifest, or None if it has none that telemu could have written: the file is
    untrusted (bounded, parsed whole, every field checked), and a name outside `RUN_FILES` makes
    the whole manifest not telemu's."""
    try:
        table = rec.read_json(run_dir / MANIFEST_JSON, MAX_BYTES)
    except rec.BadRunFile:
        return None
    if not (table.get("telemu_manifest") == FORMAT
            and table.get("state") in ("open", "closed") and isinstance(table.get("files"), dict)):
        return None
    closed = table["state"] == "closed"
    files: dict[str, dict[str, Any] | None] = {}
    for name, entry in table["files"].items():
        if name not in RUN_FILES:
            return None
        if entry is None and not closed:
            files[name] = None
        elif (isinstance(entry, dict) and type(entry.get("bytes")) is int and entry["bytes"] >= 0
              and isinstance(entry.get("sha256"), str) and re.fullmatch(r"[0-9a-f]{64}", entry["sha256"])):
            files[name] = {"bytes": entry["bytes"], "sha256": entry["sha256"]}
        else:
            return None
    written_by = table.get("written_by")
    return Manifest(closed, files, written_by if isinstance(written_by, str) else "")


def write(run_dir: Path, manifest: Manifest) -> None:
    rec.write_json(run_dir / MANIFEST_JSON, manifest.table())


def open_run(run_dir: Path) -> None:
    """Mark `run_dir` a run being written: every name it may hold, not yet hashed."""
    write(run_dir, Manifest(False, dict.fromkeys(sorted(RUN_FILES))))


def close_run(run_dir: Path) -> None:
    """Name the files the run wrote, with their sizes and hashes."""
    old = read(run_dir)
    names = old.files if old is not None else RUN_FILES
    write(run_dir, Manifest(True, _described(run_dir, names)))


def add(run_dir: Path, paths: list[Path]) -> None:
    """Name files written into a closed run afterwards (`telemu plot`'s figures); a directory with
    no manifest (a run of an earlier telemu) is left without one."""
    manifest = read(run_dir)
    if manifest is None or not manifest.closed:
        return
    manifest.files.update(_described(run_dir, [p.name for p in paths if p.parent == run_dir]))
    write(run_dir, manifest)


def _described(run_dir: Path, names: Any) -> dict[str, dict[str, Any] | None]:
    files: dict[str, dict[str, Any] | None] = {}
    for name in sorted(names):
        path = run_dir / name
        if name in RUN_FILES and path.is_file() and not path.is_symlink():
            files[name] = {"bytes": path.stat().st_size, "sha256": sha256(path)}
    return files


def sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def ours(manifest: Manifest, name: str) -> bool:
    """Whether the file `name` of a run directory is one telemu wrote there: one its manifest
    names, the manifest itself, or a temporary file of ours a killed run left."""
    if name == MANIFEST_JSON or name in manifest.files:
        return True
    leftover = _LEFTOVER.fullmatch(name)
    return leftover is not None and (leftover["name"] is None or leftover["name"] in RUN_FILES
                                     or leftover["name"] == MANIFEST_JSON)


def changes(run_dir: Path, manifest: Manifest) -> list[str]:
    """How a closed run's files differ from its manifest, a line each (none: they are the ones
    telemu wrote)."""
    lines = []
    for name, entry in manifest.files.items():
        path = run_dir / name
        if entry is None:
            continue
        if path.is_symlink() or not path.is_file():
            lines.append(f"{name}: missing")
        elif path.stat().st_size != entry["bytes"]:
            lines.append(f"{name}: {path.stat().st_size} bytes, {entry['bytes']} when written")
        elif sha256(path) != entry["sha256"]:
            lines.append(f"{name}: changed since written (its SHA-256 differs)")
    lines.extend(f"{path.name}: not written by telemu" for path in sorted(run_dir.iterdir())
                 if not ours(manifest, path.name))
    return lines
