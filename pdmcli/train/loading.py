"""Loading a trained model back from ``pdm train``'s output (for sampling and single-image reconstruction)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, NamedTuple

import torch

from ..checkpoint import load_checkpoint, load_latest
from ..errors import CheckpointError


class TrainedModel(NamedTuple):
    """model: the network in eval mode (EMA weights when the run kept an EMA). arch: its ModelConfig.
    diffusion: the DiffusionConfig it was trained with. kind: "recon" or "prior". categories: the training
    data's category names (index = category id). step: training steps done. path: the checkpoint file.
    normalization: {"mean": [3], "scale"} of the training clouds' normalised units (None if unknown).
    split: the training fraction it was trained on (None for a checkpoint that does not say)."""

    model: torch.nn.Module
    arch: Any
    diffusion: Any
    kind: str
    categories: list[str]
    step: int
    path: Path
    normalization: dict | None = None
    split: str | None = None


def load_trained(source: str | Path, device: torch.device | str = "cpu",
                 warn: Callable[[str], None] | None = None) -> TrainedModel:
    """From a checkpoint file, or a training output folder (``RUN/10pct/recon``, ``RUN/10pct/prior``: its newest
    loadable checkpoint). CheckpointError (one line) when there is none or it is not a pdm model checkpoint."""
    from ..configtools import from_dict
    from ..diffusion.config import DiffusionConfig
    import dataclasses

    from ..models.config import ModelConfig, complete_arch
    from ..models.encoders import RANDOM_WEIGHTS
    from ..models.pdm import build_model

    src = Path(source)
    if src.is_dir():
        found = load_latest(_checkpoint_dir(src), warn=warn,
                            map_location="cpu")
        if found is None:
            raise CheckpointError(f"no checkpoint in {src}; train it first (pdm train) or pass --checkpoint FILE")
        state, path = found
    else:
        state, path = load_checkpoint(src, map_location="cpu"), src
    if "arch" not in state or "model" not in state:
        raise CheckpointError(f"checkpoint {path} holds no model architecture; use one written by pdm train")
    arch = from_dict(ModelConfig, complete_arch(state["arch"]))
    diffusion = from_dict(DiffusionConfig, dict(state.get("diffusion") or {}))
    weights = state["ema"]["shadow"] if state.get("ema") else state["model"]
    # A frozen ViT's weights are in the checkpoint: build its skeleton instead of reading the original
    # encoder file again, so a trained model needs nothing but its checkpoint.
    if arch.encoder == "vit" and arch.conditioning == "image":
        model = build_model(dataclasses.replace(arch, encoder_weights=RANDOM_WEIGHTS))
        pos = weights.get("encoder.backbone.pos_embed")
        if pos is not None:
            model.encoder.fit_pos_embed(pos.shape[1] - model.encoder.backbone.num_prefix_tokens)
    else:
        model = build_model(arch)
    try:
        model.load_state_dict(weights)
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {path} does not fit its own architecture "
                              f"({str(err).splitlines()[0][:120]}); retrain or use another checkpoint") from None
    model.to(device).eval()
    return TrainedModel(model, arch, diffusion, str(state.get("kind", "recon")), list(state.get("categories", [])),
                        int(state["step"]), Path(path), state.get("normalization"), state.get("split"))


class SamplingModels(NamedTuple):
    """What sampling needs: ``recon`` (image-conditioned) and, for Dynamic Weighted Sampling, ``prior`` (the
    unconditional model, None when DWS is off or no prior was trained)."""

    recon: TrainedModel
    prior: TrainedModel | None


def load_for_sampling(recon_source: str | Path, prior_source: str | Path | None = None, *,
                      device: torch.device | str = "cpu", warn: Callable[[str], None] | None = None,
                      missing_fix: str | None = None) -> SamplingModels:
    """The reconstruction model and the optional DWS prior, checked against each other: the one loader of
    ``pdm sample`` and ``pdm reconstruct``, so both refuse the same mistakes with the same words.

    ``recon_source``: a checkpoint file or a training folder (``RUN/<split>/recon``). ``prior_source``: the
    prior's training folder (``RUN/<split>/prior``, :func:`split_prior`), or None for no DWS; a folder without
    a checkpoint means "no prior trained" (prior None), not an error. ``missing_fix``: when given, a
    ``recon_source`` holding no checkpoint
    (absent, or a folder without one) is refused as "no trained model in SOURCE; <missing_fix>"; otherwise
    :func:`load_trained`'s own message stands (e.g. for a ``--checkpoint FILE`` the user typed).

    Every refusal is a one-line :class:`~pdmcli.errors.CheckpointError` (a UserError, exit 2) naming the file
    and the fix: a recon source without a model, a prior where a reconstruction model belongs, and a prior
    that cannot be fused with the reconstruction model (not unconditional, another point count, another
    prediction target, another category list).
    """
    from ..checkpoint import list_checkpoints

    src = Path(recon_source)
    if missing_fix is not None and not (src.is_file() or list_checkpoints(_checkpoint_dir(src))):
        raise CheckpointError(f"no trained model in {src}; {missing_fix}")
    recon = load_trained(src, device, warn=warn)
    if recon.arch.conditioning != "image":
        raise CheckpointError(f"{recon.path} is the unconditional prior (pdm train --prior), not a reconstruction "
                              "model; pass a checkpoint of pdm train without --prior")
    prior = None
    if prior_source is not None and list_checkpoints(_checkpoint_dir(Path(prior_source))):
        prior = load_trained(prior_source, device, warn=warn)
        check_prior(recon, prior)
    return SamplingModels(recon, prior)


def split_prior(run: Any, split: str) -> Path:
    """The prior folder sampling fuses for ``split`` of ``run`` (a :class:`~pdmcli.rundir.RunDir`): the split's
    own ``RUN/<split>/prior`` (a folder without a checkpoint there means "no prior trained", as in
    :func:`load_for_sampling`). A run trained before per-split priors, whose only prior is the shared
    ``RUN/prior``, is refused with one line naming the command that trains the split's own: that prior saw
    every split's shapes, so fusing it into a 10pct model would not test what the split allows."""
    from ..checkpoint import list_checkpoints

    own = run.prior(split).path
    if not list_checkpoints(_checkpoint_dir(own)) and list_checkpoints(_checkpoint_dir(run.shared_prior.path)):
        raise CheckpointError(f"{run.shared_prior.path} is one prior shared by every split (an older pdm); the "
                              f"split's own prior is used now: run `pdm train --run {run.path} --prior --split "
                              f"{split}` (or sample without fusion, --no-dws)")
    return own


