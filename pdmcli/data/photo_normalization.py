"""The normalisation a photo gets: the one the preprocessed data applies to a test object of its category.

A model predicts points in normalised units, ``p_n = (p - mean) / scale``, and sees them through the camera with
that normalisation folded in, so a photo must be given the (mean, scale) its object would have had in the data.
Those are per category (and per split) for R2N2 (``scope: split``: each category's split normalised by its own
mean and std) and per shape for Pix3D (``scope: shape``). A photo of category C therefore takes the statistics
the data gave C's test objects (``pdm sample`` sees exactly those), and a photo of unknown category the
*typical* statistics: the mean over the categories' values.

    norm = photo_normalization(RUN / "data")   # {"mean": [3], "scale", "categories": {name: {...}},
                                               #  "splits": {name: {split: {...}}}, "scope"} or None
    pick(norm, "chair")                        # {"mean": [3], "scale"} for a chair, the typical one for None

The same dictionary is what ``pdm train`` stores in a checkpoint (its ``normalization`` field), so a checkpoint
alone normalises a photo as its run does.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping

#: How many records per category are read to find a typical per-shape normalisation (scope ``shape``).
SHAPE_SAMPLES = 32


def _entry(mean: Any, scale: Any) -> dict[str, Any]:
    return {"mean": [float(v) for v in mean], "scale": float(scale)}


def _typical(entries: list[dict[str, Any]]) -> dict[str, Any]:
    """The mean over the categories' (mean, scale): a photo of unknown category sits between them."""
    n = len(entries)
    return _entry([sum(e["mean"][k] for e in entries) / n for k in range(3)], sum(e["scale"] for e in entries) / n)


def photo_normalization(data_dir: str | Path) -> dict[str, Any] | None:
    """The normalisation of photos for the preprocessed data in ``data_dir`` (module docstring), or None when
    the folder has no readable datacard / index (an older or foreign folder: the caller keeps its fallback).

    scope ``split``: per category the test split's statistics exactly as preprocessing used them (float64 from
    ``datacard.json``; the training split's where a category has no test objects), and ``splits`` with every
    (category, split) pair. scope ``shape``: per category the median over up to :data:`SHAPE_SAMPLES` of its
    records (each object has its own; a photo's is unknown, the median is a typical one)."""
    from ..rundir import DataDir

    dd = DataDir(Path(data_dir))
    try:
        card = json.loads(dd.datacard_json.read_text(encoding="utf-8"))
        index = json.loads(dd.index_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    norm = card.get("normalization") if isinstance(card, dict) else None
    if not isinstance(norm, dict) or not isinstance(index, dict):
        return None
    try:
        if norm.get("scope") == "split":
            splits = {c: {s: _entry(v["mean"], v["scale"]) for s, v in by.items()}
                      for c, by in norm["per_split"].items()}
            cats = {c: by.get("test") or by["train"] for c, by in splits.items()}
            out = {"scope": "split", "categories": cats, "splits": splits}
        else:
            cats = _shape_medians(dd, index.get("objects") or [])
            out = {"scope": str(norm.get("scope")), "categories": cats}
    except (KeyError, TypeError, ValueError):
        return None
    if not cats or not all(_finite(e) for e in cats.values()):
        return None
    return {**_typical(list(cats.values())), **out}


def _shape_medians(dd: Any, rows: list[Any]) -> dict[str, dict[str, Any]]:
    import numpy as np

    from .records import RecordError, read_record

    by_cat: dict[str, list[tuple[np.ndarray, float]]] = {}
    for row in rows:
        if not isinstance(row, dict) or len(by_cat.get(row.get("category"), ())) >= SHAPE_SAMPLES:
            continue
        try:
            z = read_record(dd.entry_path(row), ("norm_mean", "norm_scale"))
        except (RecordError, KeyError, TypeError):
            continue
        by_cat.setdefault(str(row["category"]), []).append((np.asarray(z["norm_mean"], np.float64),
                                                           float(z["norm_scale"])))
    return {c: _entry(np.median(np.stack([m for m, _ in v]), axis=0), float(np.median([s for _, s in v])))
            for c, v in sorted(by_cat.items())}


def _finite(e: Mapping[str, Any]) -> bool:
    try:
        return (len(e["mean"]) == 3 and all(math.isfinite(float(v)) for v in e["mean"])
                and math.isfinite(float(e["scale"])) and float(e["scale"]) > 0)
    except (KeyError, TypeError, ValueError):
        return False


def check_normalization(norm: Any) -> bool:
    """Whether ``norm`` (a checkpoint's ``normalization`` field) is well formed: a finite mean (3 numbers) and a
    positive scale, and, when present, ``categories`` (and ``splits``) mapping names to the same."""
    if not isinstance(norm, Mapping) or not _finite(norm):
        return False
    cats = norm.get("categories")
    if cats is not None and not (isinstance(cats, Mapping) and all(isinstance(k, str) and _finite(v)
                                                                    for k, v in cats.items())):
        return False
    splits = norm.get("splits")
    return splits is None or (isinstance(splits, Mapping) and all(
        isinstance(by, Mapping) and all(_finite(v) for v in by.values()) for by in splits.values()))


def pick(norm: Mapping[str, Any] | None, category: str | None = None, split: str | None = None
         ) -> dict[str, Any]:
    """``{"mean": [3], "scale"}`` for a photo of ``category`` (None: unknown) from :func:`photo_normalization`'s
    dictionary (or a checkpoint's older single-valued one): the (category, split) pair when ``split`` is given
    and recorded, else the category's, else the typical one; the identity for ``norm`` None."""
    if norm is None:
        return {"mean": [0.0, 0.0, 0.0], "scale": 1.0}
    if category is not None:
        by = (norm.get("splits") or {}).get(category) or {}
        if split is not None and split in by:
            return _entry(by[split]["mean"], by[split]["scale"])
        cats = norm.get("categories") or {}
        if category in cats:
            return _entry(cats[category]["mean"], cats[category]["scale"])
    return _entry(norm["mean"], norm["scale"])
