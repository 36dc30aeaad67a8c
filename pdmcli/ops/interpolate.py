"""Inverse-distance interpolation of features from a sparse set of points to a dense one.

PointNet++ feature propagation (``three_nn`` + ``three_interpolate`` of ``pointnet2_ops``), used by HFINet
(docs/design.md §3.5) to carry token features from the S group centres back to all N points. Weights are the inverse
*squared* distances ``1 / (d^2 + eps)`` of the k nearest sources, normalised to sum to 1.
"""

from __future__ import annotations

import torch

from .group import gather_points
from .knn import knn, knn_naive

__all__ = ["three_nn_interpolate", "three_nn_interpolate_naive"]

#: Largest B * N * S for which the dense weight-matrix path is used (2^24 entries = 64 MiB in float32).
_DENSE_LIMIT = 1 << 24


def _check(targets: torch.Tensor, sources: torch.Tensor, source_features: torch.Tensor, k: int) -> None:
    if targets.ndim != 3 or targets.shape[-1] != 3 or sources.ndim != 3 or sources.shape[-1] != 3:
        raise ValueError(f"three_nn_interpolate: targets and sources must be (B, N, 3) and (B, S, 3), got "
                         f"{tuple(targets.shape)} and {tuple(sources.shape)}")
    if targets.shape[0] != sources.shape[0]:
        raise ValueError(f"three_nn_interpolate: batch sizes differ: {targets.shape[0]} vs {sources.shape[0]}")
    if source_features.ndim != 3 or source_features.shape[:2] != sources.shape[:2]:
        raise ValueError(f"three_nn_interpolate: source_features must be (B, S, C) with (B, S)="
                         f"{tuple(sources.shape[:2])}, got {tuple(source_features.shape)}")
    if not isinstance(k, int) or k < 1 or k > sources.shape[1]:
        raise ValueError(f"three_nn_interpolate: need 1 <= k <= S, got k={k} for S={sources.shape[1]} sources")


def three_nn_interpolate(targets: torch.Tensor, sources: torch.Tensor, source_features: torch.Tensor,
                         k: int = 3, eps: float = 1e-8) -> torch.Tensor:
    """Features at ``targets`` interpolated from their k nearest ``sources``.

    targets: (B, N, 3); sources: (B, S, 3); source_features: (B, S, C); 1 <= k <= S.
    Returns (B, N, C): ``sum_j w_j f_j`` with ``w_j = (1 / (d_j^2 + eps)) / sum_i (1 / (d_i^2 + eps))``, d_j the
    distance to the j-th nearest source. A target on a source takes (almost exactly) that source's feature.
    Differentiable in all three inputs.
    """
    _check(targets, sources, source_features, k)
    B, N, _ = targets.shape
    S = sources.shape[1]
    nn = knn(targets, sources, k)
    w = 1.0 / (nn.dists + eps)
    w = w / w.sum(dim=-1, keepdim=True)  # (B, N, k)
    if B * N * S <= _DENSE_LIMIT:
        # Few sources (HFINet: S = 128): a dense (B, N, S) weight matrix with k non-zeros per row and one
        # batched matrix product beat k gathers of (B, N, C) rows on the CPU, forward and backward: one
        # contiguous product instead of k scattered reads and their scattered backward.
        W = torch.zeros(B, N, S, dtype=w.dtype, device=w.device).scatter_add(2, nn.idx, w)
        return torch.bmm(W, source_features.to(W.dtype))
    out = None
    for j in range(k):
        term = gather_points(source_features, nn.idx[..., j]) * w[..., j:j + 1]
        out = term if out is None else out + term
    return out


def three_nn_interpolate_naive(targets: torch.Tensor, sources: torch.Tensor, source_features: torch.Tensor,
                               k: int = 3, eps: float = 1e-8) -> torch.Tensor:
    """Reference twin of :func:`three_nn_interpolate` (loops over batch, targets and neighbours)."""
    _check(targets, sources, source_features, k)
    nn = knn_naive(targets, sources, k)
    B, N, _ = targets.shape
    out = source_features.new_zeros(B, N, source_features.shape[-1])
    for b in range(B):
        for n in range(N):
            inv = [1.0 / (float(nn.dists[b, n, j]) + eps) for j in range(k)]
            total = sum(inv)
            for j in range(k):
                out[b, n] += (inv[j] / total) * source_features[b, int(nn.idx[b, n, j])]
    return out
