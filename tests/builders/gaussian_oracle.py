"""The exact noise predictor for Gaussian data: the closed-form twin the sampler tests solve against."""

from __future__ import annotations

import torch


class GaussianOracle(torch.nn.Module):
    """The exact ε-predictor for 1-D Gaussian data N(mu, s²) in each coordinate:
    E[ε | x_t] = sqrt(1-ᾱ)(x_t - sqrt(ᾱ) mu) / (ᾱ s² + 1 - ᾱ)."""

    def __init__(self, sched, mu, s):
        super().__init__()
        self.abar, self.mu, self.s2 = sched.alphas_cumprod, mu, s * s

    def encode_image(self, images):
        return None

    def forward(self, x, t, cond):
        a = self.abar[t].to(x.dtype).view(-1, 1, 1)
        return (1 - a).sqrt() * (x - a.sqrt() * self.mu) / (a * self.s2 + 1 - a)
