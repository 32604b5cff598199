"""numba, configured once for telemu: `jit` compiles a behaviour, and every engine calls the result.

Every behaviour telemu's cores run per tick or per packet is written once, in
the subset of Python that numba compiles, and decorated with `jit`: the
compiled engines call it from compiled loops, and the cores' Python objects
call the same function from Python (docs/design.md, "One implementation").

Compiled code is cached on disk. numba checks only the source file of the
function it loads from its cache, not the files of what that function
calls, so a cache in numba's default place could outlive a change to a
callee. telemu's cache therefore lives in a directory named by a digest of
all of its own source files (`cache_dir`): any change to telemu's code starts
a new directory, and stamps numba checks per file (below) decide what in it
still holds. $NUMBA_CACHE_DIR, if set, is left as it is.

Inside that directory numba finds telemu's functions by their place in the
package, not by their path on disk (`PackageLocator`): the same code
installed twice (a checkout and a `pip install .` of it, a second venv)
compiles once. Each file's functions are stamped with a digest of that file
and of every telemu file it imports, directly or not (`file_stamp`), and a
new cache directory starts as a copy of the one used last (`_seed`): after an
edit or an upgrade numba loads every function whose files did not change and
compiles again only what imports a changed one (an edit to the master's
controllers compiles the master's loop and the virtual-time kernel, not
netem's or the slave's loop).
"""

from __future__ import annotations

import ast
import copy
import functools
import hashlib
import os
import shutil
from pathlib import Path
from typing import Any, TypeVar

CACHE_ROOT_ENV = "TELEMU_CACHE_DIR"
"""Where the caches go (default: $XDG_CACHE_HOME/telemu, or ~/.cache/telemu)."""
KEEP_OLD_CACHES_S = 30 * 86_400
"""A cache of another version of telemu's code, untouched this long, is removed."""
ROOMS = ("common", "master", "slave", "netem", "telemu")

F = TypeVar("F")


PACKAGE = Path(__file__).parent.parent
"""telemu's package directory, as imported (a checkout's common/ is a link inside it: not resolved)."""
LOCATOR_ENV = "NUMBA_CACHE_LOCATOR_CLASSES"
NUMBA_LOCATORS = "UserProvidedCacheLocator,InTreeCacheLocator,UserWideCacheLocator,IPythonCacheLocator,ZipCacheLocator"
"""numba's own locators, by name (numba/core/caching.py), after telemu's for everything else."""


def source_files() -> list[tuple[str, Path]]:
    """Every Python file of telemu's package, as (room/name, its real file), once each."""
    out = []
    for room in ROOMS:
        folder = (PACKAGE / room).resolve() if room != "telemu" else PACKAGE
        out += [(f"{room}/{path.name}", path) for path in sorted(folder.glob("*.py"))]
    return out


