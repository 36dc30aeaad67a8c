"""The reference rows of the results table: the "mean shape" baseline (one fixed training shape per category,
predicted for every test object) and "chance" (a random training shape of any category).

Point clouds are unordered, so an index-wise average of training clouds is meaningless. The baseline is the
category's *medoid*: among (at most ``max_shapes``) training clouds of the category, the one whose summed
Chamfer distance to all the others is smallest. It is what a model that ignores the image can do at best
with a single answer per category, so a reconstruction model must beat it to show it uses the input ("better
than chance").

Choice of the candidates: the first ``max_shapes`` training objects of the category in the dataset's fixed
``order``, taken from exactly the subset the split's model was trained on (the subsets are prefixes of that
order). Several views of one shape (the same ``object`` in the data index) are counted once.
To keep the O(K^2) pairwise search cheap, each candidate is subsampled to ``n_points`` points (a fixed, seeded
subset) while choosing.

Both are scored with as many points as the model's sample of the same object (:func:`points_like`, a fixed
seeded subset): a 4096-point medoid against a 512-point sample would win on density alone (a random 512-point
subset of a ground-truth cloud is itself far from the full cloud: docs/results.md, its conventions).

Chance (:func:`chance_score`): the expected score of predicting one training shape drawn uniformly from all
categories' candidates, i.e. the mean of the scores of every candidate — what a model that learned nothing
about the input or even the category would score.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Sequence

import numpy as np

from .metrics import ObjectScore, score_clouds, score_object


class Medoid(NamedTuple):
    """The baseline shape of one category: ``uid`` of the training object, its ``points`` (N,3), and the
    number of candidate shapes it was chosen among."""

    uid: str
    points: np.ndarray
    n_candidates: int


def pairwise_chamfer(clouds: Sequence[np.ndarray], *, center: bool = True, backend: str = "auto") -> np.ndarray:
    """(K, K) symmetric matrix of CD (x1000) between every pair of clouds (each (N_i, 3)); zero diagonal."""
    k = len(clouds)
    out = np.zeros((k, k), dtype=np.float64)
    for i in range(k):
        for j in range(i + 1, k):
            out[i, j] = out[j, i] = score_clouds(clouds[i], clouds[j], center=center, backend=backend).cd
    return out


def medoid_index(distances: np.ndarray) -> int:
    """Index of the row with the smallest sum (ties: the first). distances: (K, K)."""
    if distances.ndim != 2 or distances.shape[0] != distances.shape[1] or distances.shape[0] == 0:
        raise ValueError(f"distances must be a non-empty square matrix, got {distances.shape}")
    return int(np.argmin(distances.sum(axis=1)))


def _subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if points.shape[0] <= n:
        return points
    return points[np.sort(rng.choice(points.shape[0], size=n, replace=False))]


def points_like(points: np.ndarray, n: int | None, seed: int = 0) -> np.ndarray:
    """``points`` (M, 3) cut to a fixed seeded subset of ``n`` points (all of them when n is None or >= M)."""
    if n is None or n <= 0:
        return points
    return _subsample(points, int(n), np.random.default_rng(seed))


def chance_score(uid: str, category: str, candidates: Sequence[np.ndarray], gt: np.ndarray | None,
                 **score_kw) -> ObjectScore:
    """Mean score over ``candidates`` (each (M_i, 3), already cut with :func:`points_like`) as predictions for
    ``gt``; a failed row when any candidate cannot be scored. score_kw: as
    :func:`pdmcli.eval.metrics.score_object`."""
    rows = [score_object(uid, category, c, gt, **score_kw) for c in candidates]
    if not rows:
        return ObjectScore(uid=uid, category=category, status="no training shapes")
    bad = next((r for r in rows if not r.ok), None)
    if bad is not None:
        return bad
    mean = {k: float(np.mean([getattr(r, k) for r in rows])) for k in ("cd", "f1", "precision", "recall")}
    return ObjectScore(uid=uid, category=category, n_pred=rows[0].n_pred, n_gt=rows[0].n_gt, **mean)


def category_medoids(candidates: Mapping[str, Sequence[tuple[str, np.ndarray]]], *, max_shapes: int = 64,
                     n_points: int = 1024, center: bool = True, backend: str = "auto",
                     seed: int = 0) -> dict[str, Medoid]:
    """Medoid of each category.

    candidates: category -> [(uid, points (N,3)), ...] in the fixed training order; only the first
    ``max_shapes`` of each are considered.
    """
    out: dict[str, Medoid] = {}
    for category in sorted(candidates):
        items = list(candidates[category])[:max_shapes]
        if not items:
            continue
        rng = np.random.default_rng(seed)
        small = [_subsample(np.asarray(p, dtype=np.float64), n_points, rng) for _, p in items]
        best = medoid_index(pairwise_chamfer(small, center=center, backend=backend)) if len(items) > 1 else 0
        out[category] = Medoid(items[best][0], np.asarray(items[best][1], dtype=np.float32), len(items))
    return out


def training_candidates(index: Mapping, load_points, *, fraction: float = 1.0,
                        max_shapes: int = 64) -> dict[str, list[tuple[str, np.ndarray]]]:
    """The candidate training shapes of each category from a ``RUN/data/index.json`` mapping.

    fraction: the training subset of the run (0.1 for ``10pct``): exactly the objects the model of that split
    trains on (:func:`pdmcli.data.dataset.select_rows`: the reference's subset of a category, or the first
    ceil(fraction * n) objects in ``order``, the data's validation objects left out), so the baseline never
    sees a shape the model was not
    trained on, nor misses one it was. load_points: ``entry -> (N,3) array`` (reads ``objects/<uid>.npz``);
    called only for the chosen candidates. Views of one shape count once: entries sharing the index's
    ``object`` (what ``pdm preprocess`` writes; each view of an R2N2 object has its own ``source_id``), or,
    in an index without it, the same ``source_id``.
    """
    from ..data.dataset import select_rows

    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    by_cat: dict[str, list[Mapping]] = {}
    for e in select_rows(dict(index), "train", fraction, None):
        by_cat.setdefault(str(e["category"]), []).append(e)
    per_cat: dict[str, list[tuple[str, np.ndarray]]] = {}
    seen: set[tuple[str, str]] = set()
    for cat, entries in sorted(by_cat.items()):
        entries.sort(key=lambda e: (int(e.get("order", 0)), str(e.get("uid"))))
        lst = per_cat.setdefault(cat, [])
        for entry in entries:
            if len(lst) >= max_shapes:
                break
            key = (cat, str(entry.get("object") or entry.get("source_id", entry["uid"])))
            if key in seen:
                continue
            seen.add(key)
            lst.append((str(entry["uid"]), load_points(entry)))
    return per_cat
