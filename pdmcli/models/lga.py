"""LGA, local geometric aggregation (paper §3.3, Fig. 3b): K-Norm then K-Pool over neighbouring tokens.

With F (B, S, d) the tokens and N(i) the n nearest tokens of token i (KNN over the patch centres, the token
itself included):

    K-Norm:  mu_i    = 1/n sum_{j in N(i)} F_j
             sigma_i = sqrt(1/n sum_{j in N(i)} (F_j - mu_i)^2)                    (per channel)
             G_ij    = concat((F_j - mu_i) / (sigma_i + eps), F_i)                 (B, S, n, 2d)
    K-Pool:  H_i     = phi(max_j G_ij + 1/n sum_j G_ij)                            (B, S, d)

phi is an MLP 2d -> d -> d. Note that the mean over j of the normalised half of G is zero by construction,
so the mean term contributes F_i only; that is the paper's equation and we keep it.

``form: reference`` (``model.lga_form``) computes it as the reference code does (its K_Norm, K_Pool and
LNPBlock), with the same parameters (2 x 2d affine, LayerNorm(2d), one 2d -> d layer):

    D_ij  = F_j - F_i                                        centred on the token itself, not on mu_i
    s     = std(D)                                           ONE unbiased std over the whole (B, S, n, d) tensor,
                                                             so a cloud's output depends on its batch-mates
    G_ij  = alpha * concat(D_ij / (s + eps), F_i) + beta     a learned affine (2d each)
    P_i   = sum_j softmax_j(G_ij) * G_ij                     K-Pool: mean(G e^G) / mean(e^G) over j, per channel
    H_i   = SiLU(W LayerNorm(P_i) + b)                       (B, S, d)

The neighbour indices depend only on the centres, so the model computes them once per forward call and every
block's LGA uses them (``model.lga_placement`` says which blocks run it; the reference: block 0 of the first
call only).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from pdmcli.ops import gather_points

from .frozen import mlp_rows


class LGA(nn.Module):
    """tokens (B, S, d), neighbour_idx (B, S, n) -> H (B, S, d).

    form: ``paper`` or ``reference`` (module docstring). eps: the paper's epsilon in ``sigma + eps``; sigma
    itself is computed as sqrt(max(var, eps^2)), equal to the paper's sigma wherever sigma >= eps, so that
    identical neighbours give a finite gradient (``reference``: the eps of ``s + eps``).
    zero_init_output: zero phi's last layer, so that a residual ``F + LGA(F)`` starts as the identity.
    """

    def __init__(self, dim: int, *, form: str = "paper", eps: float = 1e-5, zero_init_output: bool = True) -> None:
        super().__init__()
        if form not in ("paper", "reference"):
            raise ValueError(f"LGA: form must be 'paper' or 'reference', got {form!r}")
        self.eps, self.form = eps, form
        if form == "paper":
            self.phi = nn.Sequential(nn.Linear(2 * dim, dim), nn.GELU(), nn.Linear(dim, dim))
        else:
            self.alpha = nn.Parameter(torch.ones(2 * dim))
            self.beta = nn.Parameter(torch.zeros(2 * dim))
            self.phi = nn.Sequential(nn.LayerNorm(2 * dim), nn.Linear(2 * dim, dim), nn.SiLU())
        if zero_init_output:
            nn.init.zeros_(self.output_layer.weight)
            nn.init.zeros_(self.output_layer.bias)

    @property
    def output_layer(self) -> nn.Linear:
        """phi's last linear layer (the one ``zero_init_output`` zeroes)."""
        return self.phi[-1] if self.form == "paper" else self.phi[1]

    def forward(self, tokens: torch.Tensor, neighbour_idx: torch.Tensor) -> torch.Tensor:
        if self.form == "paper":
            # phi as self.phi(...) computes it, in fewer ops (pdmcli.models.frozen.mlp_rows)
            return mlp_rows(self.phi, k_norm_pool(tokens, neighbour_idx, self.eps))
        return self.phi(k_norm_pool_reference(tokens, neighbour_idx, self.alpha, self.beta, self.eps))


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


def k_norm_pool_reference(tokens: torch.Tensor, neighbour_idx: torch.Tensor, alpha: torch.Tensor,
                          beta: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    """The reference's K-Norm, affine and K-Pool (the module docstring's ``reference`` form, everything before
    the LayerNorm): (B, S, d), (B, S, n), alpha / beta (2d,) -> (B, S, 2d)."""
    if tokens.ndim != 3 or neighbour_idx.ndim != 3 or neighbour_idx.shape[:2] != tokens.shape[:2]:
        raise ValueError(f"LGA: tokens (B, S, d) and neighbour_idx (B, S, n) expected, got {tuple(tokens.shape)} "
                         f"and {tuple(neighbour_idx.shape)}")
    diff = gather_points(tokens, neighbour_idx) - tokens[:, :, None]                # (B, S, n, d)
    normalised = diff / (diff.std() + eps)
    G = torch.cat([normalised, tokens[:, :, None].expand_as(normalised)], dim=-1) * alpha + beta
    # mean_j(G e^G) / mean_j(e^G) = sum_j softmax_j(G) G, computed stably
    return (torch.softmax(G, dim=2) * G).sum(dim=2)
