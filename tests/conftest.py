"""Shared helpers: configs built in code from the presets, with overrides."""

from __future__ import annotations

import pytest

from telemu.config import load_config


def preset(name: str, *overrides: str):
    return load_config(name, list(overrides))


@pytest.fixture
def p1_config():
    """P1 conditions: nominal plant, no load, U[100, 400] ms both ways regulated to 400 ms, no loss."""
    return preset("paper-asp-noload", "run.duration_s=20.0")


@pytest.fixture(scope="session", autouse=True)
def compiled_loops_loaded():
    """Compile the real-time loops into numba's cache once, before any test starts a master or a
    slave by hand: on a fresh clone each process would otherwise compile them itself, miss its
    epoch and run the Python loop late (`telemu run` does this step itself)."""
    from telemu import realtime_loops

    realtime_loops.prepare(preset("paper-asp-noload"), keyed=False)


def pytest_collection_modifyitems(items):
    """The tests that start real processes share one xdist group: one runs at a time, beside
    whatever computes on the other workers (pyproject.toml's addopts)."""
    for item in items:
        if item.get_closest_marker("realtime") is not None:
            item.add_marker(pytest.mark.xdist_group("realtime"))
