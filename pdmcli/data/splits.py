"""Train/test splits, the sizes and the fixed order of the ``Npct`` subsets (their names: :func:`pdmcli.rundir.parse_fraction`),
and the names derived from dataset paths."""

from __future__ import annotations

import math
import re
from typing import Sequence, TypeVar


T = TypeVar("T")

_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def split_head_tail(items: Sequence[T], train_fraction: float) -> tuple[list[T], list[T]]:
    """The reference split rule: the first ``floor(n * train_fraction)`` items train, the rest test.

    Used per category, in json order (Pix3D) or sorted id order (R2N2 without a split file). ``floor`` as in the
    reference (``int(len * 0.8)``), so the published test-set sizes are reproduced.
    """
    if not 0.0 <= train_fraction < 1.0:
        raise ValueError(f"train_fraction must be in [0, 1), got {train_fraction}")
    n_train = int(len(items) * train_fraction)
    return list(items[:n_train]), list(items[n_train:])


def subset_count(n: int, fraction: float) -> int:
    """How many of ``n`` ordered training objects the subset ``fraction`` takes: ceil(n * fraction), at least 1
    (when n >= 1), at most n. The rounding guards against 0.1 * 30 = 3.0000000000000004 -> 4."""
    if n <= 0:
        return 0
    k = math.ceil(round(n * fraction, 9))
    return max(1, min(n, k))


def reference_subset_count(listed: int, fraction: float) -> int:
    """How many positions of a category's listed training entries the subset ``fraction`` takes: the
    reference's ``int(len(ids) * ratio)`` (floor, the same float product, in the split's own order, counted
    *before* the entries without ground truth are dropped), but at least 1 where the list is not empty (the
    reference would build an empty dataset)."""
    if listed <= 0:
        return 0
    return max(1, min(listed, int(listed * fraction)))


def safe_name(text: str) -> str:
    """A file-name-safe version of a dataset path or id: runs of other characters become ``_``."""
    out = _UNSAFE.sub("_", text).strip("._")
    return out or "_"
