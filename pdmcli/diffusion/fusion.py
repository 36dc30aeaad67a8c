"""The fusion choice of sampling (``sample.fusion``): which rule folds the split's prior into the
reconstruction's trajectory, and when.

* ``dws``: Dynamic Weighted Sampling, the paper's rule (:mod:`pdmcli.diffusion.dws`);
* ``bdm``: BDM's blending, what the reference code's fusion script runs (:mod:`pdmcli.diffusion.bdm`);
* ``none``: the reconstruction model alone ("direct sampling").

A fusion plan is any object with ``windows(timesteps, num_train_steps) -> [FusionWindow]`` (when both models
run), ``prior_steps(timesteps, num_train_steps)`` and ``fuse(x_g, x_r, generator) -> x`` (how the two clouds
at a window's end become one); :func:`pdmcli.diffusion.sampling.sample` takes one as ``fusion=``.
"""

from __future__ import annotations

from typing import Any, Protocol, Sequence

import torch

from .dws import FusionWindow

#: The values of ``sample.fusion``.
FUSIONS = ("dws", "bdm", "none")


class FusionPlan(Protocol):
    def windows(self, timesteps: torch.Tensor | Sequence[int], num_train_steps: int) -> list[FusionWindow]: ...

    def prior_steps(self, timesteps: torch.Tensor | Sequence[int], num_train_steps: int) -> int: ...

    def fuse(self, x_g: torch.Tensor, x_r: torch.Tensor, generator: Any = None) -> torch.Tensor: ...


def fusion_plan(sample_cfg: Any) -> FusionPlan | None:
    """The plan of a :class:`~pdmcli.diffusion.config.SampleConfig`'s ``fusion`` (None for ``none``)."""
    from .bdm import BDM
    from .dws import DWS

    kind = sample_cfg.fusion
    if kind == "dws":
        return DWS.from_config(sample_cfg)
    if kind == "bdm":
        return BDM.from_config(sample_cfg)
    if kind == "none":
        return None
    raise ValueError(f"sample.fusion must be one of {', '.join(FUSIONS)}, got {kind!r}")
