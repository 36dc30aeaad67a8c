"""A stub denoiser whose prediction depends on whether the image is kept, for the tests of image guidance in the
sampling loop (tests/test_instance.py, tests/test_fast_sampling.py)."""

from __future__ import annotations

from typing import Callable

import torch

Eps = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class Guided(torch.nn.Module):
    """``cond_eps(x, t)`` (x (B, N, 3), t (B, 1, 1) float) with the image, ``uncond_eps(x, t)`` without it (a
    Condition whose ``keep_image`` is False, or no Condition: the prior's calls); counts its calls."""

    def __init__(self, cond_eps: Eps, uncond_eps: Eps):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.cond_eps, self.uncond_eps = cond_eps, uncond_eps
        self.calls = 0

    def encode_image(self, images):
        return None

    def forward(self, x, t, cond):
        self.calls += 1
        kept = None if cond is None else cond.keep_image
        keep = torch.ones(x.shape[0], dtype=torch.bool) if kept is None else kept
        tt = t.float()[:, None, None]
        return torch.where(keep[:, None, None], self.cond_eps(x, tt), self.uncond_eps(x, tt))
