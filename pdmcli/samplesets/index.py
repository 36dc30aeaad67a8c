"""The sample index: ``RUN/<split>/samples/<NAME>/index.json``, the list of one sample set's clouds.

``pdm sample`` writes it (:func:`write_sample_index`, atomically, after every batch); ``pdm eval``,
``pdm visualize`` and the efficiency report read it (:func:`read_sample_index`). Its shape::

    {"name", "split", "sampler", "steps", "fusion", "dws", "dws_schedule", "checkpoint", "prior_checkpoint",
     "settings", "batch_size", "device", "peak_memory_bytes", "memory_kind",      <- the header
     "objects": [{"uid", "category", "seed", "sampler", "steps", "nfe", "seconds", "file"}, ...]}

``seconds`` is the wall time of the object's batch divided by the batch size; ``file`` is the cloud's path
relative to the set's folder. Only ``objects`` and each row's ``uid`` are required (indexes of older versions
and ones written by hand carry less); ``file`` defaults to ``<uid>.ply``. A field of the wrong type, a
``file`` leaving the set's folder or a uid listed twice is a one-line :class:`~pdmcli.errors.DataError` naming
the file.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Mapping

from ..errors import DataError, UserError, option
from ..atomic import write_json


@dataclass(frozen=True)
class SampleRow:
    """One sampled cloud. file: relative to the set's folder."""

    uid: str
    file: str
    category: str | None = None
    seed: int | None = None
    sampler: str | None = None
    steps: int | None = None
    nfe: int | None = None
    seconds: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {"uid": self.uid, "category": self.category, "seed": self.seed, "sampler": self.sampler,
                "steps": self.steps, "nfe": self.nfe, "seconds": self.seconds, "file": self.file}


@dataclass
class SampleIndex:
    """A read (or to be written) sample index. path: the index.json; rows in file order."""

    path: Path
    rows: list[SampleRow]
    header: dict[str, Any] = field(default_factory=dict)

    @property
    def dir(self) -> Path:
        """The set's folder, which the rows' ``file`` fields are relative to."""
        return self.path.parent

    def cloud_path(self, row: SampleRow) -> Path:
        return self.dir / row.file

    @property
    def dws(self) -> bool:
        return self.fusion == "dws"

    @property
    def fusion(self) -> str:
        """The fusion the set was sampled with: ``dws``, ``bdm`` or ``none`` (an index written before
        ``fusion`` existed: ``dws`` when its ``dws`` field is true)."""
        return str(self.header.get("fusion") or ("dws" if self.header.get("dws") else "none"))

    @property
    def uses_prior(self) -> bool:
        """Whether a prior was fused in (DWS or BDM)."""
        return self.fusion != "none"

    def get(self, key: str, default: Any = None) -> Any:
        """A header field."""
        return self.header.get(key, default)


# Type checks of the fields a reader relies on: (test, what the message says is expected).
_INT = (lambda v: isinstance(v, int) and not isinstance(v, bool), "an integer")
_NUM = (lambda v: isinstance(v, (int, float)) and not isinstance(v, bool), "a number")
_STR = (lambda v: isinstance(v, str), "a string")
_BOOL = (lambda v: isinstance(v, bool), "true or false")
_DICT = (lambda v: isinstance(v, dict), "an object")
_ROW_FIELDS = {"category": _STR, "seed": _INT, "sampler": _STR, "steps": _INT, "nfe": _INT, "seconds": _NUM}
_HEADER_FIELDS = {"name": _STR, "split": _STR, "sampler": _STR, "steps": _INT, "dws": _BOOL,
                  "fusion": _STR, "dws_schedule": _STR, "checkpoint": _STR, "prior_checkpoint": _STR, "settings": _DICT,
                  "batch_size": _INT, "device": _STR, "peak_memory_bytes": _INT, "memory_kind": _STR}


def _bad(path: Path | None, where: str, value: Any, expected: str, fix: str) -> DataError:
    shown = repr(value)
    shown = shown if len(shown) <= 40 else shown[:37] + "..."
    return DataError(f"sample index {path or '(in memory)'}: {where} is {shown}, expected {expected}; {fix}")


def parse_sample_index(data: Any, path: Path | None = None, *, fix: str = f"resample this set with {option('force')}"
                       ) -> SampleIndex:
    """A :class:`SampleIndex` from the parsed JSON ``data``, validated (see the module doc)."""
    if not isinstance(data, Mapping):
        raise _bad(path, "the top level", type(data).__name__, 'an object with "objects"', fix)
    objects = data.get("objects")
    if not isinstance(objects, list):
        raise _bad(path, '"objects"', objects, "a list of samples", fix)
    header = {k: v for k, v in data.items() if k != "objects"}
    for key, (ok, expected) in _HEADER_FIELDS.items():
        if header.get(key) is not None and not ok(header[key]):
            raise _bad(path, f'"{key}"', header[key], expected, fix)
    rows, seen = [], set()
    for i, obj in enumerate(objects):
        where = f"objects[{i}]"
        if not isinstance(obj, Mapping):
            raise _bad(path, where, obj, "an object", fix)
        uid = obj.get("uid")
        if not isinstance(uid, str) or not uid:
            raise _bad(path, f"{where}.uid", uid, "a non-empty string", fix)
        if uid in seen:
            raise DataError(f"sample index {path or '(in memory)'}: {where} lists uid {uid!r} a second time; {fix}")
        seen.add(uid)
        for key, (ok, expected) in _ROW_FIELDS.items():
            if obj.get(key) is not None and not ok(obj[key]):
                raise _bad(path, f"{where}.{key}", obj[key], expected, fix)
        file = obj.get("file")
        if file is None:
            file = f"{uid}.ply"
        # The cloud lives in the set's folder: no absolute path, no "..", no folder of its own.
        if not isinstance(file, str) or not file or len(PurePosixPath(file).parts) != 1 or file in (".", ".."):
            raise _bad(path, f"{where}.file", file, "a file name in the set's folder", fix)
        rows.append(SampleRow(uid=uid, file=file, **{k: obj.get(k) for k in _ROW_FIELDS}))
    return SampleIndex(Path(path) if path is not None else Path("index.json"), rows, header)


def read_sample_index(path: Path, *, fix: str) -> SampleIndex:
    """The index ``path``, validated. DataError (one line naming the file, ending with ``fix``) when it is
    missing, not JSON, or has a wrong field."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"sample index {path} not found; {fix}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, OSError):
        raise DataError(f"sample index {path} is not valid JSON; {fix}") from None
    return parse_sample_index(data, path, fix=fix)


def write_sample_index(path: Path, header: Mapping[str, Any], rows: Iterable[SampleRow]) -> None:
    """Write the index ``path`` atomically: ``header`` fields, then ``objects`` (the rows in the given order)."""

    if "objects" in header:
        raise ValueError("the header must not hold 'objects'")
    write_json(path, {**header, "objects": [r.to_json() for r in rows]})


def count_samples(index_path: Path) -> int | None:
    """The number of samples the set lists (for a progress bar), None when its index can't be read (the reader
    of the set then says why)."""
    try:
        return len(read_sample_index(index_path, fix="").rows)
    except UserError:
        return None
