"""Gathering points by index and grouping them into local patches (FPS centres + KNN neighbourhoods).

``gather_points`` replaces ``pointnet2_ops.gather_operation`` / PyTorch3D ``knn_gather``; ``group`` builds the
patches the PDM tokenizer embeds (docs/design.md §3: 128 centres, 32 neighbours each).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .knn import knn, knn_naive

__all__ = ["Patches", "gather_points", "gather_points_naive", "group", "group_naive"]


class Patches(NamedTuple):
    """Result of :func:`group`.

    idx: (B, S, k) indices of each centre's neighbours into the N axis, nearest first.
    dists: (B, S, k) their squared distances to the centre.
    xyz: (B, S, k, 3) neighbour positions (absolute).
    rel_xyz: (B, S, k, 3) neighbour positions relative to their centre (``xyz - centers[:, :, None]``).
    features: (B, S, k, C) neighbour features, or None when no features were given.
    """

    idx: torch.Tensor
    dists: torch.Tensor
    xyz: torch.Tensor
    rel_xyz: torch.Tensor
    features: torch.Tensor | None


def _check_gather(x: torch.Tensor, idx: torch.Tensor) -> None:
    if x.ndim != 3:
        raise ValueError(f"gather_points: x must be (B, N, C), got {tuple(x.shape)}")
    if idx.ndim < 1 or idx.shape[0] != x.shape[0]:
        raise ValueError(f"gather_points: idx must be (B, ...) with B={x.shape[0]}, got {tuple(idx.shape)}")
    if idx.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"gather_points: idx must be int64 or int32, got {idx.dtype}")


def gather_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows of x picked per batch: x (B, N, C), idx (B, ...) in [0, N) -> (B, ..., C).

    Differentiable in x (gradients of repeated indices add up). Out-of-range indices raise torch's error.
    """
    _check_gather(x, idx)
    B, N, C = x.shape
    flat = idx.reshape(B, -1).to(torch.long)
    out = torch.gather(x, 1, flat[:, :, None].expand(B, flat.shape[1], C))
    return out.reshape(*idx.shape, C)


def gather_points_naive(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Reference twin of :func:`gather_points` (a loop over the batch with plain indexing)."""
    _check_gather(x, idx)
    return torch.stack([x[b][idx[b].to(torch.long)] for b in range(x.shape[0])]) if x.shape[0] else \
        x.new_empty(*idx.shape, x.shape[2])


def _check_group(points: torch.Tensor, features: torch.Tensor | None, centers: torch.Tensor) -> None:
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"group: points must be (B, N, 3), got {tuple(points.shape)}")
    if centers.ndim != 3 or centers.shape[-1] != 3 or centers.shape[0] != points.shape[0]:
        raise ValueError(f"group: centers must be (B, S, 3) with B={points.shape[0]}, got {tuple(centers.shape)}")
    if features is not None and (features.ndim != 3 or features.shape[:2] != points.shape[:2]):
        raise ValueError(f"group: features must be (B, N, C) with (B, N)={tuple(points.shape[:2])}, got "
                         f"{tuple(features.shape)}")


def group(points: torch.Tensor, features: torch.Tensor | None, centers: torch.Tensor, k: int, *,
          chunk: int | None = None) -> Patches:
    """The k nearest points of every centre as a patch.

    points: (B, N, 3); features: (B, N, C) or None; centers: (B, S, 3) (usually FPS-picked points); k <= N.
    Returns :class:`Patches` (xyz and rel_xyz (B, S, k, 3), features (B, S, k, C)), nearest first, ties by index
    (see :func:`pdmcli.ops.knn`). Differentiable in points, features and centers.
    """
    _check_group(points, features, centers)
    nn = knn(centers, points, k, chunk=chunk)
    xyz = gather_points(points, nn.idx)
    feats = gather_points(features, nn.idx) if features is not None else None
    return Patches(nn.idx, nn.dists, xyz, xyz - centers[:, :, None, :], feats)


def group_naive(points: torch.Tensor, features: torch.Tensor | None, centers: torch.Tensor, k: int) -> Patches:
    """Reference twin of :func:`group` built on :func:`knn_naive` and explicit loops."""
    _check_group(points, features, centers)
    nn = knn_naive(centers, points, k)
    B, S, _ = centers.shape
    xyz = points.new_empty(B, S, k, 3)
    feats = features.new_empty(B, S, k, features.shape[-1]) if features is not None else None
    for b in range(B):
        for s in range(S):
            for j in range(k):
                i = int(nn.idx[b, s, j])
                xyz[b, s, j] = points[b, i]
                if feats is not None:
                    feats[b, s, j] = features[b, i]
    rel = xyz.clone()
    for b in range(B):
        for s in range(S):
            rel[b, s] = xyz[b, s] - centers[b, s]
    return Patches(nn.idx, nn.dists, xyz, rel, feats)
