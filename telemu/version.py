"""What telemu is: its version, and its git commit when it runs from a checkout (meta.json, --version)."""

from __future__ import annotations

import subprocess
from functools import cache
from pathlib import Path
from typing import Any

from telemu import __version__

GIT_TIMEOUT_S = 2.0


@cache
def describe() -> dict[str, Any]:
    """{"version": ..., and from a git checkout "commit" and "dirty" (uncommitted changes)}."""
    out: dict[str, Any] = {"version": __version__}
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=GIT_TIMEOUT_S)
        if commit.returncode != 0 or not _is_checkout(here):
            return out
        status = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=GIT_TIMEOUT_S)
    except (OSError, subprocess.SubprocessError):  # no git, or a git that hangs: the version alone
        return out
    out["commit"] = commit.stdout.strip()
    if status.returncode == 0:
        out["dirty"] = bool(status.stdout.strip())
    return out


def _is_checkout(package: Path) -> bool:
    """Whether these files are telemu's own checkout (not a site-packages that merely lies inside
    someone else's repository)."""
    top = subprocess.run(["git", "-C", str(package), "rev-parse", "--show-toplevel"], capture_output=True,
                         text=True, timeout=GIT_TIMEOUT_S)
    return top.returncode == 0 and (Path(top.stdout.strip()) / "telemu" / "__init__.py").resolve() == (
        package / "__init__.py")


def line() -> str:
    """`telemu --version`."""
    d = describe()
    if "commit" not in d:
        return f"telemu {d['version']}"
    dirty = ", with uncommitted changes" if d.get("dirty") else ""
    return f"telemu {d['version']} (commit {d['commit'][:12]}{dirty})"
