"""Shared helpers: configs built in code from the presets, with overrides."""

from __future__ import annotations

import os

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


@pytest.fixture(scope="session")
def compiled_loops_loaded():
    """Compile the real-time loops into numba's cache once, before a test starts a master or a
    slave by hand (`telemu run` does this step itself): each process then loads them rather than
    compile them itself. The workers take turns (a lock in the cache's directory): on a fresh
    clone one compiles and the others load what it wrote, instead of all compiling the same."""
    import fcntl

    from telemu import realtime_loops
    from telemu.common import jit

    lock = jit.cache_dir() / "prepare.lock"
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            # Another worker compiles the loops: compile what this one needs next meanwhile (the
            # virtual-time kernel, which the first `telemu sim` of a fresh clone would compile
            # after the loops), rather than wait idle.
            from telemu import compiled_driver

            compiled_driver.simulate(preset("paper-asp-noload", "run.duration_s=0.1"))
            fcntl.flock(f, fcntl.LOCK_EX)
        try:
            realtime_loops.prepare(preset("paper-asp-noload"), keyed=False)
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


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
