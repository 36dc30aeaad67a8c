"""Dynamic Weighted Sampling (DWS): fusing a generative prior's trajectory into the reconstruction's.

Paper eq. (weight) and (weight_fusion): for corresponding points of the prior's cloud ``x_g`` and the
reconstruction's ``x_r``, ``w_j = sigmoid(δ ||x_g,j - x_r,j||²)`` and ``x̂_j = w_j x_g,j + (1 - w_j) x_r,j``.
Points correspond by index because both branches start a fusion window from the same tensor (docs/design.md §4).
Note that w >= 1/2 always: the farther the branches drift apart, the more the prior is trusted.

When the fusion happens is a list of :class:`FusionWindow` on the *sampler's grid*: at grid index ``start``
both models take the current ``x_t``, each runs ``length`` sampler steps, and the results are fused into the
state at grid index ``start + length``. Two schedules (:class:`DWS`):

* ``reference`` (the milestones of the reference code's fusion script): windows of ``window`` = 16 training
  steps starting at the training timesteps ``milestones`` = 936, 872, 128, 64, 32; between windows only the
  reconstruction model runs.
* ``paper`` ("fusion every 32 steps"): the prior runs along the whole trajectory in windows of ``every`` = 32
  training steps, and the two are fused at the end of each window.

Mapping onto a reduced grid (DDIM with n < T steps, or DDPM with a strided grid): a milestone ``m`` starts
at the first grid index whose timestep is < m (the first step taken below the milestone); a length of ``L``
training steps becomes ``max(1, round(L · n / T))`` grid steps, so a window covers about the same span of
noise levels on every grid. Windows are clipped to the end of the grid, and a window that would overlap the
previous one starts where that one ends (an empty one is dropped). On the full 1000-step grid this is the
reference's fusion script (BDM's ``main_blending.py``, which the reference calls) step for step: the window of
milestone ``m`` runs the timesteps ``m - 1 .. m - 16`` (grid indices ``1000 - m ..``; 936 -> index 64). The
same windows serve BDM's blending (:mod:`pdmcli.diffusion.bdm`), which differs only in how it combines.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch

from .config import REFERENCE_MILESTONES


def dws_weights(x_g: torch.Tensor, x_r: torch.Tensor, delta: float) -> torch.Tensor:
    """Per-point fusion weight of the prior, ``sigmoid(delta · ||x_g - x_r||²)``.

    x_g, x_r: (B, N, 3) clouds of the prior and the reconstruction with corresponding points. -> (B, N).
    """
    if x_g.shape != x_r.shape or x_g.ndim != 3 or x_g.shape[-1] != 3:
        raise ValueError(f"dws_weights needs two (B, N, 3) clouds of one shape, got {tuple(x_g.shape)} and "
                         f"{tuple(x_r.shape)}")
    d2 = (x_g - x_r).pow(2).sum(dim=-1)
    return torch.sigmoid(delta * d2)


def dws_weights_naive(x_g: torch.Tensor, x_r: torch.Tensor, delta: float) -> torch.Tensor:
    """Point-by-point twin of :func:`dws_weights` (1 / (1 + exp(-δ d²)) with explicit loops), for tests."""
    B, N, _ = x_g.shape
    out = torch.empty(B, N, dtype=x_g.dtype)
    for b in range(B):
        for j in range(N):
            d2 = sum(float(x_g[b, j, k] - x_r[b, j, k]) ** 2 for k in range(3))
            out[b, j] = 1.0 / (1.0 + torch.exp(torch.tensor(-delta * d2, dtype=torch.float64)).item())
    return out


def dws_fuse(x_g: torch.Tensor, x_r: torch.Tensor, delta: float) -> torch.Tensor:
    """``w x_g + (1 - w) x_r`` per point with ``w = dws_weights(x_g, x_r, delta)``. (B, N, 3) -> (B, N, 3)."""
    w = dws_weights(x_g, x_r, delta).unsqueeze(-1)
    return w * x_g + (1 - w) * x_r


class FusionWindow(NamedTuple):
    """Both models run grid steps ``start .. start + length - 1`` from the same x, then their clouds fuse."""

    start: int
    length: int


class DWS(NamedTuple):
    """A grid-independent DWS plan; :meth:`windows` lays it onto a sampler's timestep grid.

    schedule: ``reference`` or ``paper``. milestones: training timesteps at which ``reference`` windows start.
    window: ``reference`` window length, training steps. every: ``paper`` fusion period, training steps.
    delta: the sensitivity δ of the weight.
    """

    schedule: str = "reference"
    milestones: tuple[int, ...] = tuple(REFERENCE_MILESTONES)
    window: int = 16
    every: int = 32
    delta: float = 1.0

    @classmethod
    def reference(cls, delta: float = 1.0) -> "DWS":
        """The reference code's schedule: milestones 936, 872, 128, 64, 32, windows of 16 steps."""
        return cls("reference", tuple(REFERENCE_MILESTONES), 16, 32, delta)

    @classmethod
    def paper(cls, delta: float = 1.0) -> "DWS":
        """The paper's schedule: the prior runs throughout, fused every 32 steps."""
        return cls("paper", tuple(REFERENCE_MILESTONES), 16, 32, delta)

    @classmethod
    def from_config(cls, cfg) -> "DWS":
        """From a :class:`pdmcli.diffusion.config.SampleConfig` (its ``dws_*`` fields)."""
        return cls(cfg.dws_schedule, tuple(int(m) for m in cfg.dws_milestones), int(cfg.dws_window),
                   int(cfg.dws_every), float(cfg.dws_delta))

    def windows(self, timesteps: torch.Tensor | Sequence[int], num_train_steps: int) -> list[FusionWindow]:
        """The fusion windows on the grid ``timesteps`` (descending training timesteps), in order."""
        n = len(timesteps)
        if self.schedule == "paper":
            period = grid_length(self.every, n, num_train_steps)
            return [FusionWindow(s, min(period, n - s)) for s in range(0, n, period)]
        if self.schedule != "reference":
            raise ValueError(f"unknown DWS schedule {self.schedule!r}; expected reference or paper")
        return milestone_windows(timesteps, num_train_steps, self.milestones, self.window)

    def prior_steps(self, timesteps: torch.Tensor | Sequence[int], num_train_steps: int) -> int:
        """How many grid steps the prior runs (its share of the NFE per sample)."""
        return sum(w.length for w in self.windows(timesteps, num_train_steps))

    def fuse(self, x_g: torch.Tensor, x_r: torch.Tensor, generator=None) -> torch.Tensor:
        """The fusion rule at the end of a window (:func:`dws_fuse`; deterministic, ``generator`` unused)."""
        return dws_fuse(x_g, x_r, self.delta)


def grid_length(train_steps: int, n: int, num_train_steps: int) -> int:
    """``train_steps`` training steps as a number of steps of an ``n``-step grid (at least 1)."""
    return max(1, round(train_steps * n / num_train_steps))


def milestone_windows(timesteps: torch.Tensor | Sequence[int], num_train_steps: int, milestones: Sequence[int],
                      window: int) -> list[FusionWindow]:
    """Windows of ``window`` training steps starting at the training timesteps ``milestones``, laid on the grid
    ``timesteps`` (descending) as the module docstring says: the reference's (BDM's) schedule."""
    ts = [int(t) for t in timesteps]
    n = len(ts)
    if n == 0:
        return []
    length = grid_length(window, n, num_train_steps)
    starts = []
    for m in sorted(set(milestones), reverse=True):                  # high noise first, like the grid
        idx = next((i for i, t in enumerate(ts) if t < m), None)
        if idx is not None:
            starts.append(idx)
    out: list[FusionWindow] = []
    end = 0
    for s in sorted(set(starts)):
        s = max(s, end)
        stop = min(s + length, n)
        if stop > s:
            out.append(FusionWindow(s, stop - s))
            end = stop
    return out
