"""Docs that stay true: every path they cite exists, the design names every module, and the
README lists every preset."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").glob("*.md"))]
CITED = re.compile(r"(?<![\w./-])((?:common|master|slave|netem|telemu|configs|scripts|tests|docs|\.ci)/"
                   r"(?:[\w*-]+/)*(?:[\w*-]+\.\w+)?)(?![\w/])")
"""A repository path: one of the top-level folders, then folders, then a file with its suffix (or a
folder, ending in /)."""
ROOMS = ("common", "master", "slave", "netem", "telemu")


def cited_paths(text: str) -> set[str]:
    return {m.group(1) for m in CITED.finditer(text)}


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_path_a_document_cites_exists(doc):
    missing = sorted(path for path in cited_paths(doc.read_text())
                     if not any(ROOT.glob(path)) and not (ROOT / path).exists())
    assert missing == [], f"{doc.relative_to(ROOT)} cites what does not exist: {missing}"


def test_the_design_names_every_module():
    design = (ROOT / "docs" / "design.md").read_text()
    modules = sorted(f"{room}/{path.name}" for room in ROOMS for path in (ROOT / room).glob("*.py")
                     if path.name not in ("__init__.py", "__main__.py"))
    unnamed = [m for m in modules if m not in design and f"`{Path(m).name}`" not in design]
    assert unnamed == [], f"docs/design.md does not name {unnamed}"


def test_the_readme_lists_every_preset():
    from telemu.common.config_files import preset_names

    readme = (ROOT / "README.md").read_text()
    missing = [name for name in preset_names() if f"`{name}`" not in readme]
    assert missing == [], f"README.md's list of configurations misses {missing}"
