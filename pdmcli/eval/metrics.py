"""Per-object reconstruction metrics in the reference convention (docs/design.md §5), and their averages.

For a predicted cloud P (N,3) and a ground-truth cloud G (M,3), both mean-centred (each by its own mean):

* ``d_P(p) = min_g ||p - g||^2`` and ``d_G(g) = min_p ||g - p||^2`` (squared Euclidean distances);
* ``CD = cd_scale * (mean_p d_P + mean_g d_G)`` with ``cd_scale = 1000``;
* precision = share of p with ``d_P(p) < threshold``, recall = share of g with ``d_G(g) < threshold``
  (the threshold applies to the *squared* distance, 0.01 in the reference), ``F1 = 2PR / (P + R)`` (0 when
  P + R = 0).

Scores are averaged over objects, per category and overall. A cloud that cannot be scored (NaN/inf
coordinates, too few points, a wrong shape, an unreadable file) is reported as a failed :class:`ObjectScore`
with the reason; it is left out of the means and counted in ``n_failed``, never crashes a run.

:func:`score_clouds` computes both through :func:`pdmcli.ops.chamfer_and_f_score` (one NN query per direction
gives CD and F1), in float64 after centring; :func:`score_clouds_naive` is its twin for tests: a brute-force numpy
NN search, then the same :func:`pdmcli.ops.metrics_from_nn`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Iterable, NamedTuple, Sequence

import numpy as np

if TYPE_CHECKING:  # torch is imported only when a cloud is scored
    from ..ops.chamfer import CloudMetrics

#: status of a scored object; anything else is the reason it was not scored.
OK = "ok"


class CloudScore(NamedTuple):
    """Scores of one (prediction, ground truth) pair. cd is already multiplied by ``cd_scale``."""

    cd: float
    f1: float
    precision: float
    recall: float



def _json_record(obj: Any) -> dict:
    """``asdict(obj)`` with non-finite metric values (cd, f1, precision, recall) as None: JSON has no NaN."""
    rec = asdict(obj)
    for key in ("cd", "f1", "precision", "recall"):
        if not math.isfinite(rec[key]):
            rec[key] = None
    return rec

@dataclass
class ObjectScore:
    """One row of ``per_object.csv``. Failed objects have NaN scores and ``status`` = the reason."""

    uid: str
    category: str
    cd: float = math.nan
    f1: float = math.nan
    precision: float = math.nan
    recall: float = math.nan
    n_pred: int = 0
    n_gt: int = 0
    status: str = OK

    @property
    def ok(self) -> bool:
        return self.status == OK

    def to_record(self) -> dict:
        """A JSON-able dict (NaN becomes None, since JSON has no NaN)."""
        return _json_record(self)

    @staticmethod
    def from_record(rec: dict) -> "ObjectScore":
        vals = {k: (math.nan if rec.get(k) is None else float(rec[k])) for k in ("cd", "f1", "precision", "recall")}
        return ObjectScore(uid=str(rec["uid"]), category=str(rec["category"]), n_pred=int(rec.get("n_pred", 0)),
                           n_gt=int(rec.get("n_gt", 0)), status=str(rec.get("status", OK)), **vals)


def cloud_problem(points: np.ndarray, *, min_points: int = 1) -> str | None:
    """Why ``points`` cannot be scored, or None when it can. Expects (N, 3)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[-1] != 3:
        return f"shape {tuple(points.shape)}, expected (N, 3)"
    if not np.issubdtype(points.dtype, np.number):
        return f"dtype {points.dtype} is not numeric"
    bad = int((~np.isfinite(points).all(axis=1)).sum())
    if bad:
        return f"{bad} of {points.shape[0]} points are NaN/inf"
    if points.shape[0] < min_points:
        return f"{points.shape[0]} points, fewer than min_points={min_points}"
    return None


def _prepare(points: np.ndarray, center: bool) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    return p - p.mean(axis=0, keepdims=True) if center else p


def _cloud_score(m: CloudMetrics, cd_scale: float) -> CloudScore:
    """The one pair of a :class:`pdmcli.ops.CloudMetrics` (float64, batch of 1) as a CloudScore, CD x cd_scale."""
    return CloudScore(cd_scale * float(m.chamfer[0]), float(m.f[0]), float(m.precision[0]), float(m.recall[0]))


def _check_pair(pred: np.ndarray, gt: np.ndarray, threshold: float, cd_scale: float) -> None:
    for name, pts in (("pred", pred), ("gt", gt)):
        problem = cloud_problem(pts)
        if problem is not None:
            raise ValueError(f"{name}: {problem}")
    if not threshold > 0 or not cd_scale > 0:
        raise ValueError(f"threshold and cd_scale must be > 0, got {threshold}, {cd_scale}")


def score_clouds(pred: np.ndarray, gt: np.ndarray, *, threshold: float = 0.01, center: bool = True,
                 cd_scale: float = 1000.0, backend: str = "auto") -> CloudScore:
    """CD (x cd_scale) and F1 of pred (N,3) against gt (M,3). Raises ValueError on unscorable input (use
    :func:`score_object` to get a failed row instead)."""
    _check_pair(pred, gt, threshold, cd_scale)
    import torch

    from ..ops.chamfer import chamfer_and_f_score

    # Clouds live on the CPU here, where the k-d tree is the fast exact path ("auto"). Centred here in float64
    # (numpy), so the op gets the clouds as the metric convention defines them and does not centre again.
    m = chamfer_and_f_score(torch.from_numpy(_prepare(pred, center))[None],
                            torch.from_numpy(_prepare(gt, center))[None], threshold,
                            backend="kdtree" if backend == "auto" else backend)
    return _cloud_score(m, cd_scale)


