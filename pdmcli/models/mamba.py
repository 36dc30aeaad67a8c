"""The Mamba mixer (one selective-SSM branch of DDSM), as in Gu & Dao's Mamba block.

x (B, L, dim) -> in_proj -> [u, z] (each d_inner = expand * dim) ; u -> causal depthwise conv1d -> SiLU ->
x_proj -> [dt (dt_rank), B (d_state), C (d_state)] ; dt -> dt_proj (its bias is the softplus'd step bias) ;
y = selective_scan(u, dt, A = -exp(A_log), B, C, D, z) (y * SiLU(z) inside) -> out_proj -> (B, L, dim).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from pdmcli.ops.sync import avoid_syncs

from .frozen import derived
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
        A = derived(self, "A", lambda: -torch.exp(self.A_log.float()))  # once per sampling call (frozen.py)
        B, C = B.transpose(1, 2), C.transpose(1, 2)                          # (B, d_state, L)
        if not avoid_syncs(u.device):
            # Contiguous on the CPU, as they always were there (its einsum's kernel, hence its rounding, may
            # depend on the layout); the accelerator path reads the views (two copies fewer).
            B, C = B.contiguous(), C.contiguous()
        y = selective_scan(u, dt, A, B, C, self.D.float(), z, delta_bias=self.dt_proj.bias.float(),
                           delta_softplus=True, impl=self.scan_impl)
        return y


def pairable(first: nn.Module, second: nn.Module | None, device: torch.device) -> bool:
    """Whether two branches run as one (:func:`paired_ssm`): both Mamba mixers of the same shape and scan, on
    the accelerator path (:func:`pdmcli.ops.sync.avoid_syncs`), where kernel launches, not arithmetic, bound
    a network call. On the CPU the branches run one after the other, as they always did (same numbers)."""
    if not (isinstance(first, MambaMixer) and isinstance(second, MambaMixer) and avoid_syncs(device)):
        return False
    shape = lambda m: (m.d_inner, m.d_state, m.d_conv, m.dt_rank, m.scan_impl)  # noqa: E731
    return shape(first) == shape(second)


class _PairWeights(NamedTuple):
    """Two branches' SSM weights side by side (first's channels, then second's)."""

    conv_w: torch.Tensor        # (2 d_inner, 1, d_conv)
    conv_b: torch.Tensor        # (2 d_inner,)
    x_dt_w: torch.Tensor        # (2 r, d_inner, 1): x_proj's dt rows as a 1x1 convolution with two groups
    x_bc_w: torch.Tensor        # (2 (2N), d_inner, 1): its B and C rows likewise
    dt_w: torch.Tensor          # (2 d_inner, r, 1): dt_proj likewise
    dt_b: torch.Tensor          # (2 d_inner, 1) float32 (columns: the scan broadcasts them without a view)
    A: torch.Tensor             # (2 d_inner, N) float32, -exp(A_log)
    D: torch.Tensor             # (2 d_inner, 1) float32


def _pair_weights(first: MambaMixer, second: MambaMixer) -> _PairWeights:
    both = lambda get: torch.cat([get(first), get(second)])  # noqa: E731
    r = first.dt_rank
    return _PairWeights(both(lambda m: m.conv1d.weight), both(lambda m: m.conv1d.bias),
                        both(lambda m: m.x_proj.weight[:r])[:, :, None], both(lambda m: m.x_proj.weight[r:])[:, :, None],
                        both(lambda m: m.dt_proj.weight)[:, :, None], both(lambda m: m.dt_proj.bias).float()[:, None],
                        -torch.exp(both(lambda m: m.A_log).float()), both(lambda m: m.D).float()[:, None])


def paired_ssm(first: MambaMixer, second: MambaMixer, u1: torch.Tensor, z1: torch.Tensor, u2: torch.Tensor,
               z2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(first.ssm(u1, z1), second.ssm(u2, z2))``, all (B, d_inner, L), as one computation where
    :func:`pairable`: the two branches' channels concatenated (2 d_inner), their depthwise convolutions as
    one, their x_proj and dt_proj as 1x1 convolutions with two groups, one selective scan with B and C grouped
    by branch. The same arithmetic as the two calls up to float rounding, in about half the kernel launches
    (the scan's log2 L doubling steps are shared). Elsewhere the two calls."""
    if not pairable(first, second, u1.device):
        return first.ssm(u1, z1), second.ssm(u2, z2)
    y = _paired_ssm(first, second, torch.cat([u1, u2], dim=1), torch.cat([z1, z2], dim=1))
    return y[:, :first.d_inner], y[:, first.d_inner:]


def _paired_ssm(first: MambaMixer, second: MambaMixer, u: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """:func:`paired_ssm` on the concatenated channels: u, z (B, 2 d_inner, L) -> y (B, 2 d_inner, L)."""
    # The concatenated weights: once per sampling call (pdmcli.models.frozen), else at every call. The pair is
    # fixed (DDSM's two branches), so the first branch keys it.
    w = derived(first, "pair_ssm", lambda: _pair_weights(first, second))
    length = u.shape[-1]
    u = F.conv1d(u, w.conv_w, w.conv_b, padding=first.d_conv - 1, groups=u.shape[1])
    u = F.silu(u[..., :length])                                                  # (B, 2 d_inner, L), causal
    B, C = F.conv1d(u, w.x_bc_w, groups=2).unflatten(1, (2, -1)).chunk(2, dim=2)   # (B, 2, N, L) each
    dt = F.conv1d(F.conv1d(u, w.x_dt_w, groups=2), w.dt_w, groups=2)            # (B, 2 d_inner, L)
    # The step bias is added inside the scan, in float32 (under autocast the convolution's output is bf16).
    return selective_scan(u, dt, w.A, B, C, w.D, z, delta_bias=w.dt_b, delta_softplus=True, impl=first.scan_impl)


def paired_forward(first: nn.Module, second: nn.Module, x1: torch.Tensor,
                   x2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(first(x1), second(x2))`` for two mixer branches, x (B, L, dim) -> (B, L, dim) each. Where
    :func:`pairable` (and both have their own projections), the two in_proj and the two out_proj run as
    one batched matmul each around one :func:`paired_ssm`."""
    if not (pairable(first, second, x1.device) and first.in_proj is not None and second.in_proj is not None):
        return first(x1), second(x2)
    batch, length, dim = x1.shape
    d_inner = first.d_inner
    w_in = derived(first, "pair_in", lambda: torch.stack([first.in_proj.weight, second.in_proj.weight]).mT)
    xz = torch.bmm(torch.stack([x1, x2]).flatten(1, 2), w_in)                     # (2, B L, 2 d_inner)
    # -> (B, [u | z], [first | second] d_inner, L): u and z with both branches' channels side by side
    u, z = xz.view(2, batch, length, 2, d_inner).permute(1, 3, 0, 4, 2).reshape(
        batch, 2, 2 * d_inner, length).unbind(1)
    y = _paired_ssm(first, second, u, z)                                         # (B, 2 d_inner, L)
    w_out = derived(first, "pair_out", lambda: torch.stack([first.out_proj.weight, second.out_proj.weight]).mT)
    out = torch.bmm(y.view(batch, 2, d_inner, length).permute(1, 0, 3, 2).reshape(2, batch * length, d_inner),
                    w_out)                                                       # (2, B L, dim)
    return out.view(2, batch, length, dim).unbind(0)
