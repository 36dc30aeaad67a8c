"""Point tokeniser (paper §3.2): FPS centres, KNN patches, a mini-PointNet per patch, a centre-position MLP.

points X_t (B, N, 3) with per-point features (B, N, F) -> centres C (B, S, 3) = FPS(X_t), patches = the
``group_size`` nearest points of each centre, each patch embedded from [xyz - centre, features] by Point-BERT's
mini-PointNet (shared conv1d 1x1 + BN + ReLU, max-pool, the pooled vector concatenated back to every point,
a second shared MLP, max-pool; the concatenation's first layer is split so that its pooled half runs once per patch) -> tokens F (B, S, dim), plus MLP(C) as the position embedding. The token
order is FPS's or a space-filling curve over the centres (:mod:`pdmcli.models.space_filling`).
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from pdmcli.ops import farthest_point_sample, gather_points, knn
from pdmcli.ops.sync import avoid_syncs

from .space_filling import curve_order
from .frozen import mlp_rows
from .hfinet import point_norm


class Tokens(NamedTuple):
    """Result of :class:`PointTokenizer`.

    tokens: (B, S, dim) patch embeddings (without the position embedding).
    pos: (B, S, dim) centre-position embeddings.
    centers: (B, S, 3) patch centres, in token order.
    patch_idx: (B, S, k) indices of each patch's points into the N axis.
    """

    tokens: torch.Tensor
    pos: torch.Tensor
    centers: torch.Tensor
    patch_idx: torch.Tensor


class MiniPointNet(nn.Module):
    """Point-BERT's patch encoder: (B, S, k, C_in) -> (B, S, dim).

    channels (c1, c2, c3): shared MLP C_in -> c1 -> c2, max-pool, concat with the per-point c2 features, then
    2*c2 -> c3 -> dim, max-pool. Point-BERT uses (128, 256, 512). norm: ``batch`` | ``group``
    (:func:`pdmcli.models.hfinet.point_norm`; GroupNorm then normalises each patch by its own statistics).
    """

    def __init__(self, in_channels: int, dim: int, channels: Sequence[int] = (128, 256, 512),
                 norm: str = "batch") -> None:
        super().__init__()
        c1, c2, c3 = (int(c) for c in channels)
        self.first = nn.Sequential(nn.Conv1d(in_channels, c1, 1), point_norm(c1, norm), nn.ReLU(inplace=True),
                                   nn.Conv1d(c1, c2, 1))
        self.second = nn.Sequential(nn.Conv1d(2 * c2, c3, 1), point_norm(c3, norm), nn.ReLU(inplace=True),
                                    nn.Conv1d(c3, dim, 1))

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        batch, groups, k, channels = patches.shape
        x = patches.reshape(batch * groups, k, channels).transpose(1, 2)     # (BS, C, k)
        x = self.first(x)                                                    # (BS, c2, k)
        x = self.second[1:](self._second_first_layer(x))                    # (BS, dim, k)
        return x.amax(dim=2).reshape(batch, groups, -1)

    def _second_first_layer(self, x: torch.Tensor) -> torch.Tensor:
        """The second MLP's first 1x1 conv over concat(max-pooled x broadcast to the k points, x), x (BS, c2, k)
        -> (BS, c3, k), as ``W_p pooled + W_x x + b``: the pooled half is the same for every point of a patch, so
        it is applied once per patch instead of k times, and the (BS, 2 c2, k) concatenation is never built."""
        conv = self.second[0]
        weight = conv.weight[:, :, 0]                                        # (c3, 2 c2)
        c2 = x.shape[1]
        pooled = x.amax(dim=2)                                               # (BS, c2)
        per_patch = pooled @ weight[:, :c2].T                                # (BS, c3)
        if conv.bias is not None:
            per_patch = per_patch + conv.bias
        # On the CPU einsum, not conv1d with the sliced weight: with conv1d the split saves nothing there
        # (docs/benchmarks.md, "the demo training step"). On the accelerator path conv1d: one kernel instead of
        # einsum's dozen permutes, views and bmm.
        if avoid_syncs(x.device):
            return F.conv1d(x, conv.weight[:, c2:]) + per_patch[:, :, None]
        return torch.einsum("oc,bck->bok", weight[:, c2:], x) + per_patch[:, :, None]


class PointTokenizer(nn.Module):
    """points (B, N, 3), features (B, N, F) | None -> :class:`Tokens`.

    feature_channels: F (0 for xyz only); num_groups: S; group_size: k; token_order: "fps" | "hilbert" |
    "zorder".
    """

    def __init__(self, feature_channels: int, dim: int, *, num_groups: int, group_size: int,
                 token_order: Literal["fps", "hilbert", "zorder"] = "fps",
                 patch_channels: Sequence[int] = (128, 256, 512), norm: str = "batch") -> None:
        super().__init__()
        if token_order not in ("fps", "hilbert", "zorder"):
            raise ValueError(f"PointTokenizer: token_order must be fps, hilbert or zorder, got {token_order!r}")
        self.feature_channels, self.num_groups, self.group_size = feature_channels, num_groups, group_size
        self.token_order = token_order
        self.patch_embed = MiniPointNet(3 + feature_channels, dim, patch_channels, norm)
        self.pos_embed = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, dim))

    def forward(self, points: torch.Tensor, features: torch.Tensor | None) -> Tokens:
        batch, num_points, _ = points.shape
        if num_points < max(self.num_groups, self.group_size):
            raise ValueError(f"PointTokenizer: {num_points} points cannot make {self.num_groups} groups of "
                             f"{self.group_size}")
        if (features is None) != (self.feature_channels == 0) or (
                features is not None and features.shape != (batch, num_points, self.feature_channels)):
            raise ValueError(f"PointTokenizer: features must be (B, N, {self.feature_channels}), got "
                             f"{None if features is None else tuple(features.shape)}")
        center_idx = farthest_point_sample(points, self.num_groups)          # (B, S), FPS order
        centers = gather_points(points, center_idx)
        if self.token_order != "fps":
            order = curve_order(centers.detach(), self.token_order)
            centers = gather_points(centers, order)
        patch_idx = knn(centers, points, self.group_size).idx                # (B, S, k)
        rel_xyz = gather_points(points, patch_idx) - centers[:, :, None]
        patches = rel_xyz if features is None else torch.cat([rel_xyz, gather_points(features, patch_idx)], -1)
        return Tokens(self.patch_embed(patches), mlp_rows(self.pos_embed, centers), centers, patch_idx)