def _brute_sqdist(x: np.ndarray, y: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """min_j ||x_i - y_j||^2 for every i, from explicit differences (no expansion tricks)."""
    out = np.empty(x.shape[0], dtype=np.float64)
    for s in range(0, x.shape[0], chunk):
        diff = x[s:s + chunk, None, :] - y[None, :, :]
        out[s:s + chunk] = (diff * diff).sum(-1).min(axis=1)
    return out


def score_clouds_naive(pred: np.ndarray, gt: np.ndarray, *, threshold: float = 0.01, center: bool = True,
                       cd_scale: float = 1000.0) -> CloudScore:
    """Brute-force twin of :func:`score_clouds` (O(N M) memory per chunk); for tests and small clouds."""
    import torch

    from ..ops.chamfer import NNDists, metrics_from_nn

    _check_pair(pred, gt, threshold, cd_scale)
    p, g = _prepare(pred, center), _prepare(gt, center)
    # Only the NN search is naive; CD / F1 from the distances is the op's one formula.
    nn = NNDists(torch.from_numpy(_brute_sqdist(p, g))[None], torch.from_numpy(_brute_sqdist(g, p))[None])
    return _cloud_score(metrics_from_nn(nn, threshold), cd_scale)


def score_object(uid: str, category: str, pred: np.ndarray | None, gt: np.ndarray | None, *,
                 threshold: float = 0.01, center: bool = True, cd_scale: float = 1000.0, backend: str = "auto",
                 min_points: int = 1, problem: str | None = None) -> ObjectScore:
    """Score one object, or return a failed row naming the reason (a missing cloud is ``None``; ``problem``
    lets the caller pass a reason found earlier, e.g. an unreadable file)."""
    n_pred = int(np.asarray(pred).shape[0]) if pred is not None and np.ndim(pred) >= 1 else 0
    n_gt = int(np.asarray(gt).shape[0]) if gt is not None and np.ndim(gt) >= 1 else 0
    row = ObjectScore(uid=uid, category=category, n_pred=n_pred, n_gt=n_gt)
    if problem is None:
        if pred is None:
            problem = "prediction missing"
        elif gt is None:
            problem = "ground truth missing"
        else:
            p_pred = cloud_problem(pred, min_points=min_points)
            p_gt = cloud_problem(gt, min_points=min_points)
            problem = (f"prediction: {p_pred}" if p_pred else None) or (f"ground truth: {p_gt}" if p_gt else None)
    if problem is not None:
        row.status = problem
        return row
    s = score_clouds(pred, gt, threshold=threshold, center=center, cd_scale=cd_scale, backend=backend)
    row.cd, row.f1, row.precision, row.recall = s.cd, s.f1, s.precision, s.recall
    return row


@dataclass
class GroupSummary:
    """Means over the scored objects of one group (a category, or all objects)."""

    n: int
    n_failed: int
    cd: float
    f1: float
    precision: float
    recall: float

    def to_record(self) -> dict:
        """A JSON-able dict (NaN becomes None, since JSON has no NaN)."""
        return _json_record(self)


def summarize_group(rows: Sequence[ObjectScore]) -> GroupSummary:
    ok = [r for r in rows if r.ok]

    def mean(key: str) -> float:
        return float(np.mean([getattr(r, key) for r in ok])) if ok else math.nan

    return GroupSummary(n=len(ok), n_failed=len(rows) - len(ok), cd=mean("cd"), f1=mean("f1"),
                        precision=mean("precision"), recall=mean("recall"))


class Summary(NamedTuple):
    """per_category: category -> GroupSummary (sorted by name). overall: the mean over all scored objects.
    class_mean: the unweighted mean of the category means (each category counts once, as in the paper's
    per-category tables)."""

    per_category: dict[str, GroupSummary]
    overall: GroupSummary
    class_mean: GroupSummary


def summarize(rows: Iterable[ObjectScore]) -> Summary:
    """Average object scores per category and overall."""
    rows = list(rows)
    cats = sorted({r.category for r in rows})
    per_cat = {c: summarize_group([r for r in rows if r.category == c]) for c in cats}
    overall = summarize_group(rows)
    scored = [g for g in per_cat.values() if g.n > 0]

    def cmean(key: str) -> float:
        return float(np.mean([getattr(g, key) for g in scored])) if scored else math.nan

    class_mean = GroupSummary(n=overall.n, n_failed=overall.n_failed, cd=cmean("cd"), f1=cmean("f1"),
                              precision=cmean("precision"), recall=cmean("recall"))
    return Summary(per_cat, overall, class_mean)


def summary_to_record(summary: Summary) -> dict:
    """JSON-able form of a :class:`Summary`."""
    return {"per_category": {c: g.to_record() for c, g in summary.per_category.items()},
            "mean": summary.overall.to_record(), "class_mean": summary.class_mean.to_record()}
