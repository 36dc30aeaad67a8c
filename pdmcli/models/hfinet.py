"""Decoders from tokens back to per-point noise: HFINet (paper §3.3, Fig. 3c) and the "no HFINet" ablation.

HFINet, with H_1..H_M the outputs of the selected blocks (B, S, d):

    H'  = concat(psi_1(H_1), ..., psi_M(H_M))               (B, S, M d), psi = LayerNorm
    H_g = concat(max_S H', mean_S H')                        (B, 2 M d) global context
    H_l = tau(C, H', X_t, X_f)                               PointNet++ feature propagation: 3-NN inverse-
                                                             distance interpolation of H' from the centres C to
                                                             all N points, concatenated with the per-point input
                                                             X_f, then a shared MLP (conv1d 1x1 + BN + ReLU)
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


def _shared_mlp(channels: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for c_in, c_out in zip(channels[:-1], channels[1:]):
        layers += [nn.Conv1d(c_in, c_out, 1, bias=False), nn.BatchNorm1d(c_out), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class HFINet(nn.Module):
    """levels [(B, S, d)] * M, centers (B, S, 3), points (B, N, 3), point_inputs (B, N, C_in) -> (B, N, 3).

    dim: d; num_levels: M; point_channels: C_in (xyz included); fp_channels: widths of tau's shared MLP;
    head_channels: widths of phi's hidden layers.
    """

    def __init__(self, dim: int, num_levels: int, point_channels: int, *,
                 fp_channels: Sequence[int] = (512, 256), head_channels: Sequence[int] = (256, 128)) -> None:
        super().__init__()
        fused = dim * num_levels
        self.norms = nn.ModuleList(nn.LayerNorm(dim) for _ in range(num_levels))
        self.propagation = _shared_mlp([fused + point_channels, *fp_channels])
        self.head_local = nn.Conv1d(fp_channels[-1], head_channels[0], 1, bias=False)
        self.head_global = nn.Linear(2 * fused, head_channels[0], bias=False)
        self.head = nn.Sequential(nn.BatchNorm1d(head_channels[0]), nn.ReLU(inplace=True),
                                  _shared_mlp(head_channels), nn.Conv1d(head_channels[-1], 3, 1))

    def forward(self, levels: Sequence[torch.Tensor], centers: torch.Tensor, points: torch.Tensor,
                point_inputs: torch.Tensor) -> torch.Tensor:
        if len(levels) != len(self.norms):
            raise ValueError(f"HFINet: expected {len(self.norms)} levels, got {len(levels)}")
        fused = torch.cat([norm(h) for norm, h in zip(self.norms, levels)], dim=-1)        # (B, S, M d)
        global_ctx = torch.cat([fused.amax(dim=1), fused.mean(dim=1)], dim=-1)             # (B, 2 M d)
        propagated = three_nn_interpolate(points, centers, fused)                          # (B, N, M d)
        local = self.propagation(torch.cat([propagated, point_inputs], dim=-1).transpose(1, 2))  # (B, c, N)
        x = self.head_local(local) + self.head_global(global_ctx)[:, :, None]
        return self.head(x).transpose(1, 2)


class TokenDecoder(nn.Module):
    """``hfinet: false``: tokens (B, S, d), centers (B, S, 3), points (B, N, 3) -> (B, N, 3)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.linear = nn.Linear(dim, 3)

    def forward(self, tokens: torch.Tensor, centers: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        return self.linear(three_nn_interpolate(points, centers, self.norm(tokens)))
