"""Train/test splits, the fixed order of the ``Npct`` subsets, and the names derived from dataset paths."""

from __future__ import annotations

import math
import re
from typing import Sequence, TypeVar

from ..errors import UserError

T = TypeVar("T")

_FRACTION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*pct\s*$")
_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def split_head_tail(items: Sequence[T], train_fraction: float) -> tuple[list[T], list[T]]:
    """The reference split rule: the first ``floor(n * train_fraction)`` items train, the rest test.

    Used per category, in json order (Pix3D) or sorted id order (R2N2 without a split file). ``floor`` as in the
    reference (``int(len * 0.8)``), so the published test-set sizes are reproduced.
    """
    if not 0.0 < train_fraction < 1.0:
        raise ValueError(f"train_fraction must be in (0, 1), got {train_fraction}")
    n_train = int(len(items) * train_fraction)
    return list(items[:n_train]), list(items[n_train:])


def parse_fraction(text: str | float, option: str | None = None) -> float:
    """``"10pct"`` -> 0.1 (also ``"2.5pct"``; a float in (0, 1] passes through). UserError for anything else,
    e.g. ``"150pct"``, ``"0pct"``, ``"abc"``, ``"10PCT"`` or ``"1e1pct"``.

    The one rule for a training fraction (``--split``, the dataset subsets, a run's split folders): decimal digits,
    an optional decimal part, then lower-case ``pct``; blanks around the number are ignored. Split names are also
    folder names, so no other spellings (case, exponents, signs) are accepted. ``option`` names the option the
    text came from in the error (e.g. ``"--split"``); without it the error says ``fraction``.
    """
    what = f"{option} {text!r}" if option else f"fraction {text!r}"
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
        if 0.0 < value <= 1.0:
            return value
        raise UserError(f"{what}: must be in (0, 1] or written like '10pct'")
    m = _FRACTION.match(str(text))
    if not m:
        raise UserError(f"{what}: not understood; write it like '10pct', '50pct' or '100pct'")
    value = float(m.group(1)) / 100.0
    if not 0.0 < value <= 1.0:
        raise UserError(f"{what}: must be between 0pct (exclusive) and 100pct")
    return value


def subset_count(n: int, fraction: float) -> int:
    """How many of ``n`` ordered training objects the subset ``fraction`` takes: ceil(n * fraction), at least 1
    (when n >= 1), at most n. The rounding guards against 0.1 * 30 = 3.0000000000000004 -> 4."""
    if n <= 0:
        return 0
    k = math.ceil(round(n * fraction, 9))
    return max(1, min(n, k))


def safe_name(text: str) -> str:
    """A file-name-safe version of a dataset path or id: runs of other characters become ``_``."""
    out = _UNSAFE.sub("_", text).strip("._")
    return out or "_"
