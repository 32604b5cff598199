"""The rooms and their doors (docs/design.md), checked by walking every module's imports.

- `common` imports no sibling package;
- a core module (sans-I/O) imports no shell, no driver, and nothing that
  reads a clock or a socket;
- the process packages never import one another: `telemu`, the front-end,
  is the only package that imports from master, slave and netem.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("common", "master", "slave", "netem", "telemu")
PROCESSES = ("master", "slave", "netem")
SHELLS = {"common.process", "common.realtime_driver", "common.ticker", "master.shell", "slave.shell",
          "netem.shell", "common.compiled_io", "common.compiled_batch", "common.compiled_side",
          "common.compiled_records", "master.compiled_loop", "slave.compiled_loop", "netem.compiled_loop"}
"""I/O: sockets, deadlines, signals, files of a live run."""
IO_MODULES = {"asyncio", "socket", "select", "time", "signal", "subprocess", "threading", "uvloop",
              "selectors"}
CORES = [
    "common.adaptive", "common.auth", "common.codec", "common.compiled_codes", "common.compiled_core",
    "common.compiled_wire",
    "common.config", "common.config_files", "common.directions",
    "common.endpoint", "common.histogram", "common.loads", "common.parquet_log", "common.plant",
    "common.recording", "common.regulator",
    "common.schema", "common.states", "common.tables", "common.wave",
    "master.adaptive", "master.compiled", "master.config", "master.controllers",
    "master.core", "master.ideal", "master.operator",
    "master.pid", "master.plugins", "master.references", "master.example_plugin",
    "slave.compiled", "slave.config", "slave.core", "slave.mtc", "slave.wave",
    "netem.compiled", "netem.config", "netem.control", "netem.dist_tables", "netem.link", "netem.models", "netem.pair",
    "netem.tc", "netem.tc_link", "netem.tc_models", "netem.tc_random",
]


def modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).glob("*.py"):
            name = package if path.stem == "__init__" else f"{package}.{path.stem}"
            out[name] = path
    return out


def imports(path: Path) -> set[str]:
    """Every module a file imports, at any depth of the file (functions included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


ALL = modules()


def test_every_core_module_is_listed_and_exists():
    assert set(CORES) <= set(ALL)
    unclassified = set(ALL) - set(CORES) - SHELLS - {p for p in PACKAGES} - {
        f"{p}.__main__" for p in PACKAGES} - {m for m in ALL if m.startswith("telemu.")}
    assert unclassified == set(), "a new module: say whether it is a core or a shell"


@pytest.mark.parametrize("name", sorted(m for m in ALL if m.startswith("common")))
def test_common_imports_no_sibling_package(name):
    siblings = {i for i in imports(ALL[name]) if i.split(".")[0] in ("master", "slave", "netem", "telemu")}
    assert siblings == set(), f"{name} imports {siblings}"


@pytest.mark.parametrize("name", CORES)
def test_a_core_module_is_sans_io(name):
    bad = {i for i in imports(ALL[name]) if i.split(".")[0] in IO_MODULES or i in SHELLS
           or any(i.startswith(s + ".") for s in SHELLS) or i.split(".")[0] == "telemu"
           or i.endswith(".shell")}
    assert bad == set(), f"{name} imports {bad}"


@pytest.mark.parametrize("package", PROCESSES)
def test_the_process_packages_never_import_one_another(package):
    others = set(PROCESSES) - {package}
    for name, path in ALL.items():
        if name.split(".")[0] == package:
            crossing = {i for i in imports(path) if i.split(".")[0] in others}
            assert crossing == set(), f"{name} imports {crossing}"


def test_only_the_front_end_imports_every_process_package():
    telemu = set().union(*(imports(p) for n, p in ALL.items() if n.startswith("telemu")))
    assert {i.split(".")[0] for i in telemu} >= set(PROCESSES)
