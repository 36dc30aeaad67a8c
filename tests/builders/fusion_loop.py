"""A stub denoiser that predicts a constant, and the fused sampling trajectory rolled by hand, for the tests
of DWS and BDM inside the sampling loop (tests/test_dws.py, tests/test_bdm.py)."""

from __future__ import annotations

from typing import Callable

import torch


class Const(torch.nn.Module):
    """A stub ε-predictor that returns a constant (so the trajectory is computable by hand); counts its calls."""

    def __init__(self, value):
        super().__init__()
        self.value = value
        self.calls = 0
        self.param = torch.nn.Parameter(torch.zeros(()))

    def encode_image(self, images):
        return None

    def forward(self, x, t, cond):
        self.calls += 1
        return torch.full_like(x, self.value)


def hand_rolled(scheduler, x: torch.Tensor, windows, eps_recon: float, eps_prior: float,
                fuse: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """The sampling loop written out for constant predictors: outside the windows the reconstruction steps
    alone; in a window both step from the same x and ``fuse(x_g, x_r)`` joins them. Deterministic schedulers
    only (no noise drawn in a step). Each trajectory steps with its own ``scheduler.chain()`` (a multistep
    solver's history): the reconstruction's until a fusion, the prior's in its window, a new one after a fusion."""
    starts = {w.start: w.length for w in windows}
    n = len(scheduler.timesteps)
    i = 0
    chain = scheduler.chain()
    while i < n:
        if i in starts:
            xr, xg = x.clone(), x.clone()
            chain_g = scheduler.chain()
            for j in range(i, i + starts[i]):
                t = int(scheduler.timesteps[j])
                xr = chain.step(torch.full_like(xr, eps_recon), t, xr)
                xg = chain_g.step(torch.full_like(xg, eps_prior), t, xg)
            x = fuse(xg, xr)
            chain = scheduler.chain()
            i += starts[i]
        else:
            x = chain.step(torch.full_like(x, eps_recon), int(scheduler.timesteps[i]), x)
            i += 1
    return x
