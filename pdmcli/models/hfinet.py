"""Decoders from tokens back to per-point noise: HFINet (paper §3.3, Fig. 3c) and the "no HFINet" ablation.

HFINet, with H_1..H_M the outputs of the selected blocks (B, S, d):

    H'  = concat(psi_1(H_1), ..., psi_M(H_M))               (B, S, M d), psi = LayerNorm
    H_g = concat(max_S H', mean_S H')                        (B, 2 M d) global context
    H_l = tau(C, H', X_t, X_f)                               PointNet++ feature propagation: 3-NN inverse-
                                                             distance interpolation of H' from the centres C to
                                                             all N points, concatenated with the per-point input
                                                             X_f, then a shared MLP (conv1d 1x1 + BN + ReLU);
                                                             its first layer's H' part runs on the tokens before
                                                             the interpolation (linear, so the same result)
    eps = phi(concat(H_l, H_g))                              conv1d/BN/ReLU head -> (B, N, 3)

The first layer of phi acts on the concatenation; because H_g is the same for every point of a cloud, its
half of that layer is applied once per cloud (W [H_l; H_g] = W_l H_l + W_g H_g, mathematically the same).

TokenDecoder (``hfinet: false``): LayerNorm of the last block's tokens, 3-NN interpolation to all points, a
linear layer -> (B, N, 3); no multi-level fusion, no global context, no per-point input.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn

from pdmcli.ops import three_nn_interpolate


def point_norm(channels: int, kind: str = "batch") -> nn.Module:
    """The normalisation of the per-point layers, (B, C, N) -> (B, C, N): ``batch`` (BatchNorm1d, the
    reference's) or ``group`` (GroupNorm with 8 groups, per sample).

    BatchNorm trains on batch statistics of clouds at mixed timesteps and samples with running averages of
    them, while every network call of a sampler sees one timestep: the two differ. GroupNorm normalises each
    cloud by its own statistics, the same in training and sampling (PVD's PVCNN uses it for that reason)."""
    if kind == "batch":
        return nn.BatchNorm1d(channels)
    if kind == "group":
        return nn.GroupNorm(min(8, channels), channels)
    raise ValueError(f"point_norm: kind must be 'batch' or 'group', got {kind!r}")


def _shared_mlp(channels: Sequence[int], norm: str = "batch", bias: bool = False) -> nn.Sequential:
    """1x1 conv, norm, ReLU per layer; ``bias`` on the convs (redundant before a norm: the reference's)."""
    layers: list[nn.Module] = []
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers += [nn.Conv1d(c_in, c_out, 1, bias=bias), point_norm(c_out, norm), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class HFINet(nn.Module):
    """levels [(B, S, d)] * M, centers (B, S, 3), points (B, N, 3), point_inputs (B, N, C_in) -> (B, N, 3).

    dim: d; num_levels: M; point_channels: C_in (xyz included); fp_channels: widths of tau's shared MLP;
    head_channels: widths of phi's hidden layers. norm: :func:`point_norm`'s kind. dropout: rate after phi's first
    layer (training only). shared_norm: one psi LayerNorm for every level (the reference's). conv_bias: biases
    on the convs that a norm follows (the reference's; one bias for phi's split first layer).
    """

    def __init__(self, dim: int, num_levels: int, point_channels: int, *,
                 fp_channels: Sequence[int] = (512, 256), head_channels: Sequence[int] = (256, 128),
                 norm: str = "batch", dropout: float = 0.0, shared_norm: bool = False,
                 conv_bias: bool = False) -> None:
        super().__init__()
        fused = dim * num_levels
        self.num_levels = num_levels
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(1 if shared_norm else num_levels))
        self.propagation = _shared_mlp([fused + point_channels, *fp_channels], norm, conv_bias)
        self.head_local = nn.Conv1d(fp_channels[-1], head_channels[0], 1, bias=conv_bias)
        self.head_global = nn.Linear(2 * fused, head_channels[0], bias=False)
        self.head = nn.Sequential(point_norm(head_channels[0], norm), nn.ReLU(inplace=True),
                                  _shared_mlp(head_channels, norm, conv_bias), nn.Conv1d(head_channels[-1], 3, 1))
        # The reference's dropout sits after phi's first layer. Kept outside ``head`` so that the head's
        # parameter names (and every checkpoint) are the same with and without it.
        self.head_dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, levels: Sequence[torch.Tensor], centers: torch.Tensor, points: torch.Tensor,
                point_inputs: torch.Tensor) -> torch.Tensor:
        if len(levels) != self.num_levels:
            raise ValueError(f"HFINet: expected {self.num_levels} levels, got {len(levels)}")
        norms = list(self.norms) * (self.num_levels // len(self.norms))
        fused = torch.cat([norm(h) for norm, h in zip(norms, levels)], dim=-1)             # (B, S, M d)
        global_ctx = torch.cat([fused.amax(dim=1), fused.mean(dim=1)], dim=-1)             # (B, 2 M d)
        local = self.propagation[1:](self._first_layer(fused, centers, points, point_inputs))
        x = self.head_local(local) + self.head_global(global_ctx)[:, :, None]
        x = self.head_dropout(self.head[1](self.head[0](x)))
        return self.head[2:](x).transpose(1, 2)

    def _first_layer(self, fused: torch.Tensor, centers: torch.Tensor, points: torch.Tensor,
                     per_point: torch.Tensor) -> torch.Tensor:
        """tau's first 1x1 conv over concat(interp(fused), per_point) -> (B, c, N), computed as
        interp(W_f fused) + W_p per_point (+ its bias): interpolation is a convex combination, so the two are
        equal, and W_f runs on the S tokens instead of the N points (S << N), when c < M d (PDM-B: c 512, M d
        1152)."""
        weight = self.propagation[0].weight[:, :, 0]                                       # (c, M d + C)
        width = fused.shape[-1]
        if weight.shape[0] >= width:
            # Interpolating c >= M d channels moves more data than it saves (the wide demo preset's case:
            # docs/benchmarks.md, "the demo training step"): the plain order.
            x = torch.cat([three_nn_interpolate(points, centers, fused), per_point], dim=-1).transpose(1, 2)
            return self.propagation[0](x)
        tokens = fused @ weight[:, :width].T                                               # (B, S, c)
        out = three_nn_interpolate(points, centers, tokens) + per_point @ weight[:, width:].T
        if self.propagation[0].bias is not None:
            out = out + self.propagation[0].bias
        return out.transpose(1, 2)


class TokenDecoder(nn.Module):
    """``hfinet: false``: tokens (B, S, d), centers (B, S, 3), points (B, N, 3) -> (B, N, 3)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.linear = nn.Linear(dim, 3)

    def forward(self, tokens: torch.Tensor, centers: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return self.linear(three_nn_interpolate(points, centers, self.norm(tokens)))
