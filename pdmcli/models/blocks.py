"""Time-conditioned PDM blocks (paper §3.3) and the diffusion-timestep embedding.

One block, with H (B, S, d) the tokens and t the timestep embedding (B, d):

    H    = H + LGA(H)                                          (when lga; phi's last layer zero-initialised)
    H_mb = H + alpha(t) * DDSM(LN(H) * (1 + beta(t)) + gamma(t))

adaLN as in DiT: alpha (gate), beta (scale), gamma (shift) come from one linear layer on SiLU(t) whose weights
and bias start at zero, so a fresh block is the identity. The paper writes the LGA output as the block's
input; we add it residually (H + LGA(H)) because LGA runs in every block here (12 to 18 of them) and a chain
of plain replacements would cut the residual stream the adaLN gating relies on.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from .config import ModelConfig
from .ddsm import DDSM
from .lga import LGA


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of (possibly fractional) timesteps: t (B,) -> (B, dim), [cos | sin] halves."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


class TimestepEmbedder(nn.Module):
    """t (B,) int64 -> (B, dim): sinusoidal features then an MLP (DiT)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(timestep_embedding(t, self.dim))


class PDMBlock(nn.Module):
    """tokens (B, S, d), time embedding (B, d), neighbour_idx (B, S, n) | None -> tokens (B, S, d)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        dim = cfg.dim
        self.lga = LGA(dim) if cfg.lga else None
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ddsm = DDSM(dim, directions=cfg.directions, reverse=cfg.reverse, mixer=cfg.mixer, d_state=cfg.d_state,
                         d_conv=cfg.d_conv, expand=cfg.expand, scan_impl=cfg.scan_impl)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 3 * dim))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)

    def forward(self, h: torch.Tensor, temb: torch.Tensor, neighbour_idx: torch.Tensor | None) -> torch.Tensor:
        if self.lga is not None:
            if neighbour_idx is None:
                raise ValueError("PDMBlock: LGA needs neighbour_idx (B, S, n)")
            h = h + self.lga(h, neighbour_idx)
        shift, scale, gate = self.modulation(temb)[:, None].chunk(3, dim=-1)   # (B, 1, d) each
        return h + gate * self.ddsm(self.norm(h) * (1 + scale) + shift)
