"""BDM blending (Bayesian Diffusion Models, Xu et al. 2024): the fusion the reference code's fusion script
actually runs, beside DWS as ``sample.fusion: bdm`` (Table 5's "BDM sampling" row).

At each milestone window both models take the same ``x_t`` and run the window's steps (the windows of
:func:`pdmcli.diffusion.dws.milestone_windows`, the reference's 936, 872, 128, 64, 32 with 16 steps); then
every point of the fused cloud is taken whole from the prior's or the reconstruction's trajectory, each with
probability 1/2, independently per point and per sample (no weighting: a point is one cloud's or the other's).
The coin flips come from the sampler's generators (one per sample when given a list), so a seeded object's
cloud does not depend on its batch-mates, like its noise.

What is not BDM's here: its prior is PVD; pdm's is the split's own PDM prior (``pdm train --prior``), trained
like the reconstruction model, so the rows differ in the combination rule only.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch

from .config import REFERENCE_MILESTONES
from .dws import FusionWindow, milestone_windows
from .schedulers import GeneratorLike


def bdm_choice(shape: Sequence[int], generator: GeneratorLike = None) -> torch.Tensor:
    """Which cloud each point comes from: a (B, N) bool tensor, True = the prior's point, each True with
    probability 1/2. ``generator``: None (the global RNG), one generator, or one per sample (row b from
    ``generator[b]``); drawn on the CPU-side generator's device, like :func:`pdmcli.diffusion.schedulers.randn`."""
    B, N = (int(s) for s in shape)
    if generator is None or isinstance(generator, torch.Generator):
        device = generator.device if generator is not None else None
        return torch.randint(0, 2, (B, N), generator=generator, device=device) == 1
    gens = list(generator)
    if len(gens) != B:
        raise ValueError(f"bdm_choice: got {len(gens)} generators for a batch of {B}")
    return torch.stack([torch.randint(0, 2, (N,), generator=g, device=g.device) == 1 for g in gens])


def bdm_blend(x_g: torch.Tensor, x_r: torch.Tensor, generator: GeneratorLike = None) -> torch.Tensor:
    """Each point from the prior's cloud ``x_g`` or the reconstruction's ``x_r`` (B, N, 3) at random, 50/50:
    (B, N, 3), every row one of the two inputs' rows at the same index."""
    if x_g.shape != x_r.shape or x_g.ndim != 3 or x_g.shape[-1] != 3:
        raise ValueError(f"bdm_blend needs two (B, N, 3) clouds of one shape, got {tuple(x_g.shape)} and "
                         f"{tuple(x_r.shape)}")
    take_prior = bdm_choice(x_g.shape[:2], generator).to(x_g.device)
    return torch.where(take_prior.unsqueeze(-1), x_g, x_r)


class BDM(NamedTuple):
    """A grid-independent BDM blending plan (the fusion plan interface of :class:`pdmcli.diffusion.dws.DWS`:
    ``windows``, ``prior_steps``, ``fuse``). milestones, window: training timesteps, as DWS's ``reference``."""

    milestones: tuple[int, ...] = tuple(REFERENCE_MILESTONES)
    window: int = 16

    @classmethod
    def from_config(cls, cfg) -> "BDM":
        """From a :class:`pdmcli.diffusion.config.SampleConfig` (its ``dws_milestones`` and ``dws_window``: the
        windows both fusions share)."""
        return cls(tuple(int(m) for m in cfg.dws_milestones), int(cfg.dws_window))

    def windows(self, timesteps: torch.Tensor | Sequence[int], num_train_steps: int) -> list[FusionWindow]:
        return milestone_windows(timesteps, num_train_steps, self.milestones, self.window)

    def prior_steps(self, timesteps: torch.Tensor | Sequence[int], num_train_steps: int) -> int:
        return sum(w.length for w in self.windows(timesteps, num_train_steps))

    def fuse(self, x_g: torch.Tensor, x_r: torch.Tensor, generator: GeneratorLike = None) -> torch.Tensor:
        return bdm_blend(x_g, x_r, generator)
