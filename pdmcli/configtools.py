"""Typed configuration: plain dataclasses validated from YAML-like dicts.

Every config section is a ``@dataclass`` with plain typed fields (``int``, ``float``, ``bool``, ``str``,
``Literal[...]``, ``list[T]``, ``tuple[T, ...]``, ``Optional[T]``, nested dataclasses) and defaults. This module
turns nested dicts into those dataclasses and back, and reports mistakes with the key's dotted path and the
nearest valid key:

    config key 'train.lrr' is unknown; did you mean 'train.lr'? (valid keys: lr, betas, ...)

Range checks live in each dataclass's ``__post_init__`` (raising ``ValueError``); they come out here as a
:class:`~pdmcli.errors.ConfigError` naming the section.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import json
import re
import types
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import yaml

from .errors import ConfigError, option, shown

_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


def _suggest(key: str, valid: list[str], path: str = "") -> str:
    close = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
    return f"; did you mean '{_join(path, close[0])}'?" if close else ""


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return " | ".join(repr(a) for a in get_args(tp))
    if origin in (Union, types.UnionType):
        return " | ".join(_type_name(a) for a in get_args(tp))
    if origin in (list, tuple):
        args = [a for a in get_args(tp) if a is not Ellipsis]
        return f"list of {_type_name(args[0])}" if args else "list"
    if tp is type(None):
        return "null"
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, path: str) -> Any:
    """Check/convert one value against a type annotation; raise ConfigError naming ``path``."""
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{path}' must be a mapping of {tp.__name__} fields, got {shown(value)}")
        return from_dict(tp, value, path)
    if tp is Any:
        return value
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            hint = _suggest(str(value), [str(a) for a in allowed])
            raise ConfigError(f"config key '{path}' must be one of {', '.join(map(repr, allowed))}, "
                              f"got {shown(value)}{hint}")
        return value
    if origin in (Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, path)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(f"config key '{path}' must be {_type_name(tp)}, got {shown(value)}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{path}' must be a {_type_name(tp)}, got {shown(value)}")
        args = [a for a in get_args(tp) if a is not Ellipsis]
        item_tp = args[0] if args else Any
        items = [_coerce(v, item_tp, f"{path}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{path}' must be true or false, got {shown(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"config key '{path}' must be an integer, got {shown(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key '{path}' must be a number, got {shown(value)}")
        value = float(value)
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(f"config key '{path}' must be a finite number, got {shown(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{path}' must be a string, got {shown(value)}")
        return value
    raise ValueError(f"unsupported config annotation {tp!r} at {path}")


def from_dict(cls: type, data: dict, path: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``; unknown keys and wrong types raise ConfigError."""
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            valid = sorted(fields)
            raise ConfigError(f"config key '{_join(path, str(key))}' is unknown{_suggest(str(key), valid, path)} "
                              f"(valid keys under '{path or '<top>'}': {', '.join(valid)})")
    kwargs = {name: _coerce(data[name], hints[name], _join(path, name)) for name in fields if name in data}
    try:
        return cls(**kwargs)
    except ValueError as err:
        raise ConfigError(f"config section '{path or '<top>'}': {err}") from None
    except TypeError as err:  # a required field without default missing
        raise ConfigError(f"config section '{path or '<top>'}': {err}") from None


def to_dict(obj: Any) -> Any:
    """Dataclass instance -> plain nested dict/list (tuples become lists), suitable for YAML/JSON."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def deep_merge(base: dict, update: dict) -> dict:
    """Recursively merge ``update`` into a copy of ``base`` (mappings merge, everything else replaces)."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_override(text: str) -> dict:
    """``'train.lr=3e-4'`` -> ``{'train': {'lr': 0.0003}}``. The value is parsed as YAML (so ``true``,
    ``[3, 7, 11]`` and ``null`` work); YAML's ``3e-4`` (no dot) is read as a number, not a string."""
    if "=" not in text:
        raise ConfigError(f"{option('set')} {shown(text)} must look like section.key=value, e.g. {option('set')} "
                          "train.lr=3e-4")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"{option('set')} {shown(text)} has an empty key; write it like {option('set')} "
                          "train.lr=3e-4")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    if isinstance(value, str) and _NUMBER.fullmatch(value.strip()):
        value = float(value)  # YAML 1.1 reads 3e-4 (no dot) as a string; users mean the number
    out: dict = {}
    cur = out
    parts = key.split(".")
    for part in parts[:-1]:
        cur = cur.setdefault(part, {})
    cur[parts[-1]] = value
    return out


def load_yaml(path: str) -> dict:
    """Read a YAML mapping with the safe loader; one-line ConfigError on a missing or malformed file."""

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} not found; pass an existing YAML file to {option('config')}")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"config file {p} is not valid YAML{where}; fix the syntax") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {p} is not UTF-8 text; pass a YAML file") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must hold a mapping of sections (data:, model:, ...), "
                          f"got {type(data).__name__}")
    return data


def stable_hash(obj: Any) -> str:
    """A short, stable hash of a JSON-able object (sorted keys)."""
    blob = json.dumps(to_dict(obj), sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()[:16]

