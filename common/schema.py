"""Build frozen config dataclasses from TOML tables, validating every value.

A bad config fails loudly and early with one `ConfigError` that names the
dotted key. Unknown keys are rejected. A field whose type is a `Tagged`
base class is a tagged union: its table's `kind` picks the subclass.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, ClassVar


class ConfigError(ValueError):
    """A config value is missing, unknown or out of range; `key` is its dotted name, or empty
    when the file itself is at fault (its message names the file). Shown as `key: message`."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}" if key else message)
        self.key = key
        self.message = message

    def for_flag(self, flag: str) -> ConfigError:
        """The same error, named after the command-line flag that set the value."""
        return ConfigError(flag, self.message)


class FieldError(ValueError):
    """Raised by a dataclass's `check` for one of its own fields."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field
        self.message = message


def require(condition: bool, field: str, message: str) -> None:
    if not condition:
        raise FieldError(field, message)


def require_in(obj: Any, field: str, lo: float, hi: float, unit: str = "") -> None:
    """obj.field must lie in [lo, hi]."""
    value = getattr(obj, field)
    unit = f" {unit}" if unit else ""
    require(lo <= value <= hi, field, f"must be in [{lo:g}, {hi:g}]{unit}, got {value:g}")


class Tagged:
    """Base of a tagged union; subclasses register under `kind`."""

    registry: ClassVar[dict[str, type]]
    kind: ClassVar[str]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "registry" not in cls.__dict__ and "kind" in cls.__dict__:
            for base in cls.__mro__[1:]:
                if "registry" in base.__dict__:
                    base.__dict__["registry"][cls.kind] = cls
                    break


def build(cls: type, table: Any, key: str) -> Any:
    """Make a `cls` from `table`, or raise ConfigError naming the bad key."""
    if isinstance(cls, type) and issubclass(cls, Tagged) and "registry" in cls.__dict__:
        if not isinstance(table, dict):
            raise ConfigError(key, f"expected a table, got {_show(table)}")
        kind = table.get("kind")
        if kind not in cls.registry:
            raise ConfigError(f"{key}.kind", f"must be one of {sorted(cls.registry)}, got {_show(kind)}")
        cls = cls.registry[kind]
        table = {k: v for k, v in table.items() if k != "kind"}
    if not isinstance(table, dict):
        raise ConfigError(key, f"expected a table, got {_show(table)}")
    expand = getattr(cls, "expand_table", None)
    if expand is not None:  # a shorthand that stands for other keys (netem's `tc` line)
        table = expand(table, key)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for name in table:
        if name not in fields:
            raise ConfigError(_join(key, name), f"unknown key; known keys are {sorted(fields)}")
    values = {}
    for name, f in fields.items():
        sub = _join(key, name)
        if name in table:
            values[name] = _convert(hints[name], table[name], sub)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(sub, "missing")
    try:
        obj = cls(**values)
        check = getattr(obj, "check", None)
        if check is not None:
            check()
    except FieldError as e:
        raise ConfigError(_join(key, e.field), e.message) from None
    return obj


def to_table(obj: Any) -> Any:
    """The inverse of `build`: plain dicts and lists ready for TOML or JSON."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out: dict[str, Any] = {}
        if isinstance(obj, Tagged):
            out["kind"] = obj.kind
        for f in dataclasses.fields(obj):
            if f.init:
                value = getattr(obj, f.name)
                if value is not None:
                    out[f.name] = to_table(value)
        return out
    if isinstance(obj, (list, tuple)):
        return [to_table(v) for v in obj]
    return obj


def _convert(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        present = [o for o in options if o is not type(None)]
        if len(present) == 1:  # an optional value: its own error, naming the key inside it
            return _convert(present[0], value, key)
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(option, value, key)
            except ConfigError as e:
                errors.append(e.message)
        raise ConfigError(key, " or ".join(errors))
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(key, f"must be one of {list(choices)}, got {_show(value)}")
        return value
    if origin is dict:
        key_type, value_type = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a table, got {_show(value)}")
        return {_convert(key_type, k, key): _convert(value_type, v, f"{key}.{k}") for k, v in value.items()}
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(key, f"expected a list, got {_show(value)}")
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if origin is tuple:
            if len(value) != len(args):
                raise ConfigError(key, f"expected {len(args)} items, got {len(value)}")
            return tuple(_convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
        return [_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value)]
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {_show(value)}")
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(key, f"must be finite, got {value}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {_show(value)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {_show(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {_show(value)}")
        return value
    if isinstance(tp, type) and (dataclasses.is_dataclass(tp) or issubclass(tp, Tagged)):
        return build(tp, value, key)
    raise TypeError(f"schema has an unsupported type {tp!r} at {key}")


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _show(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"
