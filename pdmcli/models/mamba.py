"""The Mamba mixer (one selective-SSM branch of DDSM), as in Gu & Dao's Mamba block.

x (B, L, dim) -> in_proj -> [u, z] (each d_inner = expand * dim) ; u -> causal depthwise conv1d -> SiLU ->
x_proj -> [dt (dt_rank), B (d_state), C (d_state)] ; dt -> dt_proj (its bias is the softplus'd step bias) ;
y = selective_scan(u, dt, A = -exp(A_log), B, C, D, z) (y * SiLU(z) inside) -> out_proj -> (B, L, dim).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .selective_scan import ScanImpl, selective_scan


class MambaMixer(nn.Module):
    """One selective-SSM branch. dim: model width; d_state: N; d_conv: causal conv width; expand: d_inner/dim;
    dt_rank: rank of the step projection (default ceil(dim / 16)); dt_min/dt_max/dt_init_floor: Mamba's
    initial step range; scan_impl: see :func:`pdmcli.models.selective_scan.selective_scan`; projections: False
    builds the branch without in_proj / out_proj (it then only runs :meth:`ssm` on another mixer's projections)."""

    def __init__(self, dim: int, *, d_state: int = 16, d_conv: int = 4, expand: int = 2, dt_rank: int | None = None,
                 dt_min: float = 1e-3, dt_max: float = 0.1, dt_init_floor: float = 1e-4,
                 scan_impl: ScanImpl = "auto", projections: bool = True) -> None:
        super().__init__()
        self.dim, self.d_state, self.d_conv = dim, d_state, d_conv
        self.d_inner = expand * dim
        self.dt_rank = dt_rank if dt_rank is not None else math.ceil(dim / 16)
        self.scan_impl = scan_impl
        # projections=False: no in_proj / out_proj of its own; a caller that shares another mixer's
        # projections drives :meth:`ssm` directly (DDSM's ``reverse: reference``).
        self.in_proj = nn.Linear(dim, 2 * self.d_inner, bias=False) if projections else None
        self.conv1d = nn.Conv1d(self.d_inner, self.d_inner, d_conv, groups=self.d_inner, padding=d_conv - 1)
        self.x_proj = nn.Linear(self.d_inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, self.d_inner, bias=True)
        self.out_proj = nn.Linear(self.d_inner, dim, bias=False) if projections else None

        # Mamba's step initialisation: weights ~ U(+-dt_rank^-0.5); bias = softplus^-1(dt) with dt log-uniform
        # in [dt_min, dt_max], so that softplus(bias) starts in that range.
        bound = self.dt_rank ** -0.5
        nn.init.uniform_(self.dt_proj.weight, -bound, bound)
        dt = torch.exp(torch.rand(self.d_inner) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        dt = dt.clamp(min=dt_init_floor)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus
        # S4D-real initialisation A = -(1, 2, ..., N) per channel, stored as log for positivity of -A.
        A = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(self.d_inner, 1)
        self.A_log = nn.Parameter(torch.log(A))
        self.D = nn.Parameter(torch.ones(self.d_inner))
        # The optimiser (pdmcli.train.optim) excludes parameters carrying this flag from weight decay, as
        # Mamba does for A_log and D.
        self.A_log._no_weight_decay = True
        self.D._no_weight_decay = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, L, dim) -> (B, L, dim). Causal: output l depends on inputs 0..l only."""
        if self.in_proj is None or self.out_proj is None:
            raise ValueError("MambaMixer: built with projections=False; call ssm() with another mixer's in_proj")
        u, z = self.project_in(x).chunk(2, dim=1)                           # (B, d_inner, L) each
        return self.out_proj(self.ssm(u, z).transpose(1, 2))

    def project_in(self, x: torch.Tensor) -> torch.Tensor:
        """in_proj: x (B, L, dim) -> xz (B, 2 * d_inner, L), the SSM input u then the gate z on the channels."""
        return self.in_proj(x).transpose(1, 2)

    def ssm(self, u: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Everything between in_proj and out_proj: u, z (B, d_inner, L) -> y (B, d_inner, L), causal in L."""
        length = u.shape[-1]
        u = F.silu(self.conv1d(u)[..., :length])                            # causal: drop the right padding
        dt, B, C = self.x_proj(u.transpose(1, 2)).split([self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = (dt @ self.dt_proj.weight.T).transpose(1, 2)                   # (B, d_inner, L), bias in the scan
        A = -torch.exp(self.A_log.float())
        y = selective_scan(u, dt, A, B.transpose(1, 2).contiguous(), C.transpose(1, 2).contiguous(), self.D.float(),
                           z, delta_bias=self.dt_proj.bias.float(), delta_softplus=True, impl=self.scan_impl)
        return y
