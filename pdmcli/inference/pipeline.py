"""``SamplingPipeline``: the one place where the trained networks, the scheduler, the fusion of the prior and the
Condition meet (diffusers-style: built once, then one call per batch).

    pipe = SamplingPipeline.from_models(recon, prior, cfg.sample)        # TrainedModels + a SampleConfig
    cond, prior_cond = pipe.conditions(batch)                             # a collated batch on the device
    res = pipe.sample(cond, [generator_for(seed, uid) for uid in batch["uid"]], prior_cond=prior_cond)
    res.points   # (B, N, 3) in the training clouds' units; res.nfe: network evaluations per sample

``pdm sample`` (``stages/sample.py``), ``pdm reconstruct`` (:class:`~pdmcli.inference.reconstructor.
Reconstructor`), the trainer's validation CD and ``bench/release/gpu.py`` sample through it. It holds:

* the network whose trajectory is the output and its point count: the reconstruction model, or the split's
  prior for ``condition: none`` (the "prior alone" reference);
* the scheduler with its grid set (:func:`pdmcli.diffusion.sampling.scheduler_for`: the scheduler keeps no state
  between calls, so one serves every batch);
* the fusion: a prior network and its plan (DWS / BDM, :mod:`pdmcli.diffusion.fusion`), or none;
* guidance (image and silhouette), centred noise and the CUDA-graph mode of :func:`pdmcli.diffusion.sampling.sample`;
* the number of candidates per object (``sample.candidates``): K draws, the one whose projection fits the photo's
  mask best kept (:meth:`sample`);
* the number of draws per cloud (``sample.draws``): D independent draws joined into one cloud of D x N points
  (:meth:`sample`);
* the Condition builders: from a collated data batch (:meth:`conditions`) and from framed photos
  (:meth:`photo_conditions`).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import torch

from ..diffusion.fusion import FusionPlan, fusion_plan
from ..diffusion.seeding import derive_seed
from ..geometry.silhouette import silhouette_iou
from ..diffusion.sampling import SampleResult, prepare_condition, sample, scheduler_for
from ..models.conditioning import Condition, condition_from_batch

#: How the output network is conditioned: ``image`` (the photo, the reconstruction model), ``prior`` (the
#: split's prior alone: at most a category), ``withheld`` (the reconstruction model with the image withheld).
MODES = ("image", "prior", "withheld")


class SamplingPipeline:
    """model: the output network ``model(x_t (B,N,3), t (B,), cond) -> (B,N,3)``; scheduler: a DDPM/DDIM
    scheduler with its grid set; num_points: N. prior, fusion: the prior network and its plan, both or neither.
    mode: one of :data:`MODES`. use_category / prior_use_category: whether the model's / the prior's Condition
    carries the category (the network embeds categories). guidance, guidance_every, silhouette, center_noise,
    graphs: as
    :func:`pdmcli.diffusion.sampling.sample`. candidates: draws per object in ``image`` mode (the best fit to the
    mask kept; the modes without a photo draw one). draws: independent draws joined into each cloud, in every
    mode (each of them the best of ``candidates``)."""

    def __init__(self, model: torch.nn.Module, scheduler: Any, num_points: int, *,
                 prior: torch.nn.Module | None = None, fusion: FusionPlan | None = None, mode: str = "image",
                 use_category: bool = False, prior_use_category: bool = False, guidance: float = 1.0,
                 guidance_every: int = 1, center_noise: bool = False, graphs: str = "auto", silhouette: float = 0.0,
                 candidates: int = 1, draws: int = 1) -> None:
        if (prior is None) != (fusion is None):
            raise ValueError("SamplingPipeline: fusion needs both a prior network and a fusion plan (or neither)")
        if mode not in MODES:
            raise ValueError(f"SamplingPipeline: mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.model, self.scheduler, self.num_points = model, scheduler, int(num_points)
        self.prior, self.fusion, self.mode = prior, fusion, mode
        self.use_category, self.prior_use_category = use_category, prior_use_category
        self.guidance, self.center_noise, self.graphs = float(guidance), bool(center_noise), graphs
        self.guidance_every = int(guidance_every)
        if int(candidates) < 1:
            raise ValueError(f"SamplingPipeline: candidates must be >= 1, got {candidates}")
        if int(draws) < 1:
            raise ValueError(f"SamplingPipeline: draws must be >= 1, got {draws}")
        self.silhouette = float(silhouette)
        # Without the photo there is no mask to choose by: one draw.
        self.candidates = int(candidates) if mode == "image" else 1
        # Every mode joins as many draws, so the reference rows' clouds are as dense as the model's.
        self.draws = int(draws)

    @classmethod
    def from_models(cls, recon: Any, prior: Any, sample_cfg: Any, *, condition: str = "image",
                    graphs: str = "auto") -> "SamplingPipeline":
        """The pipeline of ``pdm sample`` / ``pdm reconstruct`` for loaded models (:class:`~pdmcli.inference.
        loading.TrainedModel`; ``prior`` None: no fusion) and a :class:`~pdmcli.diffusion.config.SampleConfig`
        (sampler, steps, fusion, guidance, silhouette, center_noise). condition: ``image``, or ``none``: the prior
        alone when there is one, else the reconstruction model with the image withheld (both without guidance;
        ``swapped`` is ``image`` here: the photos are swapped in the data)."""
        scheduler = scheduler_for(recon.diffusion, sample_cfg)
        draws = getattr(sample_cfg, "draws", 1)
        prior_cat = prior is not None and prior.arch.num_categories > 0
        if condition == "none" and prior is not None:
            return cls(prior.model, scheduler, prior.arch.num_points, mode="prior", use_category=prior_cat,
                       center_noise=sample_cfg.center_noise, graphs=graphs, draws=draws)
        if condition == "none":
            return cls(recon.model, scheduler, recon.arch.num_points, mode="withheld",
                       use_category=recon.arch.num_categories > 0, center_noise=sample_cfg.center_noise,
                       graphs=graphs, draws=draws)
        plan = fusion_plan(sample_cfg) if prior is not None else None
        return cls(recon.model, scheduler, recon.arch.num_points, prior=prior.model if plan is not None else None,
                   fusion=plan, use_category=recon.arch.num_categories > 0,
                   prior_use_category=prior_cat and plan is not None, guidance=sample_cfg.guidance,
                   guidance_every=getattr(sample_cfg, "guidance_every", 1),
                   silhouette=sample_cfg.silhouette, candidates=sample_cfg.candidates,
                   center_noise=sample_cfg.center_noise, graphs=graphs, draws=draws)

    @property
    def fused(self) -> bool:
        """Whether a prior is fused into the trajectory."""
        return self.prior is not None

    @property
    def steps(self) -> int:
        """Grid steps per sample."""
        return len(self.scheduler.timesteps)

    def conditions(self, batch: Any) -> tuple[Condition | None, Condition | None]:
        """``(cond, prior_cond)`` of a collated batch already on the device (``image`` (B,3,H,W), ``camera``,
        ``mask``, ``category`` (B,)): the output network's Condition and the fused prior's (its category only,
        or None for a prior without categories)."""
        if self.mode == "prior":
            return condition_from_batch(batch, conditioning="none", use_category=self.use_category), None
        cond = condition_from_batch(batch, conditioning="image", use_category=self.use_category)
        if self.mode == "withheld":
            images = batch["image"]
            cond = cond._replace(keep_image=torch.zeros(images.shape[0], dtype=torch.bool, device=images.device))
        pcond = (condition_from_batch(batch, conditioning="none", use_category=True)
                 if self.prior_use_category else None)
        return cond, pcond

    def photo_conditions(self, images: torch.Tensor, masks: torch.Tensor, camera: Any,
                         categories: torch.Tensor) -> tuple[Condition, Condition | None]:
        """``(cond, prior_cond)`` of framed photos: images (B, 3, H, W) in [0, 1], masks (B, 1, H, W), camera:
        the B crops' Camera (normalisation folded in), categories (B,) int64 (any value when unused)."""
        cond = Condition(images=images, features=None, camera=camera, mask=masks,
                         category=categories if self.use_category else None)
        return cond, (Condition(category=categories) if self.prior_use_category else None)

    def sample(self, cond: Condition | None, generators: Sequence[torch.Generator], *,
               prior_cond: Condition | None = None, fuse: bool = True,
               progress: Callable[[int, int], None] | None = None) -> SampleResult:
        """B clouds, one per generator (each sample's noise, fusion coin flips included, from its own).
        fuse False: this call without the prior (a photo whose category a category prior would need).

        With ``candidates`` K > 1 (and a Condition with the mask and camera), each object is drawn K times, the
        first draw from its generator, draw k from a generator seeded with ``(its initial seed, "candidate",
        k)``, and the draw with the highest silhouette IoU against the mask is kept (the first on a tie);
        ``nfe`` then counts the network calls of all K draws and ``candidate`` says which draw was kept.

        With ``draws`` D > 1, each cloud is D such draws joined: points (B, D x N, 3), draw 0 (its first N
        points) from the object's generator, draw d from one seeded with ``(its initial seed, "draw", d)``;
        ``nfe`` counts all of them and ``candidate`` is (B, D) (with K > 1). Independent draws of one photo
        share what the photo decides and not their noise, and D x N points cover the surface more densely
        than N."""
        prior = self.prior if fuse else None
        gens = list(generators)
        if self.draws == 1 and self.candidates == 1:
            return self._best_of(cond, gens, prior, prior_cond, progress)
        # The photo is encoded once for all draws and candidates (sample() encodes only a Condition without
        # features).
        cond = prepare_condition(self.model, cond)
        if prior is not None:
            prior_cond = prepare_condition(prior, prior_cond)
        if self.draws == 1:
            return self._best_of(cond, gens, prior, prior_cond, progress)
        parts = [self._best_of(cond, gens if d == 0 else [derived_generator(g, "draw", d) for g in gens], prior,
                               prior_cond, progress) for d in range(self.draws)]
        kept = (torch.stack([p.candidate for p in parts], dim=1)
                if all(p.candidate is not None for p in parts) else None)
        return SampleResult(torch.cat([p.points for p in parts], dim=1), sum(p.nfe for p in parts), kept)

    def _best_of(self, cond: Condition | None, gens: list[torch.Generator], prior: torch.nn.Module | None,
                 prior_cond: Condition | None, progress: Callable[[int, int], None] | None) -> SampleResult:
        """One draw per object: the best of ``candidates`` by the silhouette when there are several and the
        Condition has the mask and camera (:meth:`sample`), else the plain draw from ``gens``. With several,
        ``cond`` and ``prior_cond`` come prepared (the photo encoded once, by :meth:`sample`)."""

        def draw(g: list[torch.Generator]) -> SampleResult:
            return sample(self.model, self.scheduler, cond, self.num_points, prior=prior,
                          prior_cond=prior_cond if prior is not None else None,
                          fusion=self.fusion if prior is not None else None, generator=g,
                          center_noise=self.center_noise, progress=progress, guidance=self.guidance,
                          guidance_every=self.guidance_every,
                          graphs=self.graphs, silhouette=self.silhouette)

        if self.candidates == 1 or cond is None or cond.mask is None or cond.camera is None:
            return draw(gens)
        best = draw(gens)
        best_iou = silhouette_iou(best.points, cond.camera, cond.mask)
        points, kept, nfe = best.points, torch.zeros(len(gens), dtype=torch.long), best.nfe
        for k in range(1, self.candidates):
            res = draw([candidate_generator(g, k) for g in gens])
            iou = silhouette_iou(res.points, cond.camera, cond.mask)
            better = iou > best_iou
            points = torch.where(better.to(points.device)[:, None, None], res.points, points)
            kept = torch.where(better.cpu(), torch.full_like(kept, k), kept)
            best_iou = torch.maximum(best_iou, iou)
            nfe += res.nfe
        return SampleResult(points, nfe, kept)


def derived_generator(generator: torch.Generator, tag: str, k: int) -> torch.Generator:
    """A fresh generator on ``generator``'s device seeded from its initial seed, ``tag`` and ``k``: a pure
    function of the object's seed, not of the batch."""
    g = torch.Generator(device=generator.device)
    g.manual_seed(derive_seed(int(generator.initial_seed()), tag, int(k)))
    return g


def candidate_generator(generator: torch.Generator, k: int) -> torch.Generator:
    """The generator of candidate ``k`` of an object whose first candidate uses ``generator``."""
    return derived_generator(generator, "candidate", k)
