"""Config sections of the diffusion process (``diffusion:``) and of sampling (``sample:``).

Plain dataclasses with typed fields and defaults; range checks raise ``ValueError`` in ``__post_init__``.
No torch import here (configs are loaded before anything heavy).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

#: The milestones of the reference code's fusion script (BDM's blending): training timesteps at which a fusion
#: window starts; DWS's reference schedule and BDM use them.
REFERENCE_MILESTONES = [936, 872, 128, 64, 32]

#: The values of ``sample.sampler`` (pdmcli/diffusion/schedulers.py builds each).
SAMPLERS = ("ddpm", "ddim", "dpm", "dpm-sde")
#: The values of ``sample.timestep_spacing`` (pdmcli/diffusion/schedulers.py's make_timesteps lays each).
SPACINGS = ("trailing", "leading", "linspace", "quadratic")


@dataclass
class DiffusionConfig:
    """The forward process, shared by training and sampling (reference: DDPM, 1000 linear steps 1e-5..8e-3).

    clip_sample: clip x̂_0 to ±clip_sample in each sampler step; 0 disables (the reference does not clip).
    variance: the DDPM posterior variance, ``fixed_small`` (β̃, the reference) or ``fixed_large`` (β).
    prediction: what the network outputs and is trained on: ``epsilon`` (the paper's noise prediction), ``sample``
    (x0) or ``v`` (sqrt(ᾱ) ε - sqrt(1 - ᾱ) x0); not in the paper, for the diagnostic ladder.
    """

    num_train_steps: int = 1000
    beta_start: float = 1e-5
    beta_end: float = 8e-3
    schedule: Literal["linear", "scaled_linear", "cosine"] = "linear"
    variance: Literal["fixed_small", "fixed_large"] = "fixed_small"
    clip_sample: float = 0.0
    prediction: Literal["epsilon", "sample", "v"] = "epsilon"

    def __post_init__(self) -> None:
        if self.num_train_steps < 2:
            raise ValueError(f"diffusion.num_train_steps must be >= 2, got {self.num_train_steps}")
        if not 0 < self.beta_start <= self.beta_end < 1:
            raise ValueError(f"diffusion: need 0 < beta_start <= beta_end < 1, got {self.beta_start}, "
                             f"{self.beta_end}")
        if self.schedule not in ("linear", "scaled_linear", "cosine"):
            raise ValueError(f"diffusion.schedule must be linear, scaled_linear or cosine, got {self.schedule!r}")
        if self.variance not in ("fixed_small", "fixed_large"):
            raise ValueError(f"diffusion.variance must be fixed_small or fixed_large, got {self.variance!r}")
        if self.clip_sample < 0:
            raise ValueError(f"diffusion.clip_sample must be >= 0 (0 = off), got {self.clip_sample}")
        if self.prediction not in ("epsilon", "sample", "v"):
            raise ValueError(f"diffusion.prediction must be epsilon, sample or v, got {self.prediction!r}")


@dataclass
class SampleConfig:
    """How ``pdm sample`` / ``pdm reconstruct`` draw point clouds.

    sampler: ``ddpm`` (ancestral, the reference), ``ddim`` (with ``eta``), ``dpm`` (DPM-Solver++(2M), a
    deterministic multistep solver) or ``dpm-sde`` (its stochastic variant; ``eta`` applies to ddim alone).
    steps: number of sampler steps; 0 means the full grid (num_train_steps) for ddpm, 50 for ddim and 25 for
    dpm / dpm-sde.
    timestep_spacing: how a reduced grid is laid over the training steps (see schedulers.make_timesteps).
    fusion: how the split's prior (when trained) is folded in: ``dws`` (the paper's DWS), ``bdm`` (BDM's random
    50/50 blending at the same milestones, what the reference's fusion script runs) or ``none`` (direct
    sampling); see diffusion/fusion.py. ``--dws`` / ``--no-dws`` stand for ``dws`` / ``none``.
    center_noise: subtract each initial noise cloud's mean (BDM's blending script does; pdm's default does not).
    dws_schedule: ``reference`` (fusion windows of ``dws_window`` steps starting at ``dws_milestones``) or
    ``paper`` (the prior runs along the whole trajectory, fused every ``dws_every`` steps); milestones, window
    and period are in *training* timesteps and are mapped onto the sampler's grid (diffusion/dws.py).
    seed: the base seed; each object's seed is derived from (seed, uid), so batching does not change results.
    limit: sample only the first ``limit`` test objects (0 = all).
    guidance: image guidance scale w (classifier-free style): each step uses eps_u + w (eps_c - eps_u), eps_u
    the same model with the image withheld; 1 = plain conditional sampling (one network call per step), > 1
    follows the photo more (two calls per step; needs a model trained with ``train.image_drop`` > 0).
    guidance_every: with guidance, the image-withheld call runs on every k-th reconstruction step only (1 = on
    each); the steps between reuse the last difference eps_c - eps_u, so a step costs one call instead of two.
    The difference changes slowly along a trajectory, so k = 2 keeps what guidance gives at 1.5 calls per step
    (measured in docs/benchmarks.md, section "Fast sampling").
    silhouette: silhouette guidance strength in [0, 1]: each reconstruction step moves its x̂_0 by this share
    of the step that fits the cloud's projection to the photo's mask (:mod:`pdmcli.geometry.silhouette`);
    0 = off. Needs the mask and the camera (every test object and framed photo has both).
    candidates: draw this many clouds per object and keep the one whose projection fits the photo's mask best
    (the highest silhouette IoU, :func:`pdmcli.geometry.silhouette.silhouette_iou`; PC²'s mask filtering); 1 =
    one draw. Costs that many times the sampling; the reference sets without a photo draw one.
    draws: each object's cloud is the union of this many independent draws of the model's ``num_points``
    points (draws x num_points points; draw 0 is the one-draw cloud, so its first num_points points are what
    ``draws: 1`` gives): a denser cloud from a model trained on fewer points, e.g. the paper's 4096 from a
    512-point model with 8. Every set draws them, the reference rows without a photo too (so the rows compare
    like with like). Costs that many times the sampling.
    threads: torch CPU threads while sampling (0 = the run's ``threads``). Sampling a batch runs faster on both
    cores of a 2-core CPU, where training a small model is faster on one (the top-level ``threads``;
    docs/benchmarks.md, "two threads for sampling, one for training"); how, not what: not part of the sample
    set's settings.
    condition: what the reconstruction is conditioned on: ``image`` (each object's own photo), ``swapped``
    (each object gets the photo, mask and camera of the next test object of its category: the "image swapped"
    reference row) or ``none`` (no photo: the split's prior alone, else the model with the image withheld:
    the "prior only" reference row).
    """

    sampler: Literal["ddpm", "ddim", "dpm", "dpm-sde"] = "ddpm"
    steps: int = 0
    eta: float = 0.0
    timestep_spacing: Literal["trailing", "leading", "linspace", "quadratic"] = "trailing"
    batch_size: int = 8
    seed: int = 42
    limit: int = 0
    fusion: Literal["dws", "bdm", "none"] = "dws"
    center_noise: bool = False
    dws_schedule: Literal["reference", "paper"] = "reference"
    dws_milestones: list[int] = field(default_factory=lambda: list(REFERENCE_MILESTONES))
    dws_window: int = 16
    dws_every: int = 32
    dws_delta: float = 1.0
    guidance: float = 1.0
    guidance_every: int = 1
    silhouette: float = 0.0
    candidates: int = 1
    draws: int = 1
    threads: int = 0
    condition: Literal["image", "swapped", "none"] = "image"

    def __post_init__(self) -> None:
        if isinstance(self.guidance, bool) or not isinstance(self.guidance, (int, float)) or \
                not 0 <= self.guidance <= 20:
            raise ValueError(f"sample.guidance must be a number in [0, 20] (1 = no guidance), got {self.guidance!r}")
        if isinstance(self.guidance_every, bool) or not isinstance(self.guidance_every, int) or \
                not 1 <= self.guidance_every <= 16:
            raise ValueError(f"sample.guidance_every must be an integer in [1, 16] (1 = both calls each step), got "
                             f"{self.guidance_every!r}")
        if isinstance(self.silhouette, bool) or not isinstance(self.silhouette, (int, float)) or \
                not 0 <= self.silhouette <= 1:
            raise ValueError(f"sample.silhouette must be a number in [0, 1] (0 = off), got {self.silhouette!r}")
        if isinstance(self.candidates, bool) or not isinstance(self.candidates, int) or \
                not 1 <= self.candidates <= 64:
            raise ValueError(f"sample.candidates must be an integer in [1, 64] (1 = one draw), got "
                             f"{self.candidates!r}")
        if isinstance(self.draws, bool) or not isinstance(self.draws, int) or not 1 <= self.draws <= 64:
            raise ValueError(f"sample.draws must be an integer in [1, 64] (1 = one draw per cloud), got "
                             f"{self.draws!r}")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(f"sample.threads must be an integer >= 0 (0 = the run's threads), got {self.threads!r}")
        if self.condition not in ("image", "swapped", "none"):
            raise ValueError(f"sample.condition must be image, swapped or none, got {self.condition!r}")
        if self.sampler not in SAMPLERS:
            raise ValueError(f"sample.sampler must be one of {', '.join(SAMPLERS)}, got {self.sampler!r}")
        if self.steps < 0:
            raise ValueError(f"sample.steps must be >= 0 (0 = the sampler's default), got {self.steps}")
        if self.eta < 0:
            raise ValueError(f"sample.eta must be >= 0, got {self.eta}")
        if self.timestep_spacing not in SPACINGS:
            raise ValueError(f"sample.timestep_spacing must be one of {', '.join(SPACINGS)}, "
                             f"got {self.timestep_spacing!r}")
        if self.batch_size < 1:
            raise ValueError(f"sample.batch_size must be >= 1, got {self.batch_size}")
        if self.limit < 0:
            raise ValueError(f"sample.limit must be >= 0 (0 = all), got {self.limit}")
        if self.fusion not in ("dws", "bdm", "none"):
            raise ValueError(f"sample.fusion must be dws, bdm or none, got {self.fusion!r}")
        if self.dws_schedule not in ("reference", "paper"):
            raise ValueError(f"sample.dws_schedule must be reference or paper, got {self.dws_schedule!r}")
        if any(m < 0 for m in self.dws_milestones):
            raise ValueError(f"sample.dws_milestones must be >= 0, got {self.dws_milestones}")
        if self.dws_window < 1 or self.dws_every < 1:
            raise ValueError(f"sample.dws_window and dws_every must be >= 1, got {self.dws_window}, "
                             f"{self.dws_every}")
        if self.dws_delta < 0:
            raise ValueError(f"sample.dws_delta must be >= 0, got {self.dws_delta}")

    def resolved_steps(self, num_train_steps: int) -> int:
        """The number of sampler steps ``steps`` stands for (0 -> the sampler's default)."""
        if self.steps:
            return min(self.steps, num_train_steps)
        if self.sampler == "ddpm":
            return num_train_steps
        return min(50 if self.sampler == "ddim" else 25, num_train_steps)
