"""The rooms and their doors (docs/design.md), checked by walking every module's imports.

- everything is imported as telemu.*: no bare `common`, `master`, `slave`,
  `netem` or `configs` anywhere (they live at the repository's top level and
  install as telemu.common and so on);
- `common` imports no sibling package;
- a core module (sans-I/O) imports no shell, no driver, and nothing that
  reads a clock or a socket;
- the process packages never import one another: the front-end (telemu's
  own modules) is the only package that imports from master, slave and netem.

Modules are named here by their room: "common.codec" is telemu.common.codec
(common/codec.py), "telemu.cli" the front-end's telemu/cli.py.
"""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
ROOMS = ("common", "master", "slave", "netem")
PACKAGES = ROOMS + ("telemu",)
OLD_TOP_LEVEL = ROOMS + ("configs",)
"""Importable only as telemu.<name>."""
PROCESSES = ("master", "slave", "netem")
SHELLS = {"common.process", "common.realtime_driver", "common.ticker", "common.readiness", "common.realtime_os",
          "common.rendezvous",
          "master.shell", "slave.shell",
          "netem.shell", "common.compiled_io", "common.compiled_batch", "common.compiled_side",
          "common.compiled_records", "master.compiled_loop", "slave.compiled_loop", "netem.compiled_loop"}
"""I/O: sockets, deadlines, signals, files of a live run."""
IO_MODULES = {"asyncio", "socket", "select", "time", "signal", "subprocess", "threading", "uvloop",
              "selectors"}
CORES = [
    "common.adaptive", "common.auth", "common.clock_offset", "common.codec", "common.compiled_codes", "common.contact",
    "common.jit",
    "common.compiled_wire",
    "common.config", "common.config_files", "common.directions",
    "common.endpoint", "common.histogram", "common.loads", "common.parquet_log", "common.plant",
    "common.recording", "common.regulator",
    "common.schema", "common.states", "common.tables", "common.wave",
    "master.adaptive", "master.compiled", "master.config", "master.controllers",
    "master.core", "master.ideal", "master.operator",
    "master.pid", "master.plugins", "master.references", "master.example_plugin", "master.schemes",
    "slave.adaptive", "slave.compiled", "slave.config", "slave.core", "slave.mtc", "slave.mujoco_arm", "slave.wave",
    "netem.link_path", "netem.config", "netem.control", "netem.dist_tables", "netem.link", "netem.models", "netem.pair",
    "netem.tc", "netem.tc_link", "netem.tc_models", "netem.tc_random",
]


def modules() -> dict[str, Path]:
    """Every module of the package, by its room's name."""
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).glob("*.py"):
            name = package if path.stem == "__init__" else f"{package}.{path.stem}"
            out[name] = path
    return out


def room_name(module: str) -> str:
    """An imported module's name as the rooms call it: telemu.common.codec is common.codec."""
    parts = module.split(".")
    if parts[0] == "telemu" and len(parts) > 1 and parts[1] in ROOMS:
        return ".".join(parts[1:])
    return module


def raw_imports(path: Path) -> set[str]:
    """Every module a file imports, as written, at any depth of the file (functions included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def imports(path: Path) -> set[str]:
    """Every module a file imports, by the rooms' names."""
    return {room_name(i) for i in raw_imports(path)}


ALL = modules()


def python_files() -> list[Path]:
    """Every Python file of the repository: the package, the tests and the scripts."""
    return sorted(p for p in ROOT.rglob("*.py") if not {".venv", "build", ".git"} & set(p.relative_to(ROOT).parts)
                  and not (p.relative_to(ROOT).parts[0] == "telemu" and p.relative_to(ROOT).parts[1] in OLD_TOP_LEVEL))


def test_nothing_imports_a_bare_common_master_slave_netem_or_configs():
    bare = {f"{path.relative_to(ROOT)}: {i}" for path in python_files() for i in raw_imports(path)
            if i.split(".")[0] in OLD_TOP_LEVEL}
    assert bare == set(), "import these as telemu.<name>: " + ", ".join(sorted(bare))


def test_telemu_holds_each_room_as_a_link_to_its_top_level_folder():
    for name in OLD_TOP_LEVEL:
        link = ROOT / "telemu" / name
        assert link.is_symlink() and link.resolve() == (ROOT / name).resolve(), link


