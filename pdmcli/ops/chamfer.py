"""Chamfer distance and F-score between point clouds, in the reference convention (docs/design.md §5).

Convention (so numbers compare with the published tables):

* ``nn_sqdist``: for every point, the *squared* Euclidean distance to its nearest neighbour in the other cloud.
* ``chamfer_distance = mean_x min_y |x - y|^2 + mean_y min_x |y - x|^2`` (squared distances, mean per
  direction, the two directions summed). The tables report ``1000 x`` this value; that scaling belongs to the
  reporting code (``pdmcli.eval``), not to this function.
* ``f_score``: precision = share of predicted points (``x``) whose squared NN distance to the ground truth
  (``y``) is ``< threshold`` (0.01, applied to the *squared* distance as the reference does), recall the same
  from ``y`` to ``x``, ``F = 2PR / (P + R)`` (0 when both are 0).
* docs/design.md §5 mean-centres both clouds before scoring. The functions here take ``center=False`` by default (a
  plain metric); the evaluation code should call ``chamfer_and_f_score(pred, gt, center=True,
  backend="kdtree")`` on CPU (or ``backend="torch"`` on a GPU) and multiply ``chamfer`` by 1000 when reporting.

Backends: ``"torch"`` runs on any device, chunked over x so memory stays bounded, and is differentiable (the
nearest neighbour is searched with the matrix-product formula without autograd, then the chosen pair's distance
is recomputed by differences, which is exact and carries the gradient). ``"kdtree"`` uses
``scipy.spatial.cKDTree`` on CPU in float64 (not differentiable); it is the fast path for large evaluations.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["NNDists", "FScore", "CloudMetrics", "center_clouds", "nn_sqdist", "nn_sqdist_naive",
           "chamfer_distance", "chamfer_distance_naive", "f_score", "chamfer_and_f_score", "metrics_from_nn"]

#: Distance entries per block of the torch backend (B * chunk * M).
_DEFAULT_BLOCK = 1 << 20
_BACKENDS = ("torch", "kdtree")


class NNDists(NamedTuple):
    """Squared nearest-neighbour distances. x_to_y: (B, N) for each x its NN in y; y_to_x: (B, M)."""

    x_to_y: torch.Tensor
    y_to_x: torch.Tensor


class FScore(NamedTuple):
    """F-score at a squared-distance threshold; each field (B,)."""

    f: torch.Tensor
    precision: torch.Tensor
    recall: torch.Tensor


class CloudMetrics(NamedTuple):
    """Chamfer distance (unscaled, see module docstring) and F-score from one NN pass; each field (B,)."""

    chamfer: torch.Tensor
    f: torch.Tensor
    precision: torch.Tensor
    recall: torch.Tensor


def _check(x: torch.Tensor, y: torch.Tensor, backend: str) -> None:
    if x.ndim != 3 or y.ndim != 3 or x.shape[-1] != 3 or y.shape[-1] != 3:
        raise ValueError(f"chamfer: x and y must be (B, N, 3) and (B, M, 3), got {tuple(x.shape)} and "
                         f"{tuple(y.shape)}")
    if x.shape[0] != y.shape[0]:
        raise ValueError(f"chamfer: batch sizes differ: {x.shape[0]} vs {y.shape[0]}")
    if x.shape[0] > 0 and (x.shape[1] == 0 or y.shape[1] == 0):
        raise ValueError(f"chamfer: clouds must not be empty, got N={x.shape[1]}, M={y.shape[1]}")
    if backend not in _BACKENDS:
        raise ValueError(f"chamfer: backend must be one of {_BACKENDS}, got {backend!r}")


def center_clouds(x: torch.Tensor) -> torch.Tensor:
    """x: (B, N, 3) -> each cloud minus its own mean (docs/design.md §5 centres both clouds before scoring)."""
    return x - x.mean(dim=1, keepdim=True)


def _nn_torch(x: torch.Tensor, y: torch.Tensor, chunk: int | None) -> NNDists:
    B, N, _ = x.shape
    M = y.shape[1]
    if chunk is None:
        chunk = max(1, _DEFAULT_BLOCK // max(1, B * M))
    if chunk < 1:
        raise ValueError(f"chamfer: chunk must be >= 1, got {chunk}")
    with torch.no_grad():
        xd, yd = x.detach(), y.detach()
        yn = yd.square().sum(-1)  # (B, M)
        idx_xy = []
        best_yx = torch.full((B, M), float("inf"), dtype=x.dtype, device=x.device)
        idx_yx = torch.zeros(B, M, dtype=torch.long, device=x.device)
        for s in range(0, N, chunk):
            xc = xd[:, s:s + chunk]
            d = torch.baddbmm(yn[:, None, :], xc, yd.transpose(1, 2), alpha=-2.0)
            d += xc.square().sum(-1)[:, :, None]  # (B, m, M); may be slightly negative, only argmins are used
            idx_xy.append(d.argmin(dim=2))
            v, i = d.min(dim=1)
            better = v < best_yx  # strict: on ties the earlier chunk (smaller index) wins
            best_yx = torch.where(better, v, best_yx)
            idx_yx = torch.where(better, i + s, idx_yx)
        idx_xy_t = torch.cat(idx_xy, dim=1)
    # Exact, differentiable distances of the chosen pairs.
    ny = torch.gather(y, 1, idx_xy_t[:, :, None].expand(B, N, 3))
    nx = torch.gather(x, 1, idx_yx[:, :, None].expand(B, M, 3))
    return NNDists((x - ny).square().sum(-1), (y - nx).square().sum(-1))


def _nn_kdtree(x: torch.Tensor, y: torch.Tensor, workers: int) -> NNDists:
    from scipy.spatial import cKDTree

    xs = x.detach().cpu().double().numpy()
    ys = y.detach().cpu().double().numpy()
    B = xs.shape[0]
    out_xy = torch.empty(x.shape[:2], dtype=torch.float64)
    out_yx = torch.empty(y.shape[:2], dtype=torch.float64)
    for b in range(B):
        d_xy, _ = cKDTree(ys[b]).query(xs[b], k=1, workers=workers)
        d_yx, _ = cKDTree(xs[b]).query(ys[b], k=1, workers=workers)
        out_xy[b] = torch.from_numpy(d_xy)
        out_yx[b] = torch.from_numpy(d_yx)
    return NNDists(out_xy.square().to(device=x.device, dtype=x.dtype),
                   out_yx.square().to(device=x.device, dtype=x.dtype))


def nn_sqdist(x: torch.Tensor, y: torch.Tensor, *, backend: str = "torch", center: bool = False,
              chunk: int | None = None, workers: int = 1) -> NNDists:
    """Squared NN distances both ways: x (B, N, 3), y (B, M, 3) -> NNDists(x_to_y (B, N), y_to_x (B, M)).

    backend: ``"torch"`` (any device, differentiable) or ``"kdtree"`` (scipy, CPU, float64, no gradient).
    center: subtract each cloud's mean first. chunk: x points per block of the torch backend. workers: scipy
    query threads of the kdtree backend (-1: all cores).
    """
    _check(x, y, backend)
    if center:
        x, y = center_clouds(x), center_clouds(y)
    if x.shape[0] == 0:
        return NNDists(x.new_empty(x.shape[:2]), y.new_empty(y.shape[:2]))
    return _nn_torch(x, y, chunk) if backend == "torch" else _nn_kdtree(x, y, workers)


def nn_sqdist_naive(x: torch.Tensor, y: torch.Tensor) -> NNDists:
    """Reference twin of :func:`nn_sqdist` (loops over batch and points, exact differences)."""
    _check(x, y, "torch")

    def one_way(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        out = a.new_empty(a.shape[:2])
        for i in range(a.shape[0]):
            for n in range(a.shape[1]):
                out[i, n] = (b[i] - a[i, n]).square().sum(-1).min()
        return out

    return NNDists(one_way(x, y), one_way(y, x))


def chamfer_distance(x: torch.Tensor, y: torch.Tensor, *, backend: str = "torch", center: bool = False,
                     chunk: int | None = None, workers: int = 1) -> torch.Tensor:
    """Chamfer distance per cloud pair: x (B, N, 3), y (B, M, 3) -> (B,), the sum of the two mean squared NN
    distances (unscaled; the tables show 1000 x this). Differentiable with the torch backend."""
    nn = nn_sqdist(x, y, backend=backend, center=center, chunk=chunk, workers=workers)
    return nn.x_to_y.mean(dim=1) + nn.y_to_x.mean(dim=1)


def chamfer_distance_naive(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Reference twin of :func:`chamfer_distance`."""
    nn = nn_sqdist_naive(x, y)
    return nn.x_to_y.mean(dim=1) + nn.y_to_x.mean(dim=1)


