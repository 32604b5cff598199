"""Config files: TOML in, one merged table out; and the table back to TOML.

A file may name a `base` file whose values it overrides (looked up beside
it, then among the shipped bases and presets), and `--set key=value`
overrides both. Presets ship inside the package (`configs/`, read through
importlib.resources), so any install finds them.

Files are untrusted input: only regular files of at most `MAX_FILE_BYTES`
are read, base chains and table nesting are bounded, and every failure is a
`ConfigError` naming the file or the key.
"""

from __future__ import annotations

import importlib.resources
import os
import stat
import tomllib
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import tomli_w

from telemu.common.config import SECTIONS
from telemu.common.schema import ConfigError

MAX_FILE_BYTES = 1 << 20
MAX_BASE_DEPTH = 8
MAX_NESTING = 16
"""Tables and arrays nested deeper than this are refused (no config needs more than 5)."""
DEFAULT_PRESET = "paper-asp-noload"

_PRESETS = importlib.resources.files("telemu.configs")
_BASES = _PRESETS / "bases"


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in _PRESETS.iterdir() if p.name.endswith(".toml"))


def _preset(name: str) -> Traversable | None:
    stem = name[:-5] if name.endswith(".toml") else name
    candidate = _PRESETS / f"{stem}.toml"
    return candidate if "/" not in stem and candidate.is_file() else None


def resolve(name_or_path: str | Path | None) -> Path | Traversable:
    """A config file path, or a shipped preset name (with or without .toml)."""
    if name_or_path is None:
        name_or_path = DEFAULT_PRESET
    path = Path(name_or_path)
    if path.exists():
        return path
    preset = _preset(str(name_or_path))
    if preset is not None:
        return preset
    if (_BASES / path.name).is_file() or (_BASES / f"{path.name}.toml").is_file():
        raise ConfigError("", f"{str(name_or_path)!r} is a base that presets share, not a "
                                    f"preset; presets: {', '.join(preset_names())}")
    raise ConfigError("", f"no file or preset named {str(name_or_path)!r}; "
                                f"presets: {', '.join(preset_names())}")


