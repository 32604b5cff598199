"""Controller plugins (docs/controllers.md): a user's controller, named by "module.path:factory"."""

from __future__ import annotations

import importlib
from typing import Any

from common.schema import ConfigError


def load_plugin(spec: str) -> Any:
    """The factory named by "module.path:name"."""
    module, sep, name = spec.partition(":")
    if not sep or not module or not name:
        raise ValueError('expected "module.path:factory"')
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
    except Exception as e:  # a user's module: any failure to build it is a bad config value
        raise ConfigError("master.plugin", f"cannot build {spec!r}: {type(e).__name__}: {e}") from None
    if not callable(getattr(inner, "update", None)):
        raise ConfigError("master.plugin", f"{type(inner).__name__} has no "
                                           "update(r, theta_fb, omega_fb) method")
    return inner
