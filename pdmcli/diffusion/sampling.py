"""The sampling loop: the one place where a denoiser and a scheduler meet.

``sample`` runs the reverse process of ``scheduler`` (whose grid was chosen with ``set_timesteps``) with the
ε-predicting ``model``, optionally fusing a generative ``prior`` into the trajectory by a fusion plan (DWS or
BDM blending: :mod:`pdmcli.diffusion.fusion`). Image features are computed once, before the loop, with
``model.encode_image``; the steps reuse them. During the loop the weights are frozen
(:func:`pdmcli.models.frozen.frozen_weights`: what a layer derives from its weights is derived once), and on
CUDA each network's call is replayed from a CUDA graph (:class:`pdmcli.diffusion.graphs.GraphedCall`,
``graphs="auto"``), so a step costs one launch per network instead of hundreds.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import torch

from .fusion import FusionPlan
from .graphs import GraphedCall
from ..geometry.silhouette import silhouette_step
from ..models.frozen import frozen_weights
from .schedulers import GeneratorLike, randn

ProgressFn = Callable[[int, int], None]


class SampleResult(NamedTuple):
    """points: (B, N, 3) samples in the units of the training clouds. nfe: network evaluations per sample
    (reconstruction-model steps + prior steps). candidate: (B,) int64, which of several draws per object was
    kept (:class:`~pdmcli.inference.pipeline.SamplingPipeline` with ``candidates`` > 1), else None."""

    points: torch.Tensor
    nfe: int
    candidate: torch.Tensor | None = None


def _model_device(model: torch.nn.Module) -> torch.device:
    p = next(iter(model.parameters()), None)
    return p.device if p is not None else torch.device("cpu")


def prepare_condition(model: torch.nn.Module, cond: Any) -> Any:
    """Compute what depends on the image only once per image, not once per denoising step: fill
    ``cond.features`` with ``model.encode_image(cond.images)`` and, for a model with
    ``use_distance_transform``, ``cond.distance`` from the mask, where missing."""
    if cond is None or getattr(cond, "images", None) is None:
        return cond
    if getattr(cond, "features", None) is None:
        with torch.no_grad():
            cond = cond._replace(features=model.encode_image(cond.images))
    if (getattr(getattr(model, "cfg", None), "use_distance_transform", False) and cond.mask is not None
            and cond.distance is None):
        from pdmcli.models.conditioning import mask_distance

        cond = cond._replace(distance=mask_distance(cond.mask.float()))
    return cond


@torch.no_grad()
def sample(model: torch.nn.Module, scheduler, cond: Any, num_points: int, *, prior: torch.nn.Module | None = None,
           prior_cond: Any = None, fusion: FusionPlan | None = None, generator: GeneratorLike = None,
           batch_size: int | None = None, x_T: torch.Tensor | None = None, center_noise: bool = False,
           progress: ProgressFn | None = None, guidance: float = 1.0, guidance_every: int = 1,
           graphs: str = "auto", silhouette: float = 0.0) -> SampleResult:
    """Draw ``B`` point clouds of ``num_points`` points.

    model: denoiser ``model(x_t (B,N,3), t (B,) int64, cond) -> (B,N,3)`` with ``encode_image``, predicting
    what ``scheduler.prediction_type`` says (the prior too: DWS needs both trained alike).
    scheduler: a DDPM / DDIM / DPM-Solver scheduler; its current grid (``set_timesteps``) is used, and each
    trajectory steps with its own :meth:`~pdmcli.diffusion.schedulers._Scheduler.chain` (``scheduler`` itself
    keeps no state, so one serves every call).
    cond: the model's ``Condition`` (batch B) or None (an unconditional model; then give ``batch_size`` or a
    list of generators). prior, prior_cond: the generative prior and its condition (None for a truly
    unconditional prior); used only with ``fusion``, a plan of :mod:`pdmcli.diffusion.fusion` (a
    :class:`~pdmcli.diffusion.dws.DWS` or :class:`~pdmcli.diffusion.bdm.BDM`).
    generator: one generator or one per sample (then each sample's result, BDM's coin flips included, does not
    depend on its batch-mates). x_T: (B, N, 3) initial noise, drawn from ``generator`` when None.
    center_noise: subtract each drawn noise cloud's mean (BDM's script; not applied to a given ``x_T``).
    progress: called as ``progress(done_steps, total_steps)`` after each grid step.
    guidance: image guidance scale w; != 1 makes each reconstruction step eps_u + w (eps_c - eps_u), with eps_u
    the model's prediction with the image withheld (``Condition.keep_image`` False), two calls per step.
    guidance_every: k >= 1; with guidance, the image-withheld call runs on the 1st, (k+1)-th, ... reconstruction
    step of the call only, and the steps between use eps_c + (w - 1) · d, d the last (eps_c - eps_u): one call
    on those steps. k = 1 is plain guidance.
    graphs: how each network call runs (:class:`~pdmcli.diffusion.graphs.GraphedCall`): ``auto`` (a CUDA graph
    per network on CUDA, plain calls elsewhere), ``cuda``, ``eager`` or ``off``; the samples are the same.
    silhouette: silhouette guidance strength s in [0, 1]; > 0 moves each reconstruction step's x̂_0 by s times
    :func:`~pdmcli.geometry.silhouette.silhouette_step` (its projection onto the mask of ``cond``, and over
    all of it) and steps with the ε that x̂_0 implies; the prior's steps are left alone. Needs ``cond.mask``
    and ``cond.camera``.
    """
    if (prior is None) != (fusion is None):
        raise ValueError("sample: fusion needs both a prior model and a fusion plan (or neither)")
    device = _model_device(model)
    B = _batch_size(cond, generator, batch_size, x_T)
    if x_T is None:
        x = randn((B, num_points, 3), generator, device=device)
        if center_noise:
            x = x - x.mean(dim=1, keepdim=True)
    else:
        if x_T.shape != (B, num_points, 3):
            raise ValueError(f"sample: x_T must be ({B}, {num_points}, 3), got {tuple(x_T.shape)}")
        x = x_T.to(device=device, dtype=torch.float32)

    cond = prepare_condition(model, cond)
    if prior is not None:
        prior_cond = prepare_condition(prior, prior_cond)
    timesteps = scheduler.timesteps
    n = len(timesteps)
    windows = fusion.windows(timesteps, scheduler.num_train_steps) if fusion is not None else []
    starts = {w.start: w.length for w in windows}

    guided = guidance != 1.0
    if guided and (cond is None or getattr(cond, "images", None) is None):
        raise ValueError("sample: image guidance needs an image-conditioned model and its Condition")
    uncond = cond._replace(keep_image=torch.zeros(B, dtype=torch.bool, device=device)) if guided else None
    if not 0.0 <= silhouette <= 1.0:
        raise ValueError(f"sample: silhouette must be in [0, 1], got {silhouette}")
    if silhouette > 0 and (cond is None or getattr(cond, "mask", None) is None or cond.camera is None):
        raise ValueError("sample: silhouette guidance needs a Condition with the mask and the camera")
    if isinstance(guidance_every, bool) or not isinstance(guidance_every, int) or guidance_every < 1:
        raise ValueError(f"sample: guidance_every must be an integer >= 1, got {guidance_every!r}")
    runners = {id(m): GraphedCall(m, device, mode=graphs) for m in (model, prior) if m is not None}
    # Network calls made (the NFE), the reconstruction steps taken and the last guidance difference.
    state: dict[str, Any] = {"calls": 0, "steps": 0, "delta": None}

    def eps_of(net: torch.nn.Module, xt: torch.Tensor, t: int, c: Any) -> torch.Tensor:
        tt = torch.full((B,), t, dtype=torch.long, device=device)
        run = runners[id(net)]
        eps = scheduler.epsilon(run(xt, tt, c).float(), t, xt)
        state["calls"] += 1
        if guided and net is model:
            if state["steps"] % guidance_every == 0:
                eps_u = scheduler.epsilon(run(xt, tt, uncond).float(), t, xt)
                state["calls"] += 1
                if guidance_every > 1:
                    state["delta"] = eps - eps_u
                eps = eps_u + guidance * (eps - eps_u)
            else:
                # The difference moves slowly along the trajectory: the last one stands in for this step's.
                eps = eps + (guidance - 1) * state["delta"]
            state["steps"] += 1
        if silhouette > 0 and net is model:
            x0 = scheduler.predict_x0(eps, t, xt)
            x0 = x0 + silhouette * silhouette_step(x0, cond.camera, cond.mask).step
            eps = scheduler.epsilon_from_x0(x0, t, xt)
        return eps

    modes = [(m, m.training) for m in (model, prior) if m is not None]
    for m, _ in modes:
        m.eval()
    # The weights stay fixed for the whole loop: layers derive what they need from them once.
    with frozen_weights():
        try:
            i = 0
            # One scheduler per trajectory (a multistep solver keeps its previous x̂_0): the call's own, the
            # prior's own in each window, and a new one after each fusion, whose cloud has no history.
            chain = scheduler.chain()
            while i < n:
                if i in starts:
                    # Both branches start from the same x_t, so their points correspond by index at the fusion.
                    x_r, x_g = x, x.clone()
                    chain_g = scheduler.chain()
                    for j in range(i, i + starts[i]):
                        t = int(timesteps[j])
                        x_r = chain.step(eps_of(model, x_r, t, cond), t, x_r, generator)
                        x_g = chain_g.step(eps_of(prior, x_g, t, prior_cond), t, x_g, generator)
                        if progress is not None:
                            progress(j + 1, n)
                    x = fusion.fuse(x_g, x_r, generator)
                    chain = scheduler.chain()
                    i += starts[i]
                else:
                    t = int(timesteps[i])
                    x = chain.step(eps_of(model, x, t, cond), t, x, generator)
                    i += 1
                    if progress is not None:
                        progress(i, n)
        finally:
            for m, was_training in modes:
                m.train(was_training)
    return SampleResult(x, state["calls"])


def _batch_size(cond: Any, generator: GeneratorLike, batch_size: int | None, x_T: torch.Tensor | None) -> int:
    if batch_size is not None:
        return int(batch_size)
    if x_T is not None:
        return int(x_T.shape[0])
    for name in ("images", "category"):
        v = getattr(cond, name, None) if cond is not None else None
        if v is not None:
            return int(v.shape[0])
    if generator is not None and not isinstance(generator, torch.Generator):
        return len(generator)
    raise ValueError("sample: cannot infer the batch size; pass batch_size, x_T or a list of generators")


def scheduler_for(diffusion: Any, sample_cfg: Any):
    """The sampler ``sample_cfg`` asks for (``sampler``, ``steps``, ``eta``, ``timestep_spacing``) over the
    forward process ``diffusion`` (a :class:`~pdmcli.diffusion.config.DiffusionConfig`), grid already set."""
    from .schedulers import make_scheduler

    return make_scheduler(diffusion, sample_cfg.sampler, eta=sample_cfg.eta,
                          timestep_spacing=sample_cfg.timestep_spacing,
                          steps=sample_cfg.resolved_steps(diffusion.num_train_steps))
