"""Controller plugins (docs/controllers.md): a user's controller, named by "module.path:factory"."""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path
from typing import Any

from telemu.common.schema import ConfigError

OLD_PACKAGES = ("common", "master", "slave", "netem", "configs")
"""What telemu's packages were called before they moved under telemu.*."""


def _spec(module: str) -> Any:
    try:
        return importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None


def renamed(module: str) -> str | None:
    """The new spelling of `module` if it names one of telemu's own modules by its old name
    ("master.example_plugin" is now "telemu.master.example_plugin"), else None. A user's own
    package that happens to share an old name (it is found elsewhere) keeps its name."""
    if module.split(".")[0] not in OLD_PACKAGES:
        return None
    new = _spec(f"telemu.{module}")
    if new is None or new.origin is None:
        return None
    old = _spec(module)
    if old is None or old.origin is None or Path(old.origin).resolve() == Path(new.origin).resolve():
        return f"telemu.{module}"
    return None


def load_plugin(spec: str) -> Any:
    """The factory named by "module.path:name"."""
    module, sep, name = spec.partition(":")
    if not sep or not module or not name:
        raise ValueError('expected "module.path:factory"')
    new = renamed(module)
    if new is not None:
        raise ValueError(f"telemu's modules moved under telemu.*: write {new}:{name}")
    factory = getattr(importlib.import_module(module), name)
    if not callable(factory):
        raise ValueError(f"{name} is not callable")
    return factory


def build_plugin(setup: Any) -> Any:
    """The plugin's controller for `setup` (a MasterSetup). Whatever goes wrong while finding
    or building it is a config error naming master.plugin."""
    spec = setup.master.plugin
    try:
        inner = load_plugin(spec)(setup)
    except (Exception, SystemExit) as e:  # a user's module: any failure to build it is a bad config value
        raise ConfigError("master.plugin", f"cannot build {spec!r}: {type(e).__name__}: {e}") from None
    if not callable(getattr(inner, "update", None)):
        raise ConfigError("master.plugin", f"{type(inner).__name__} has no "
                                           "update(r, theta_fb, omega_fb) method")
    return inner