def check_prior(recon: TrainedModel, prior: TrainedModel) -> None:
    """CheckpointError (one line, naming the prior's file and the fix) unless ``prior`` can be fused with
    ``recon`` by DWS: an unconditional model with the same point count N (the two trajectories are (B, N, 3)
    tensors averaged point by point), the same prediction target (eps / x0 / v outputs are not comparable),
    and, when both embed categories, the same category list (a category id means the same object class)."""
    fix = (f"retrain the prior (pdm train --prior --split {recon.split or 'SPLIT'}) on the same data and model "
           "settings, or pass --no-dws")
    if prior.arch.conditioning != "none":
        raise CheckpointError(f"{prior.path} is an image-conditioned model, not the unconditional prior; {fix}")
    if prior.arch.num_points != recon.arch.num_points:
        raise CheckpointError(f"{prior.path} samples {prior.arch.num_points} points but {recon.path} "
                              f"{recon.arch.num_points}; {fix}")
    if prior.diffusion.prediction != recon.diffusion.prediction:
        raise CheckpointError(f"{prior.path} predicts {prior.diffusion.prediction} but {recon.path} "
                              f"{recon.diffusion.prediction}; {fix}")
    if (prior.arch.num_categories > 0 and recon.arch.num_categories > 0
            and list(prior.categories) != list(recon.categories)):
        raise CheckpointError(f"{prior.path} and {recon.path} were trained on different category lists "
                              f"({', '.join(prior.categories)} vs {', '.join(recon.categories)}); {fix}")


def _checkpoint_dir(src: Path) -> Path:
    """Where a training folder keeps its checkpoints (``src/checkpoints``, or ``src`` itself), as load_trained."""
    from ..rundir import ModelDir

    ckpts = ModelDir(src).checkpoints
    return ckpts if ckpts.is_dir() else src