@functools.cache
def source_digest() -> str:
    """A digest of every Python file of telemu's package: the name of its cache directory."""
    h = hashlib.sha256()
    for name, path in source_files():
        h.update(f"{name}\0".encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def _file_of(module: str) -> str | None:
    """The source file (as `source_files` names it) of a telemu module: "telemu.common.codec" is
    "common/codec.py", "telemu.common" "common/__init__.py", "telemu.cli" "telemu/cli.py"; None for
    another package's."""
    parts = module.split(".")
    if parts[0] != "telemu":
        return None
    room, rest = (parts[1], parts[2:]) if len(parts) > 1 and parts[1] in ROOMS[:-1] else ("telemu", parts[1:])
    return f"{room}/{rest[0] if rest else '__init__'}.py"


@functools.cache
def _imports() -> dict[str, frozenset[str]]:
    """Each source file's telemu files that it imports, read from its every import statement (at
    any depth: a function's own imports too). Importing a room as a package ("import
    telemu.common", "from telemu import common") counts as importing all of the room's files, whose
    modules its attributes can reach."""
    files = dict(source_files())
    rooms = {room: {name for name in files if name.startswith(f"{room}/")} for room in ROOMS}
    out = {}
    for name, path in files.items():
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_bytes())):
            modules = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                       [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
                       if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
            for module in modules:
                file = _file_of(module)
                if file is None or file not in files:
                    continue
                found.add(file)
                room = file.split("/")[0]
                if file.endswith("/__init__.py") and room != "telemu" and module.count(".") == 1:
                    found |= rooms[room]
        out[name] = frozenset(found - {name})
    return out


@functools.cache
def file_stamp(name: str) -> str:
    """numba's stamp for the functions of the source file `name`: a digest of it and of every telemu
    file it imports, directly or through others. Their machine code is made from nothing else of
    telemu's (a compiled function reaches other code only through its module's globals), so a
    cache entry made by another version of telemu's code, with the same stamp, is this code's."""
    files = dict(source_files())
    reached, todo = set(), [name]
    while todo:
        file = todo.pop()
        if file not in reached:
            reached.add(file)
            todo += _imports()[file]
    h = hashlib.sha256()
    for file in sorted(reached):
        h.update(f"{file}\0".encode())
        h.update(files[file].read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    root = os.environ.get(CACHE_ROOT_ENV) or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "telemu"
    return Path(root) / "numba" / source_digest()


def _configure() -> None:
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    os.environ.setdefault(LOCATOR_ENV, f"{__name__}.PackageLocator,{NUMBA_LOCATORS}")
    here = cache_dir()
    try:
        if not here.is_dir():
            _seed(here)
        here.mkdir(parents=True, exist_ok=True)
        os.utime(here)
    except OSError:  # an unwritable home: numba then caches where it can, or not at all
        return
    os.environ["NUMBA_CACHE_DIR"] = str(here)
    now = here.stat().st_mtime  # just touched: the file system's now, without reading a clock here
    for other in here.parent.iterdir():
        try:
            if other != here and now - other.stat().st_mtime > KEEP_OLD_CACHES_S:
                _remove_tree(other)
        except OSError:  # in use, or not ours after all: left alone
            pass


def _seed(here: Path) -> None:
    """A new cache directory starts with the compiled functions of the one used last (another
    version of telemu's code): numba loads each whose stamp (`file_stamp`) still holds and compiles
    the rest, so that an edit or an upgrade compiles again only what imports a changed file. Made
    aside and renamed into place: a process starting at the same moment finds it whole or not at
    all (its own rename fails on the full directory, and it uses the one in place)."""
    others = ([d for d in here.parent.iterdir() if d != here and not d.name.startswith(".") and (d / "telemu").is_dir()]
              if here.parent.is_dir() else [])  # not another process's seed, being made
    if not others:
        return
    last = max(others, key=lambda d: d.stat().st_mtime)
    aside = here.parent / f".{here.name}-{os.getpid()}"
    try:
        for source in (last / "telemu").rglob("*.nb[ic]"):
            target = aside / source.relative_to(last)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)
        aside.rename(here)
    except OSError:  # a file removed while copied, or another process's seed in place first
        pass
    if aside.is_dir():
        _remove_tree(aside)


def _remove_tree(path: Path) -> None:
    """An old cache directory of ours: numba's index and data files, and the folders holding them."""
    for child in sorted(path.rglob("*"), key=lambda p: len(p.parts), reverse=True):
        if child.is_dir() and not child.is_symlink():
            child.rmdir()
        elif child.suffix in (".nbi", ".nbc"):
            child.unlink()
    path.rmdir()


_configure()

import numba  # noqa: E402  (after the cache directory is chosen: numba reads it at import)

numba.config.reload_config()  # and again, in case something imported numba first

import numpy as np  # noqa: E402
from numba.core import caching, types  # noqa: E402
from numba.experimental import structref  # noqa: E402


def _numba_cache_dir() -> str:
    return str(getattr(numba.config, "CACHE_DIR", ""))


def package_place(py_file: str) -> tuple[str, ...] | None:
    """The folders of a telemu source file within the package ("common", ...), None for another file."""
    try:
        return Path(py_file).relative_to(PACKAGE).parts[:-1]
    except ValueError:
        return None


class PackageLocator(caching.UserProvidedCacheLocator):
    """numba's cache of telemu's own functions, in telemu's cache directory: by each file's place in
    the package, stamped with the digest of all of telemu's files (which names the directory)."""

    def __init__(self, py_func: Any, py_file: str):
        super().__init__(py_func, py_file)
        place = package_place(py_file) or ()
        self._cache_path = os.path.join(_numba_cache_dir(), "telemu", *place)
        self._source_name = f"{place[-1] if place else 'telemu'}/{Path(py_file).name}"

    def get_source_stamp(self) -> str:
        if self._source_name not in _imports():  # a file in a folder of its own: the whole digest
            return source_digest()
        return file_stamp(self._source_name)

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> PackageLocator | None:
        if package_place(py_file) is None or str(cache_dir()) != _numba_cache_dir():
            return None  # another file, or a cache directory the user chose: numba's own rules
        return super().from_function(py_func, py_file)


def jit(function: F) -> F:
    """`function` compiled in numba's nopython mode, cached on disk (see above)."""
    compiled: Any = numba.njit(cache=True)(function)
    return compiled


def inline(function: F) -> F:
    """`jit`, and inlined into every compiled caller. A per-tick or per-packet function whose
    arguments are records of many arrays: a call passes each array's every field, which costs
    more than the work (docs/performance-log.md). Python calls it as it calls any other."""
    compiled: Any = numba.njit(cache=True, inline="always")(function)
    return compiled


def entry_point(function: Any, arguments: tuple) -> Any:
    """The machine code `function` (compiled, with an overload for these arguments' types) runs
    for `arguments`: calling it skips numba's dispatch, which types every argument on every call."""
    return function.overloads[tuple(numba.typeof(a) for a in arguments)].entry_point


class FastCall:
    """A compiled function called from Python past numba's dispatcher, which types every argument
    on every call (for a NamedTuple of arrays, several µs; docs/performance-log.md).

    The first call with a combination of the arguments' Python types goes through the
    dispatcher, which loads or compiles the function as usual; later calls with the same Python
    types go straight to that overload's machine code. The Python types tell numba's types
    apart for scalars (an int never runs code compiled for a float, nor the other way), not for
    containers: an array must keep its dtype, dimensions and layout from call to call, and a
    record or NamedTuple its field types. So each object owns the FastCalls its own arrays and
    tables go through (one per owner, made with it, and made again if it replaces them by others
    of other types), rather than a module sharing one between owners made from different configs."""

    __slots__ = ("_entries", "function")

    def __init__(self, function: Any):
        self.function = function
        self._entries: dict[tuple[type, ...], Any] = {}

    def __deepcopy__(self, memo: dict[int, Any]) -> FastCall:
        return self  # a copy of its owner has arrays of the same types: the same machine code serves it

    def __reduce__(self) -> tuple[Any, tuple[Any]]:
        return FastCall, (self.function,)  # machine code is not pickled: a copy elsewhere finds its own

    def __call__(self, *arguments: Any) -> Any:
        entry = self._entries.get(tuple(map(type, arguments)))
        if entry is not None:
            return entry(*arguments)
        out = self.function(*arguments)
        self._entries[tuple(map(type, arguments))] = entry_point(self.function, arguments)
        return out


class RecordView:
    """A Python object's view of the one-element record array it keeps at `path` ("record",
    "state.scalars"): the element itself, looked up at each use, so that the object's
    attributes read and write the same memory the compiled functions step. A view taken once and
    kept aside would come apart from the array under copy.deepcopy."""

    def __init__(self, path: str):
        self._path = tuple(path.split("."))

    def __get__(self, obj: Any, owner: Any = None) -> Any:
        if obj is None:
            return self
        array = obj
        for name in self._path:
            array = getattr(array, name)
        return array[0]


@structref.register
class HeldGeneratorType(types.StructRef):
    """numba's type of a HeldGenerator: a structure whose one field, `rng`, is the generator."""

    def preprocess_fields(self, fields: Any) -> tuple:
        return tuple((name, types.unliteral(t)) for name, t in fields)


class HeldGenerator(structref.StructRefProxy):
    """A numpy Generator as compiled code takes it from Python on every call: `held.rng` there is
    the generator itself (the same state, the same stream as Python's draws from `generator`).

    numba takes a Generator from Python by reading its bit generator's ctypes interface and
    calling ctypes.cast three times: about 6 µs a call, more than a packet's work in netem. It
    takes this holder, made once, in about 0.3 µs (docs/performance-log.md)."""

    generator: np.random.Generator
    """The generator held, as Python draws from it."""

    def __new__(cls, generator: np.random.Generator) -> HeldGenerator:
        held = structref.StructRefProxy.__new__(cls, generator)
        held.generator = generator
        return held

    def __deepcopy__(self, memo: dict[int, Any]) -> HeldGenerator:
        return HeldGenerator(copy.deepcopy(self.generator, memo))  # the copy's owner's generator, if copied first

    def __reduce__(self) -> tuple[Any, tuple[Any]]:
        return HeldGenerator, (self.generator,)


structref.define_proxy(HeldGenerator, HeldGeneratorType, ["rng"])
