"""Typed configs: dataclasses, presets as YAML files, `key=value` overrides, strict validation.

Every stage's config is a dataclass tree (e.g. `TokenizerConfig(model=..., data=..., train=...)`).
`load_config(TokenizerConfig, "cpu", ["train.lr=2e-4"])` reads the preset shipped in
`dcmotion/configs/<stage>/cpu.yaml` (or any YAML file path), applies the overrides, and builds
the dataclasses. Unknown keys and values of the wrong type are errors that name the file, the key
and what was expected, so a typo never trains a silently different model.

Supported field types: bool, int, float (ints accepted), str, Literal[...], X | None,
tuple[...] / list[...] of those, and nested config dataclasses.
"""

from __future__ import annotations

import types
import typing
from dataclasses import fields, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

__all__ = [
    "ConfigError",
    "from_dict",
    "to_dict",
    "load_config",
    "apply_overrides",
    "preset_path",
    "config_hash",
    "available_presets",
]

C = TypeVar("C")


class ConfigError(ValueError):
    """An invalid configuration: names where it came from, the key and what was expected."""


def _type_name(tp) -> str:
    if get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _convert(value: Any, tp, where: str) -> Any:
    """Check (and gently convert: int -> float, list -> tuple) `value` against type `tp`."""
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(value, option, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value in get_args(tp):
            return value
        raise ConfigError(f"{where}: expected one of {list(get_args(tp))}, got {value!r}")
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} values, got {list(value)!r}")
            items = [_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            item_tp = args[0] if args else Any
            items = [_convert(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return from_dict(tp, value, where)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):  # PyYAML reads 1e-4 (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    raise ConfigError(f"{where}: unsupported config type {tp!r}")


def from_dict(cls: type[C], data: Any, where: str = "config") -> C:
    """Build dataclass `cls` from a mapping, rejecting unknown keys and wrong types."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping of {cls.__name__} keys, got {data!r}")
    hints = get_type_hints(cls)
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key{'s' if len(unknown) > 1 else ''} {unknown}; "
            f"{cls.__name__} has {sorted(known)}"
        )
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _convert(value, hints[name], f"{where}.{name}")
    try:
        obj = cls(**kwargs)
    except TypeError as exc:  # a required field is missing
        raise ConfigError(f"{where}: {exc}") from None
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return obj


def to_dict(obj) -> dict:
    """A config dataclass as plain YAML/JSON-able data (tuples become lists)."""

    def plain(v):
        if is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in fields(v)}
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        return v

    return plain(obj)


def _set_dotted(data: dict, key: str, value: Any, where: str) -> None:
    parts = key.split(".")
    node = data
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(f"{where}: {key!r}: {part!r} is not a section")
        node = child
    node[parts[-1]] = value


def apply_overrides(data: dict, overrides: list[str] | tuple[str, ...]) -> dict:
    """Apply `section.key=value` strings to `data` in place (values parsed as YAML: 2e-4,
    true, [1, 2], null) and return it."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key=value, e.g. train.lr=2e-4")
        key, text = item.split("=", 1)
        key = key.strip()
        if not key:
            raise ConfigError(f"override {item!r}: empty key")
        try:
            value = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: value is not valid YAML ({exc})") from None
        # YAML 1.1 reads 2e-4 as a string; numbers written that way are meant as floats
        if isinstance(value, str):
            try:
                value = float(value) if any(c in value for c in ".eE") else int(value)
            except ValueError:
                pass
        _set_dotted(data, key, value, f"override {item!r}")
    return data


def available_presets(stage: str) -> list[str]:
    folder = resources.files("dcmotion") / "configs" / stage
    if not folder.is_dir():
        return []
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def preset_path(stage: str, name_or_path: str | Path) -> Path:
    """A preset name (`paper`, `cpu`) of `stage`, or a YAML file path."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    candidate = resources.files("dcmotion") / "configs" / stage / f"{name_or_path}.yaml"
    if candidate.is_file():
        return Path(str(candidate))
    raise ConfigError(
        f"{name_or_path}: no such config file or {stage} preset; presets: "
        f"{available_presets(stage)}"
    )


def load_config(cls: type[C], stage: str, preset: str | Path, overrides=()) -> C:
    """Read a preset or YAML file, apply overrides, validate into `cls`."""
    path = preset_path(stage, preset)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    data = apply_overrides(data, list(overrides))
    try:
        return from_dict(cls, data, where=str(path))
    except ConfigError as exc:
        raise _blame_override(exc, str(path), list(overrides)) from None


def _blame_override(exc: ConfigError, where: str, overrides: list[str]) -> ConfigError:
    """The error of a config built from `where` plus `overrides`, naming the override at fault
    instead of the preset file when the bad key or section is one an override set."""
    message = str(exc)
    if not message.startswith(where + "."):
        return exc
    located = message[len(where) + 1 :]  # "train.lr: expected a number, got 'abc'"
    spot = located.split(":", 1)[0]
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        section = key.rsplit(".", 1)[0] if "." in key else ""
        leaf = key.rsplit(".", 1)[-1]
        if (
            spot == key
            or spot.startswith(key + "[")
            or spot.startswith(key + ".")
            or (spot == section and repr(leaf) in located)
        ):
            return ConfigError(f"override {item!r}: {located}")
    touched = [o for o in overrides if o.split("=", 1)[0].strip().startswith(spot + ".")]
    if touched:
        return ConfigError(
            f"{message} (after the override{'s' if len(touched) > 1 else ''} "
            f"{', '.join(map(repr, touched))})"
        )
    return exc


def config_hash(obj) -> str:
    """A short stable hash of a config (sha256 of its sorted JSON)."""
    import hashlib
    import json

    text = json.dumps(to_dict(obj), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
