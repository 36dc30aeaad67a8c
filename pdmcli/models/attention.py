"""Multi-head self-attention of the model width: the token mixer of the ``mixer: attention`` ablation."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import attention_head_dim


class SelfAttention(nn.Module):
    """Standard MHSA (fused qkv projection, scaled dot-product, output projection); heads of width 64 where it
    divides dim (see :func:`pdmcli.models.config.attention_head_dim`). x: (B, L, dim) -> (B, L, dim)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.num_heads = dim // attention_head_dim(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, length, dim = x.shape
        qkv = self.qkv(x).reshape(batch, length, 3, self.num_heads, dim // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])       # (B, heads, L, head_dim)
        return self.proj(out.transpose(1, 2).reshape(batch, length, dim))
