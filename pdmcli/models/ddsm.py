"""DDSM, the dual-directional state-space module (paper §3.3):

    DDSM(H) = H + zeta(H) + eta(reverse(H))          (``residual=False``, the reference: without the H)

zeta and eta are two mixer branches (Mamba by default, self-attention for the ``mixer: attention`` ablation).
``directions: 1`` drops eta ("One-SSM"). ``reverse`` chooses what eta sees:

* ``sequence`` (ours, the default): eta has its own parameters; the token order is reversed before eta and
  restored on its output, so eta scans the sequence from the last token to the first.
* ``reference``: the reference code's flip (its Mamba with ``bimamba_type="v4"``). One in_proj is *shared*:
  ``xz = in_proj(H)`` (2 * d_inner channels, the SSM input u then the gate z) and eta runs on ``xz`` flipped
  along the channels, so eta's SSM input is zeta's gate z (channels reversed) and eta's gate is zeta's SSM
  input u (reversed); eta has its own conv1d, x_proj, dt_proj, A and D; its output is flipped back on the
  channels, added to zeta's, and one shared out_proj maps the sum:
  ``out_proj(ssm_zeta(u, z) + flip(ssm_eta(flip(z), flip(u))))``. Both branches scan the sequence forward
  (causal); eta differs from zeta by what it scans (the gate projection), not by direction. Mamba only.
* ``channel-input``: eta has its own parameters and sees H with its channel axis flipped. Its own in_proj
  absorbs that permutation, so this is a second, independently parameterised forward scan.
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn as nn

from .attention import SelfAttention
from .mamba import MambaMixer, paired_forward, paired_ssm
from .selective_scan import ScanImpl

#: What eta sees (module docstring).
REVERSE_CHOICES = ("sequence", "reference", "channel-input")
Reverse = Literal["sequence", "reference", "channel-input"]


class DDSM(nn.Module):
    """tokens (B, L, dim) -> (B, L, dim). See the module docstring for the switches."""

    def __init__(self, dim: int, *, directions: Literal[1, 2] = 2, reverse: Reverse = "sequence",
                 mixer: Literal["mamba", "attention"] = "mamba", d_state: int = 16, d_conv: int = 4,
                 expand: int = 2, scan_impl: ScanImpl = "auto", residual: bool = True) -> None:
        super().__init__()
        self.residual = residual
        if directions not in (1, 2):
            raise ValueError(f"DDSM: directions must be 1 or 2, got {directions}")
        if reverse not in REVERSE_CHOICES:
            raise ValueError(f"DDSM: reverse must be one of {', '.join(REVERSE_CHOICES)}, got {reverse!r}")
        if reverse == "reference" and mixer != "mamba" and directions == 2:
            raise ValueError("DDSM: reverse 'reference' flips the Mamba in_proj's output; it needs mixer 'mamba'")
        self.directions, self.reverse = directions, reverse

        def branch(projections: bool = True) -> nn.Module:
            if mixer == "mamba":
                return MambaMixer(dim, d_state=d_state, d_conv=d_conv, expand=expand, scan_impl=scan_impl,
                                  projections=projections)
            if mixer == "attention":
                return SelfAttention(dim)
            raise ValueError(f"DDSM: mixer must be 'mamba' or 'attention', got {mixer!r}")

        self.forward_branch = branch()                                   # zeta
        # eta; under "reference" it has no projections of its own (it uses zeta's in_proj and out_proj).
        self.backward_branch = branch(reverse != "reference") if directions == 2 else None

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """h: (B, L, dim) -> (B, L, dim): ``H + zeta + eta``, or without ``H`` for ``residual=False``."""
        if self.backward_branch is None:
            parts = [self.forward_branch(h)]
        elif self.reverse == "reference":
            parts = [self.reference_mix(h)]
        elif self.reverse == "sequence":    # both branches in one computation where they can be (mamba.py)
            zeta, eta = paired_forward(self.forward_branch, self.backward_branch, h, h.flip(1))
            parts = [zeta, eta.flip(1)]
        else:
            parts = [self.forward_branch(h), self.backward_output(h)]
        # summed left to right from H, as before the switch existed: the same floats as older checkpoints saw
        out = h if self.residual else parts.pop(0)
        for part in parts:
            out = out + part
        return out

    def backward_output(self, h: torch.Tensor) -> torch.Tensor:
        """eta(reverse(H)) aligned with H's token order, for ``sequence`` and ``channel-input``: (B, L, dim)."""
        if self.reverse == "sequence":
            return self.backward_branch(h.flip(1)).flip(1)
        if self.reverse == "channel-input":
            return self.backward_branch(h.flip(-1))
        raise ValueError("DDSM: reverse 'reference' has no separate eta output (its branches share out_proj); "
                         "use reference_mix")

    def reference_mix(self, h: torch.Tensor) -> torch.Tensor:
        """zeta(H) + eta(H) with the reference's shared in_proj / out_proj and channel flip: (B, L, dim)."""
        zeta, eta = self.forward_branch, self.backward_branch
        xz = zeta.project_in(h)                                           # (B, 2 * d_inner, L): [u; z]
        u, z = xz.chunk(2, dim=1)
        u_b, z_b = xz.flip(1).chunk(2, dim=1)                             # flip(z), flip(u)
        y_zeta, y_eta = paired_ssm(zeta, eta, u, z, u_b, z_b)
        y = y_zeta + y_eta.flip(1)                                        # (B, d_inner, L)
        return zeta.out_proj(y.transpose(1, 2))
