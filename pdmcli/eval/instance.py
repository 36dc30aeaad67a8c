"""Instance metrics: does a reconstruction follow *its* photo, or only its category?

Per category, over n test objects with reconstructions P_1..P_n and ground truths G_1..G_n, the cross matrix

    C[i, j] = CD(P_j, G_i)        (the ``pdm eval`` metric: both clouds mean-centred, CD x cd_scale)

puts each object's own score on the diagonal and what the other objects' reconstructions score against its
ground truth off it. From it:

* **identification**: the share of objects i with ``C[i, i] < C[i, j]`` for every j != i (its own
  reconstruction is strictly nearer to its ground truth than every other object's reconstruction; a tie is
  not an identification, so a method that predicts the same cloud for every object scores 0). Chance is 1/n;
* **own/other**: mean_i C[i, i] / mean_{i != j} C[i, j]. 1 when the reconstruction ignores the photo, lower
  the more it follows it.

The *between-instances* reference uses the ground truths themselves as predictions (G_j cut to the model's
point count, as the mean-shape row is): mean_{i != j} CD(G_j, G_i) says how far apart the objects of a category
are, i.e. what reconstructing the wrong object of the right category costs at best. The *nearest instance*,
mean_i min_{j != i} CD(G_j, G_i), is the bar for identification: a reconstruction that scores above it against
its own object is farther from it than the true shape of its nearest neighbour in the category, so a
reconstruction of that neighbour as good as its own would take the identification.

:func:`cross_cd` computes C with one k-d tree per cloud (scipy, float64); :func:`cross_cd_naive` is its twin
for tests (one :func:`pdmcli.eval.metrics.score_clouds_naive` per pair).
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Sequence

import numpy as np


class InstanceScores(NamedTuple):
    """Instance metrics of one category (see the module docstring). n: objects compared (at least 2)."""

    n: int
    identification: float
    chance: float
    own_cd: float
    other_cd: float
    ratio: float

    def to_record(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self._asdict().items()}


def _centred(points: np.ndarray, center: bool) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    return p - p.mean(axis=0, keepdims=True) if center else p


def cross_cd(preds: Sequence[np.ndarray], gts: Sequence[np.ndarray], *, center: bool = True,
             cd_scale: float = 1000.0) -> np.ndarray:
    """C (len(gts), len(preds)) with C[i, j] = CD(preds[j], gts[i]) x cd_scale; clouds (N_j, 3) / (M_i, 3).

    One k-d tree per cloud, each pair two queries: O((n + m) log) per pair instead of O(N M)."""
    from scipy.spatial import cKDTree

    P = [_centred(p, center) for p in preds]
    G = [_centred(g, center) for g in gts]
    tp = [cKDTree(p) for p in P]
    tg = [cKDTree(g) for g in G]
    out = np.empty((len(G), len(P)), dtype=np.float64)
    for i, g in enumerate(G):
        for j, p in enumerate(P):
            d_pg = tg[i].query(p, k=1)[0]
            d_gp = tp[j].query(g, k=1)[0]
            out[i, j] = cd_scale * (float(np.mean(d_pg ** 2)) + float(np.mean(d_gp ** 2)))
    return out


def cross_cd_naive(preds: Sequence[np.ndarray], gts: Sequence[np.ndarray], *, center: bool = True,
                   cd_scale: float = 1000.0) -> np.ndarray:
    """Twin of :func:`cross_cd`: the brute-force scorer of ``pdm eval`` on every pair."""
    from .metrics import score_clouds_naive

    return np.array([[score_clouds_naive(p, g, center=center, cd_scale=cd_scale).cd for p in preds]
                     for g in gts], dtype=np.float64)


def instance_scores(cross: np.ndarray) -> InstanceScores:
    """The metrics of a square cross matrix C (n, n), n >= 2 (module docstring)."""
    cross = np.asarray(cross, dtype=np.float64)
    if cross.ndim != 2 or cross.shape[0] != cross.shape[1] or cross.shape[0] < 2:
        raise ValueError(f"instance_scores: need a square (n, n) matrix with n >= 2, got {cross.shape}")
    n = cross.shape[0]
    own = np.diag(cross)
    off = ~np.eye(n, dtype=bool)
    others = np.where(off, cross, np.inf).min(axis=1)
    other_mean = float(cross[off].mean())
    return InstanceScores(n=n, identification=float((own < others).mean()), chance=1.0 / n,
                          own_cd=float(own.mean()), other_cd=other_mean,
                          ratio=float(own.mean() / other_mean) if other_mean > 0 else math.nan)


class BetweenInstances(NamedTuple):
    """How far apart the objects of one category are (module docstring): mean: mean_{i != j} CD(G_j, G_i);
    nearest: mean_i min_{j != i} CD(G_j, G_i); G_j cut to the model's point count."""

    mean: float
    nearest: float


def between_instances(gts: Sequence[np.ndarray], n_points: int | None, *, center: bool = True,
                      cd_scale: float = 1000.0) -> BetweenInstances:
    """The between-instances CDs of the ground truths ``gts`` (each (M_i, 3)), the predictions cut to
    ``n_points`` (None: kept whole); NaN for fewer than two objects."""
    from .baseline import points_like

    if len(gts) < 2:
        return BetweenInstances(math.nan, math.nan)
    cut = [points_like(g, n_points) for g in gts]
    c = cross_cd(cut, gts, center=center, cd_scale=cd_scale)
    off = ~np.eye(len(gts), dtype=bool)
    return BetweenInstances(float(c[off].mean()), float(np.where(off, c, np.inf).min(axis=1).mean()))


def pick_objects(uids_by_category: Mapping[str, Sequence[str]], max_per_category: int) -> dict[str, list[str]]:
    """The objects compared per category: the first ``max_per_category`` in the given order (the cross matrix
    costs n^2 pairs), categories with fewer than 2 left out."""
    return {c: list(u)[:max_per_category] for c, u in sorted(uids_by_category.items()) if len(u) >= 2}


def summarize_instances(per_category: Mapping[str, InstanceScores],
                        between: Mapping[str, float] | None = None,
                        nearest: Mapping[str, float] | None = None) -> dict:
    """The ``instance`` section of a metrics.json: per category the scores (and the between-instances and
    nearest-instance CDs), and their unweighted means over categories (``class_mean``)."""
    between, nearest = dict(between or {}), dict(nearest or {})
    cats = {c: {**s.to_record(), "between_cd": _finite(between.get(c)), "nearest_cd": _finite(nearest.get(c))}
            for c, s in per_category.items()}
    if not per_category:
        return {"per_category": {}, "class_mean": None}

    def mean(key: str) -> float | None:
        vals = [getattr(s, key) for s in per_category.values() if math.isfinite(getattr(s, key))]
        return float(np.mean(vals)) if vals else None

    def ref_mean(values: Mapping[str, float]) -> float | None:
        v = [x for x in (values.get(c) for c in per_category) if x is not None and math.isfinite(x)]
        return float(np.mean(v)) if v else None

    return {"per_category": cats,
            "class_mean": {"n": int(sum(s.n for s in per_category.values())),
                           "identification": mean("identification"), "chance": mean("chance"),
                           "own_cd": mean("own_cd"), "other_cd": mean("other_cd"), "ratio": mean("ratio"),
                           "between_cd": ref_mean(between), "nearest_cd": ref_mean(nearest)}}


def _finite(v: float | None) -> float | None:
    return float(v) if v is not None and math.isfinite(v) else None