def _f_from_nn(nn: NNDists, threshold: float) -> FScore:
    precision = (nn.x_to_y < threshold).to(nn.x_to_y.dtype).mean(dim=1)
    recall = (nn.y_to_x < threshold).to(nn.y_to_x.dtype).mean(dim=1)
    denom = precision + recall
    f = torch.where(denom > 0, 2 * precision * recall / denom.clamp_min(1e-30), torch.zeros_like(denom))
    return FScore(f, precision, recall)


def f_score(x: torch.Tensor, y: torch.Tensor, threshold: float = 0.01, *, backend: str = "torch",
            center: bool = False, chunk: int | None = None, workers: int = 1) -> FScore:
    """F-score of prediction x (B, N, 3) against ground truth y (B, M, 3) at a threshold on the *squared* NN
    distance -> FScore(f, precision, recall), each (B,). See the module docstring."""
    if not threshold > 0:
        raise ValueError(f"f_score: threshold must be > 0, got {threshold}")
    return _f_from_nn(nn_sqdist(x, y, backend=backend, center=center, chunk=chunk, workers=workers), threshold)


def chamfer_and_f_score(x: torch.Tensor, y: torch.Tensor, threshold: float = 0.01, *, backend: str = "torch",
                        center: bool = False, chunk: int | None = None, workers: int = 1) -> CloudMetrics:
    """Chamfer distance and F-score of prediction x (B, N, 3) against ground truth y (B, M, 3) from one NN
    pass -> CloudMetrics(chamfer, f, precision, recall), each (B,). The evaluation stage calls this with
    ``center=True`` and reports ``1000 * chamfer``."""
    if not threshold > 0:
        raise ValueError(f"chamfer_and_f_score: threshold must be > 0, got {threshold}")
    return metrics_from_nn(nn_sqdist(x, y, backend=backend, center=center, chunk=chunk, workers=workers), threshold)


def metrics_from_nn(nn: NNDists, threshold: float = 0.01) -> CloudMetrics:
    """Chamfer distance and F-score from given squared NN distances (x_to_y (B, N), y_to_x (B, M)) ->
    CloudMetrics, each (B,). The one place the two metrics are computed: :func:`chamfer_and_f_score` calls it
    on :func:`nn_sqdist`'s output, ``pdmcli.eval.metrics``' brute-force twin on its own NN distances."""
    if not threshold > 0:
        raise ValueError(f"metrics_from_nn: threshold must be > 0, got {threshold}")
    fs = _f_from_nn(nn, threshold)
    return CloudMetrics(nn.x_to_y.mean(dim=1) + nn.y_to_x.mean(dim=1), fs.f, fs.precision, fs.recall)