def test_every_core_module_is_listed_and_exists():
    assert set(CORES) <= set(ALL)
    unclassified = set(ALL) - set(CORES) - SHELLS - set(PACKAGES) - {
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


def test_numbas_cache_is_named_by_every_source_file_and_finds_telemus_by_place_not_path():
    """The digest covers telemu/*.py as well as the rooms linked into the package (a checkout once
    digested only the rooms, so an edit to telemu/compiled_kernel.py's callees could load stale
    code); within the directory it names, numba finds telemu's functions by their place in the
    package, so a second install of the same code loads what the first compiled."""
    from telemu.common import jit
    from telemu.common.plant import model_step

    names = {name for name, _ in jit.source_files()}
    assert {"telemu/compiled_kernel.py", "telemu/design.py", "common/jit.py", "netem/models.py"} <= names
    assert all(path.is_file() and path.suffix == ".py" for _, path in jit.source_files())
    locator = jit.PackageLocator.from_function(model_step.py_func, model_step.py_func.__code__.co_filename)
    assert locator is not None and locator.get_source_stamp() == jit.file_stamp("common/plant.py")
    assert Path(locator.get_cache_path()) == jit.cache_dir() / "telemu" / "common"
    elsewhere = ROOT / "scripts" / "goldens.py"
    assert jit.PackageLocator.from_function(model_step.py_func, str(elsewhere)) is None


STAMPS = ("import json; from telemu.common import jit; "
          "print(json.dumps({n: jit.file_stamp(n) for n, _ in jit.source_files()}))")


def stamps_of(package_parent: Path, cache: Path) -> dict[str, str]:
    """numba's stamp of every source file (common/jit.py) of the telemu package under package_parent."""
    env = {**os.environ, "PYTHONPATH": str(package_parent), "NUMBA_CACHE_DIR": str(cache)}
    done = subprocess.run([sys.executable, "-c", STAMPS], env=env, cwd=package_parent, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_an_edit_changes_the_stamps_of_what_imports_the_file_and_of_nothing_else(tmp_path):
    """An edit to master/controllers.py, in a copy of the package: numba compiles again the functions
    of every file that reaches it by imports (the master's loop, the virtual-time kernel), and
    loads the rest (netem's and the slave's loops, the codec, the master's PID) from a cache made
    before the edit."""
    import telemu

    shutil.copytree(Path(telemu.__file__).parent, tmp_path / "telemu", symlinks=False,
                    ignore=shutil.ignore_patterns("__pycache__"))
    edited = tmp_path / "telemu" / "master" / "controllers.py"
    edited.write_text(edited.read_text() + "\n# an edit\n")
    before = stamps_of(Path(telemu.__file__).parent.parent, tmp_path / "cache")
    after = stamps_of(tmp_path, tmp_path / "cache")
    changed = {name for name in before if before[name] != after[name]}
    assert {"master/controllers.py", "master/compiled_loop.py", "master/core.py",
            "telemu/compiled_kernel.py"} <= changed
    assert not changed & {"netem/compiled_loop.py", "slave/compiled_loop.py", "common/codec.py", "master/pid.py"}


def test_a_new_cache_starts_from_the_last_ones_compiled_functions_and_only_those(tmp_path):
    """Another version's cache in the root: a new version's first processes, four at once, make one
    directory holding its numba files (not its markers), and leave nothing half made."""
    from telemu.common import jit

    old = tmp_path / "numba" / "0123456789abcdef"
    (old / "telemu" / "netem").mkdir(parents=True)
    (old / "telemu" / "netem" / "compiled_loop.run_until-229.py311.nbi").write_bytes(b"index")
    (old / "telemu" / "netem" / "compiled_loop.run_until-229.py311.1.nbc").write_bytes(b"code")
    (old / "prepared-open-fixed-asp-0123").write_text("")
    env = {**os.environ, "TELEMU_CACHE_DIR": str(tmp_path)}
    env.pop("NUMBA_CACHE_DIR", None)
    starts = [subprocess.Popen([sys.executable, "-c", "import telemu.common.jit"], env=env) for _ in range(4)]
    assert [p.wait(timeout=120) for p in starts] == [0] * 4
    new = tmp_path / "numba" / jit.source_digest()
    assert sorted(p.name for p in (tmp_path / "numba").iterdir()) == sorted([old.name, new.name])
    assert sorted(str(p.relative_to(new)) for p in new.rglob("*") if p.is_file()) == [
        "telemu/netem/compiled_loop.run_until-229.py311.1.nbc", "telemu/netem/compiled_loop.run_until-229.py311.nbi"]
    assert (new / "telemu" / "netem" / "compiled_loop.run_until-229.py311.nbi").read_bytes() == b"index"
    assert (old / "prepared-open-fixed-asp-0123").is_file()
