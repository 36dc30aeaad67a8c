"""LGA, local geometric aggregation (paper §3.3, Fig. 3b): K-Norm then K-Pool over neighbouring tokens.

With F (B, S, d) the tokens and N(i) the n nearest tokens of token i (KNN over the patch centres, the token
itself included):

    K-Norm:  mu_i    = 1/n sum_{j in N(i)} F_j
             sigma_i = sqrt(1/n sum_{j in N(i)} (F_j - mu_i)^2)                    (per channel)
             G_ij    = concat((F_j - mu_i) / (sigma_i + eps), F_i)                 (B, S, n, 2d)
    K-Pool:  H_i     = phi(max_j G_ij + 1/n sum_j G_ij)                            (B, S, d)

phi is an MLP 2d -> d -> d. Note that the mean over j of the normalised half of G is zero by construction,
so the mean term contributes F_i only; that is the paper's equation and we keep it.

The neighbour indices depend only on the centres, so the model computes them once per forward call and every
block's LGA uses them (the reference ran LGA in the first block of the first call only).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from pdmcli.ops import gather_points

from .frozen import mlp_rows


class LGA(nn.Module):
    """tokens (B, S, d), neighbour_idx (B, S, n) -> H (B, S, d).

    eps: the paper's epsilon in ``sigma + eps``; sigma itself is computed as sqrt(max(var, eps^2)), equal to
    the paper's sigma wherever sigma >= eps, so that identical neighbours give a finite gradient.
    zero_init_output: zero the last layer of phi, so that a residual ``F + LGA(F)`` starts as the identity.
    """

    def __init__(self, dim: int, *, eps: float = 1e-5, zero_init_output: bool = True) -> None:
        super().__init__()
        self.eps = eps
        self.phi = nn.Sequential(nn.Linear(2 * dim, dim), nn.GELU(), nn.Linear(dim, dim))
        if zero_init_output:
            nn.init.zeros_(self.phi[-1].weight)
            nn.init.zeros_(self.phi[-1].bias)

    def forward(self, tokens: torch.Tensor, neighbour_idx: torch.Tensor) -> torch.Tensor:
        # phi as self.phi(...) computes it, in fewer ops (pdmcli.models.frozen.mlp_rows)
        return mlp_rows(self.phi, k_norm_pool(tokens, neighbour_idx, self.eps))


def k_norm_pool(tokens: torch.Tensor, neighbour_idx: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """K-Norm and the pooling of K-Pool (everything but phi): (B, S, d), (B, S, n) -> (B, S, 2d)."""
    if tokens.ndim != 3 or neighbour_idx.ndim != 3 or neighbour_idx.shape[:2] != tokens.shape[:2]:
        raise ValueError(f"LGA: tokens (B, S, d) and neighbour_idx (B, S, n) expected, got {tuple(tokens.shape)} "
                         f"and {tuple(neighbour_idx.shape)}")
    neighbours = gather_points(tokens, neighbour_idx)                   # (B, S, n, d)
    mu = neighbours.mean(dim=2, keepdim=True)
    centred = neighbours - mu
    var = centred.square().mean(dim=2, keepdim=True)
    sigma = var.clamp_min(eps * eps).sqrt()
    normalised = centred / (sigma + eps)
    G = torch.cat([normalised, tokens[:, :, None].expand_as(normalised)], dim=-1)   # (B, S, n, 2d)
    return G.amax(dim=2) + G.mean(dim=2)
