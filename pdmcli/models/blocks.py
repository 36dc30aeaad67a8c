"""Time-conditioned PDM blocks (paper §3.3) and the diffusion-timestep embedding.

One block, with H (B, S, d) the tokens and t the timestep embedding (B, d):

    H    = H + LGA(H)                                          (when lga; phi's last layer zero-initialised)
    H_mb = H + alpha(t) * DDSM(LN(H) * (1 + beta(t)) + gamma(t))

with stochastic depth (``drop_path``) on both branches in training when the config asks for it.
adaLN as in DiT: alpha (gate), beta (scale), gamma (shift) come from one linear layer on SiLU(t) whose weights
and bias start at zero, so a fresh block is the identity. The paper writes the LGA output as the block's
input; we add it residually (H + LGA(H)) because LGA runs in every block here (12 to 18 of them) and a chain
of plain replacements would cut the residual stream the adaLN gating relies on.

The reference's block, as switches (configs/reference.yaml, docs/fidelity.md):

* ``adaln_outputs: 6``: both branches modulated and gated, each on its own LayerNorm::

      M    = LN_1(H) * (1 + beta_1(t)) + gamma_1(t)
      H    = H + alpha_1(t) * LGA(M)        (a block that runs no LGA: H + alpha_1(t) * M, the reference's path)
      H_mb = H + alpha_2(t) * DDSM(LN_2(H) * (1 + beta_2(t)) + gamma_2(t))

* ``block_init: torch``: no zero-initialisation (PyTorch's defaults); ``norm_affine``: LayerNorms with a learned
  scale and shift (eps 1e-5, PyTorch's default; the plain ones use 1e-6 as DiT); ``ddsm_residual: false``: DDSM
  without its inner ``H +`` (pdmcli.models.ddsm); ``lga_placement`` (pdmcli.models.pdm) says which blocks
  run LGA in a call.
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


def drop_path_rate(rate: float, index: int, depth: int) -> float:
    """Block ``index``'s stochastic-depth rate: linear from 0 (first block) to ``rate`` (last), as the
    reference (and timm's ViTs) space it."""
    return rate * index / (depth - 1) if depth > 1 else rate


class DropPath(nn.Module):
    """Stochastic depth on a residual branch, (B, ...) -> (B, ...): in training each sample's branch output
    is zeroed with probability ``p`` and the kept ones scaled by 1 / (1 - p), so the expectation is unchanged;
    the identity in eval mode (and for p = 0)."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"DropPath: p must be in [0, 1), got {p}")
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = torch.rand((x.shape[0],) + (1,) * (x.ndim - 1), dtype=x.dtype, device=x.device) < keep
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"p={self.p:g}"


class PDMBlock(nn.Module):
    """tokens (B, S, d), time embedding (B, d), neighbour_idx (B, S, n) | None -> tokens (B, S, d).

    drop_path: this block's stochastic-depth rate on both residual branches (LGA and DDSM), as the reference
    applies it. ``forward(..., use_lga=False)``: this call runs no LGA (``lga_placement: first-call``)."""

    def __init__(self, cfg: ModelConfig, drop_path: float = 0.0) -> None:
        super().__init__()
        dim = cfg.dim
        zero = cfg.block_init == "zero"
        self.outputs = int(cfg.adaln_outputs)
        self.drop_path = DropPath(drop_path)
        self.lga = LGA(dim, form=cfg.lga_form, zero_init_output=zero) if cfg.lga else None
        if self.outputs == 6:
            self.norm_lga = _layer_norm(dim, cfg.norm_affine)
        self.norm = _layer_norm(dim, cfg.norm_affine)
        self.ddsm = DDSM(dim, directions=cfg.directions, reverse=cfg.reverse, mixer=cfg.mixer, d_state=cfg.d_state,
                         d_conv=cfg.d_conv, expand=cfg.expand, scan_impl=cfg.scan_impl, residual=cfg.ddsm_residual)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, self.outputs * dim))
        if zero:
            nn.init.zeros_(self.modulation[-1].weight)
            nn.init.zeros_(self.modulation[-1].bias)

    def forward(self, h: torch.Tensor, temb: torch.Tensor, neighbour_idx: torch.Tensor | None,
                use_lga: bool = True) -> torch.Tensor:
        lga = self.lga if use_lga else None
        if lga is not None and neighbour_idx is None:
            raise ValueError("PDMBlock: LGA needs neighbour_idx (B, S, n)")
        mod = self.modulation(temb)[:, None].chunk(self.outputs, dim=-1)        # (B, 1, d) each
        if self.outputs == 6:
            shift1, scale1, gate1 = mod[:3]
            m = self.norm_lga(h) * (1 + scale1) + shift1
            h = h + gate1 * (self.drop_path(lga(m, neighbour_idx)) if lga is not None else m)
        elif lga is not None:
            h = h + self.drop_path(lga(h, neighbour_idx))
        shift, scale, gate = mod[-3:]
        return h + gate * self.drop_path(self.ddsm(self.norm(h) * (1 + scale) + shift))


def _layer_norm(dim: int, affine: bool) -> nn.LayerNorm:
    """The block's LayerNorm: plain (eps 1e-6, DiT's) or with a learned scale and shift (eps 1e-5, PyTorch's
    default, as the reference builds it)."""
    return nn.LayerNorm(dim, elementwise_affine=affine, eps=1e-5 if affine else 1e-6)
