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
a fresh cache. $NUMBA_CACHE_DIR, if set, is left as it is.

Inside that directory numba finds telemu's functions by their place in the
package, not by their path on disk, and takes the digest as every file's
stamp (`PackageLocator`): the same code installed twice (a checkout and a
`pip install .` of it, a second venv) compiles once.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import os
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


def cache_dir() -> Path:
    root = os.environ.get(CACHE_ROOT_ENV) or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "telemu"
    return Path(root) / "numba" / source_digest()


def _configure() -> None:
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    os.environ.setdefault(LOCATOR_ENV, f"{__name__}.PackageLocator,{NUMBA_LOCATORS}")
    here = cache_dir()
    try:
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
        self._cache_path = os.path.join(_numba_cache_dir(), "telemu", *(package_place(py_file) or ()))

    def get_source_stamp(self) -> str:
        return source_digest()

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
