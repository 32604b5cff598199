"""Shared helpers: configs built in code from the presets, with overrides."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

# One BLAS thread per process: the suite runs a worker per core (pytest-xdist), and each worker's
# OpenBLAS would otherwise start a thread per core and spin them, so two workers' eigenvalue
# problems (telemu design's closed-loop poles) ran 4x slower side by side than alone. Set before
# numpy is imported here, and inherited by every process a test starts.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

from telemu.config import load_config


def preset(name: str, *overrides: str):
    return load_config(name, list(overrides))


@pytest.fixture
def p1_config():
    """P1 conditions: nominal plant, no load, U[100, 400] ms both ways regulated to 400 ms, no loss."""
    return preset("paper-asp-noload", "run.duration_s=20.0")


def _loops_lock() -> Path:
    from telemu.common import jit

    lock = jit.cache_dir() / "prepare.lock"
    lock.parent.mkdir(parents=True, exist_ok=True)
    return lock


def prepare_loops() -> None:
    """Compile (or load) the real-time loops into numba's cache, one process at a time (a lock in
    the cache's directory): on a fresh clone one compiles and the others load what it wrote."""
    import fcntl

    from telemu import realtime_loops

    with open(_loops_lock(), "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            realtime_loops.prepare(preset("paper-asp-noload"), keyed=False)
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


COMPILE_AHEAD = {
    "loops": "import tests.conftest as c; c.prepare_loops()",
    "kernel": "import tests.conftest as c, telemu.compiled_driver as d; "
              "d.simulate(c.preset('paper-asp-noload', 'run.duration_s=0.1'))",
}
"""What a fresh clone's suite compiles before it can start a real-time run or a `telemu sim`, each
in a process of its own started with the suite (`_compile_ahead`)."""
_ahead: list[subprocess.Popen] = []


def _compile_ahead(items) -> None:
    """On a fresh clone (the loops not yet in numba's cache), one worker starts compiling the
    real-time loops and the virtual-time kernel in two processes of their own, while the workers
    run the tests that need neither (the real-time tests come last): about two minutes of a core
    that the workers once spent waiting for each other."""
    from telemu import realtime_loops

    if not any(item.get_closest_marker("realtime") for item in items):
        return
    if realtime_loops._marker(preset("paper-asp-noload"), keyed=False).is_file():
        return
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID", str(os.getpid()))
    try:  # the first worker to get here, of this run
        os.close(os.open(_loops_lock().with_name(f"ahead-{run}"), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return
    root = Path(__file__).resolve().parent.parent
    _ahead.extend(subprocess.Popen([sys.executable, "-c", code], cwd=root) for code in COMPILE_AHEAD.values())


def pytest_sessionfinish(session):
    for process in _ahead:  # a run of a few tests may end before they do: numba writes whole files
        process.terminate()
        process.wait(timeout=60)
    if _ahead:
        _loops_lock().with_name(f"ahead-{os.environ.get('PYTEST_XDIST_TESTRUNUID', os.getpid())}").unlink(
            missing_ok=True)


@pytest.fixture(scope="session")
def compiled_loops_loaded():
    """The real-time loops in numba's cache, before a test starts a master or a slave by hand
    (`telemu run` does this step itself): each process then loads them rather than compile them
    itself."""
    prepare_loops()


@pytest.fixture(autouse=True)
def _realtime_loops_ready(request):
    """Only the tests that start real processes wait for the real-time loops: on a fresh clone the
    worker running them compiles them while the other computes."""
    node = request.node
    if node.get_closest_marker("realtime") is not None and node.get_closest_marker("own_cache") is None:
        request.getfixturevalue("compiled_loops_loaded")


REALTIME_APART = frozenset({"test_attacks.py", "test_readiness.py", "test_tc.py", "test_parquet.py"})
"""The real-time tests of these modules are one xdist group, the rest another: about half the
real-time tests' time each."""


def pytest_collection_modifyitems(items):
    """The tests that start real processes fall in two xdist groups, each run one test at a time on
    its worker: at most two real-time runs at once, beside whatever computes. With one group the
    real-time tests, run one after another, were the suite's length; a real-time run uses a
    fraction of a core once started, and its tests judge behaviour, not lateness, so two side by
    side hold as one does beside a busy process. A test with a numba cache of its own (`own_cache`)
    compiles for minutes before its two short runs, which judge no lateness: it is a group of its
    own, on any worker, rather than minutes of a real-time group's turn."""
    for item in items:
        if item.get_closest_marker("own_cache") is not None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid))
        elif item.get_closest_marker("realtime") is not None:
            apart = item.path.name in REALTIME_APART
            item.add_marker(pytest.mark.xdist_group("realtime-a" if apart else "realtime-b"))
    # The tests that need neither the loops nor a process first, then the toy-scheme copy's (the
    # longest), then the real-time groups: the workers compute while _compile_ahead compiles.
    items.sort(key=lambda item: 0 if item.get_closest_marker("realtime") is None else
               1 if item.get_closest_marker("own_cache") is not None else 2)
    _compile_ahead(items)
