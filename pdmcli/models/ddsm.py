"""DDSM, the dual-directional state-space module (paper §3.3):

    DDSM(H) = H + zeta(H) + eta(reverse(H))

zeta and eta are two mixer branches with their own parameters (Mamba by default, self-attention for the
``mixer: attention`` ablation). ``reverse: sequence`` (ours, the default) reverses the token order before eta
and restores it on eta's output, so eta scans the sequence from the last token to the first. ``reverse:
channel`` reproduces the reference code, which flips the channel axis instead (for comparison only: a causal
scan then still runs forward in the sequence). ``directions: 1`` drops eta ("One-SSM").
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn as nn

from .attention import SelfAttention
from .mamba import MambaMixer
from .selective_scan import ScanImpl


class DDSM(nn.Module):
    """tokens (B, L, dim) -> (B, L, dim). See the module docstring for the switches."""

    def __init__(self, dim: int, *, directions: Literal[1, 2] = 2, reverse: Literal["sequence", "channel"] = "sequence",
                 mixer: Literal["mamba", "attention"] = "mamba", d_state: int = 16, d_conv: int = 4,
                 expand: int = 2, scan_impl: ScanImpl = "auto") -> None:
        super().__init__()
        if directions not in (1, 2):
            raise ValueError(f"DDSM: directions must be 1 or 2, got {directions}")
        if reverse not in ("sequence", "channel"):
            raise ValueError(f"DDSM: reverse must be 'sequence' or 'channel', got {reverse!r}")
        self.directions, self.reverse = directions, reverse

        def branch() -> nn.Module:
            if mixer == "mamba":
                return MambaMixer(dim, d_state=d_state, d_conv=d_conv, expand=expand, scan_impl=scan_impl)
            if mixer == "attention":
                return SelfAttention(dim)
            raise ValueError(f"DDSM: mixer must be 'mamba' or 'attention', got {mixer!r}")

        self.forward_branch = branch()                                   # zeta
        self.backward_branch = branch() if directions == 2 else None     # eta

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        out = h + self.forward_branch(h)
        if self.backward_branch is not None:
            out = out + self.backward_output(h)
        return out

    def backward_output(self, h: torch.Tensor) -> torch.Tensor:
        """eta(reverse(H)) aligned with H's token order: (B, L, dim)."""
        if self.reverse == "sequence":
            return self.backward_branch(h.flip(1)).flip(1)
        return self.backward_branch(h.flip(-1))
