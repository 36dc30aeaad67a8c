"""The one schema check of a run's state files: ``manifest.json`` (and its entries) and ``data/index.json``.

pdm writes these files itself, but a user can edit, truncate or replace them; a field of the wrong JSON type
would then surface as a traceback deep in ``pdm status`` or a stage. :func:`check_state` walks a parsed file
against a small schema (below) and raises one :class:`~pdmcli.errors.DataError` naming the file, the field and
the fix. ``config.yaml`` is checked by :mod:`pdmcli.config` (every key typed) and a sample set's ``index.json``
by :mod:`pdmcli.samplesets.index` (its rows); both give the same one-line errors.

A schema is a Python type or a tuple of types (``bool`` is never an ``int``/``float`` unless named), ``None``
for JSON null, :class:`Obj` (an object with required / optional fields; other fields allowed), :class:`Map`
(an object of any keys, one value schema), :class:`List` (a list of one item schema) or :class:`OneOf` (one
of the given values).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from .errors import DataError, shown


@dataclass(frozen=True)
class Obj:
    required: Mapping[str, Any] = field(default_factory=dict)
    optional: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Map:
    value: Any


@dataclass(frozen=True)
class List:
    item: Any


@dataclass(frozen=True)
class OneOf:
    values: tuple


_NAMES = {dict: "an object", list: "a list", str: "a string", int: "a whole number", float: "a number",
          bool: "true or false", type(None): "null"}


def _describe(schema: Any) -> str:
    if schema is None:
        return "null"
    if isinstance(schema, (Obj, Map)):
        return "an object"
    if isinstance(schema, List):
        return "a list"
    if isinstance(schema, OneOf):
        return "one of " + ", ".join(map(repr, schema.values))
    types = schema if isinstance(schema, tuple) else (schema,)
    if int in types and float in types:
        types = tuple(t for t in types if t is not int)
    return " or ".join(_NAMES.get(t, t.__name__) if t is not None else "null" for t in types)


def _is(value: Any, schema: Any) -> bool:
    types = schema if isinstance(schema, tuple) else (schema,)
    types = tuple(type(None) if t is None else t for t in types)
    if isinstance(value, bool) and bool not in types:
        return False
    if float in types and isinstance(value, int):
        return True
    return isinstance(value, types)


_TOP = "the top level"


def _problem(value: Any, schema: Any, where: str) -> str | None:
    """The first mismatch of ``value`` against ``schema`` as ``"<where> is <value>, expected <what>"``."""
    if isinstance(schema, OneOf):
        return None if any(value == v and type(value) is type(v) for v in schema.values) else \
            f"{where} is {shown(value, 40)}, expected {_describe(schema)}"
    if isinstance(schema, (Obj, Map)):
        if not isinstance(value, dict):
            return f"{where} is {shown(value, 40)}, expected an object"
        if isinstance(schema, Map):
            items = [(k, schema.value) for k in value]
        else:
            missing = [k for k in schema.required if k not in value]
            if missing:
                return f"{where} lacks the field {missing[0]!r}"
            items = [(k, s) for k, s in (*schema.required.items(), *schema.optional.items()) if k in value]
        for k, sub in items:
            found = _problem(value[k], sub, f"{where}.{k}" if where != _TOP else str(k))
            if found:
                return found
        return None
    if isinstance(schema, List):
        if not isinstance(value, list):
            return f"{where} is {shown(value, 40)}, expected a list"
        for i, item in enumerate(value):
            found = _problem(item, schema.item, f"{where}[{i}]")
            if found:
                return found
        return None
    return None if _is(value, schema) else f"{where} is {shown(value, 40)}, expected {_describe(schema)}"


def check_state(value: Any, schema: Any, path: str | Path, fix: str) -> Any:
    """``value`` (the parsed JSON of ``path``) when it matches ``schema``; else a one-line DataError naming the
    file, the first field that does not match and ``fix``."""
    found = _problem(value, schema, _TOP)
    if found:
        raise DataError(f"{path}: {found}; {fix}")
    return value


_NUMBER = (int, float)
_TEXT = (str, None)

#: One manifest entry (``RunDir.update_stage`` writes it; pdmcli/runner.py its fields).
MANIFEST_ENTRY = Obj(optional={
    "stage": str, "status": OneOf(("running", "done", "failed", "interrupted")), "hash": str, "config": dict,
    "params": dict, "inputs": Map(str), "outputs": (dict, None), "started": _TEXT, "ended": _TEXT,
    "seconds": (int, float, None), "pid": (int, None), "error": _TEXT,
    "extended": List(Obj(required={"key": str, "from": _NUMBER, "to": _NUMBER}, optional={"after": _TEXT}))})

#: ``RUN/manifest.json``.
MANIFEST = Obj(optional={"stages": Map(MANIFEST_ENTRY)})

#: ``RUN/data/index.json`` (pdmcli/data/preprocess.py writes it; docs/architecture.md "Preprocessed data").
DATA_INDEX = Obj(required={
    "objects": List(Obj(required={"uid": str, "category": str, "split": OneOf(("train", "test")), "order": int},
                        optional={"file": str}))},
    optional={"categories": List(str), "image_size": int, "val_fraction": (int, float, None), "dataset": str})


def check_data_index(index: Any, path: str | Path, fix: str) -> dict:
    """A data index checked against :data:`DATA_INDEX`, and each object's category one of ``categories``."""
    check_state(index, DATA_INDEX, path, fix)
    known = set(index.get("categories", ()))
    for i, row in enumerate(index["objects"]):
        if "categories" in index and row["category"] not in known:
            raise DataError(f"{path}: objects[{i}].category {shown(row['category'], 40)} is not one of its "
                            f"categories; {fix}")
    return index