def read_text(path: Path | Traversable) -> str:
    """The text of a config file, read only if it is a regular file of a sane size."""
    if not isinstance(path, Path):
        return path.read_text()
    try:
        info = os.stat(path)
        if not stat.S_ISREG(info.st_mode):
            raise ConfigError("", f"{path} is not a regular file")
        if info.st_size > MAX_FILE_BYTES:
            raise ConfigError("", f"{path} is over {MAX_FILE_BYTES} bytes")
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
        return data.decode()
    except OSError as e:
        raise ConfigError("", f"cannot read {path}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ConfigError("", f"{path} is not UTF-8 text") from None


def parse_toml(text: str, where: str) -> dict[str, Any]:
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("", f"{where} is not valid TOML: {e}") from None
    except RecursionError:
        raise ConfigError("", f"{where} nests tables or arrays too deeply") from None
    _check_nesting(table, where)
    return table


def _check_nesting(value: Any, where: str, depth: int = 0) -> None:
    if depth > MAX_NESTING:
        raise ConfigError("", f"{where} nests tables or arrays more than {MAX_NESTING} deep")
    children = value.values() if isinstance(value, dict) else value if isinstance(value, list) else ()
    for child in children:
        _check_nesting(child, where, depth + 1)


def read_table(path: Path | Traversable, _chain: tuple[str, ...] = ()) -> dict[str, Any]:
    """The TOML table of `path`, merged over its `base` chain."""
    name = str(path)
    if name in _chain:
        raise ConfigError("base", f"{name} includes itself")
    if len(_chain) >= MAX_BASE_DEPTH:
        raise ConfigError("base", f"more than {MAX_BASE_DEPTH} base files in a chain")
    table = parse_toml(read_text(path), name)
    base = table.pop("base", None)
    if base is None:
        return table
    if not isinstance(base, str) or not base:
        raise ConfigError("base", f"expected a file name, got {base!r}")
    return merge(read_table(_find_base(path, base), _chain + (name,)), table)


def _find_base(path: Path | Traversable, base: str) -> Path | Traversable:
    """A base beside the file that names it, else a shipped base or preset."""
    if isinstance(path, Path):
        beside = path.parent / base
        if beside.is_file():
            return beside
    shipped = _BASES / base
    if "/" not in base and shipped.is_file():
        return shipped
    preset = _preset(base)
    if preset is not None:
        return preset
    raise ConfigError("base", f"no base file {base!r} beside {path} or among the shipped ones")


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Deep merge: tables merge key by key, except tagged tables whose `kind` changes, and a
    table holding a netem `tc` line, which stands for a whole direction and replaces it."""
    out = dict(base)
    for key, value in over.items():
        old = out.get(key)
        if isinstance(value, dict) and "tc" in value:
            out[key] = value
        elif (isinstance(old, dict) and isinstance(value, dict)
              and old.get("kind") == value.get("kind", old.get("kind"))):
            out[key] = merge(old, value)
        else:
            out[key] = value
    return out


def parse_override(item: str) -> tuple[list[str], Any]:
    """`dotted.key=value`: the key's parts and the value, parsed as TOML or else taken as a string."""
    key, sep, text = item.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not sep or not key or not all(p.strip() for p in parts):
        raise ConfigError("--set", f"{item!r}: an override must look like key=value")
    try:
        value = parse_toml(f"v = {text}", f"the value of {key}")["v"]
    except ConfigError:
        value = text.strip()
    return [p.strip() for p in parts], value


def apply_overrides(table: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply `dotted.key=value` overrides over `table`."""
    for item in overrides:
        parts, value = parse_override(item)
        if len(parts) > MAX_NESTING:
            raise ConfigError("--set", f"{item!r}: a key may have at most {MAX_NESTING} parts")
        node: dict[str, Any] = {}
        cursor = node
        for p in parts[:-1]:
            cursor = cursor.setdefault(p, {})
        cursor[parts[-1]] = value
        table = merge(table, node)
    return table


def load_table(name_or_path: str | Path | None, overrides: list[str] | None = None) -> dict[str, Any]:
    """The merged table of a config file or preset, with overrides applied; sections checked."""
    table = apply_overrides(read_table(resolve(name_or_path)), overrides or [])
    check_sections(table)
    return table


FLAGS = {"run.duration_s": "--duration", "run.seed": "--seed", "run.file_format": "--file-format"}
"""The config keys that command-line flags set (besides --set)."""


def blame_flag(error: ConfigError, args: Any) -> ConfigError:
    """`error`, named after the flag the user typed when a flag set the bad value."""
    flag = FLAGS.get(error.key)
    if flag is not None and getattr(args, flag[2:].replace("-", "_"), None) is not None:
        return error.for_flag(flag)
    return error


def overrides_from(args: Any) -> list[str]:
    """A command line's overrides, in one place: its --set values, then --duration and --seed
    (where the command has them) as run.duration_s and run.seed, and --file-format."""
    overrides = list(getattr(args, "overrides", []))
    if getattr(args, "duration", None) is not None:
        overrides.append(f"run.duration_s={args.duration!r}")
    if getattr(args, "seed", None) is not None:
        overrides.append(f"run.seed={args.seed!r}")
    if getattr(args, "file_format", None) is not None:
        overrides.append(f"run.file_format={args.file_format!r}")
    return overrides


def check_sections(table: dict[str, Any]) -> None:
    for key in table:
        if key not in SECTIONS:
            raise ConfigError(key, f"unknown key; known keys are {sorted(SECTIONS)}")


def section(table: dict[str, Any], name: str) -> dict[str, Any]:
    """One section of a run table (empty when absent); a non-table is a ConfigError."""
    value = table.get(name, {})
    if not isinstance(value, dict):
        raise ConfigError(name, f"expected a table, got {type(value).__name__} {value!r}")
    return value


def to_toml(table: dict[str, Any]) -> str:
    """A config table as TOML that reads back to the same values."""
    return tomli_w.dumps(table)
