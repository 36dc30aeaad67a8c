"""Loading a trained model back from ``pdm train``'s output (for sampling and single-image reconstruction), checked
for what sampling needs: the one loader of :class:`~pdmcli.inference.pipeline.SamplingPipeline`'s models."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, NamedTuple

import torch

from ..data.photo_normalization import check_normalization
from ..checkpoint import list_checkpoints, load_checkpoint, load_latest, saved_arch
from ..errors import CheckpointError, ConfigError, UserError, option, shown
from ..configtools import from_dict
from ..diffusion.config import DiffusionConfig
from ..models.encoders import RANDOM_WEIGHTS
from ..models.pdm import build_model, count_parameters
from ..eval.efficiency import ParameterCounts
from ..rundir import ModelDir


class TrainedModel(NamedTuple):
    """model: the network in eval mode (EMA weights when the run kept an EMA). arch: its ModelConfig.
    diffusion: the DiffusionConfig it was trained with. kind: "recon" or "prior". categories: the training
    data's category names (index = category id). step: training steps done. path: the checkpoint file.
    normalization: {"mean": [3], "scale"} of the training clouds' normalised units (None if unknown).
    split: the training fraction it was trained on (None for a checkpoint that does not say).
    image_drop: the rate at which training withheld the image (``train.image_drop``; 0 for older checkpoints).
    dataset: the ``data.dataset`` it was trained on (``r2n2``, ``pix3d``, ``meshes``; None if unrecorded)."""

    model: torch.nn.Module
    arch: Any
    diffusion: Any
    kind: str
    categories: list[str]
    step: int
    path: Path
    normalization: dict | None = None
    split: str | None = None
    image_drop: float = 0.0     # train.image_drop it was trained with (> 0: it knows a withheld image)
    dataset: str | None = None

    @property
    def background(self) -> str:
        """What the model saw outside the object in training (:data:`pdmcli.inference.framing.FILLS`):
        ``photo`` for Pix3D photos, ``black`` for renders (R2N2, mesh folders: the transparent background
        dropped) and when unrecorded."""
        return "photo" if self.dataset == "pix3d" else "black"


def _checked_state(state: dict, path: Path) -> None:
    """CheckpointError (one line naming the file and the field) unless ``state`` has what loading reads: a
    model, its architecture, a step, and well-formed optional fields (EMA, categories, normalisation)."""

    fix = "use a checkpoint written by pdm train (or retrain)"

    def bad(what: str) -> CheckpointError:
        return CheckpointError(f"checkpoint {path} {what}; {fix}")

    if "arch" not in state or "model" not in state:
        raise CheckpointError(f"checkpoint {path} holds no model architecture; use one written by pdm train")
    if not isinstance(state["arch"], dict) or not isinstance(state["model"], dict):
        raise bad("has a malformed 'arch' or 'model' field (not a mapping)")
    step = state.get("step")
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise bad("lacks its training 'step' (a whole number)")
    ema = state.get("ema")
    if ema and not (isinstance(ema, dict) and isinstance(ema.get("shadow"), dict)):
        raise bad("has an 'ema' field without its 'shadow' weights")
    cats = state.get("categories", [])
    if not isinstance(cats, (list, tuple)) or not all(isinstance(c, str) for c in cats):
        raise bad("has a 'categories' field that is not a list of names")
    norm = state.get("normalization")
    if norm is not None and not check_normalization(norm):
        raise bad("has a 'normalization' field without a finite mean (3 numbers) and a positive scale (for "
                  "itself and each of its categories)")
    for key in ("diffusion", "config"):
        if state.get(key) is not None and not isinstance(state[key], dict):
            raise bad(f"has a malformed '{key}' field (not a mapping)")


def _newest(src: Path, warn: Callable[[str], None] | None) -> tuple[dict, Path] | None:
    """The newest loadable checkpoint of the training folder ``src`` (its files listed once), None when it holds
    none. When none loads, the newest file's own reason is the error (a refused pickle is reported as such, not
    as a missing checkpoint); a fallback to an older file is passed to ``warn``."""

    problems: list[str] = []
    found = load_latest(_checkpoint_dir(src), warn=problems.append, map_location="cpu")
    if found is None and problems:      # every file failed (each one said so); none at all says nothing
        first = problems[0].rsplit("; no older checkpoint left", 1)[0].rsplit("; falling back to ", 1)[0]
        others = f" (and {len(problems) - 1} older checkpoint{'s' if len(problems) > 2 else ''} failed too)" \
            if len(problems) > 1 else ""
        raise CheckpointError(first + others)
    for line in problems:
        if warn is not None:
            warn(line)
    return found


def load_trained(source: str | Path, device: torch.device | str = "cpu",
                 warn: Callable[[str], None] | None = None) -> TrainedModel:
    """From a checkpoint file, or a training output folder (``RUN/10pct/recon``, ``RUN/10pct/prior``: its newest
    loadable checkpoint). CheckpointError (one line) when there is none or it is not a pdm model checkpoint."""

    src = Path(source)
    if not src.is_dir():
        return _trained(load_checkpoint(src, map_location="cpu"), src, device)
    found = _newest(src, warn)
    if found is None:
        raise CheckpointError(f"no checkpoint in {src}; train it first (pdm train) or pass {option('checkpoint')} "
                              "FILE")
    return _trained(*found, device)


def _trained(state: dict, path: Path, device: torch.device | str) -> TrainedModel:
    """The :class:`TrainedModel` of a loaded checkpoint ``state`` (read from ``path``), checked, on ``device``."""
    _checked_state(state, Path(path))
    try:
        arch = saved_arch(state["arch"])
        diffusion = from_dict(DiffusionConfig, dict(state.get("diffusion") or {}), "diffusion")
    except ConfigError as err:
        raise CheckpointError(f"checkpoint {path} holds settings this version of pdm cannot build ({err}); "
                              "use a checkpoint written by this version's pdm train") from None
    weights = state["ema"]["shadow"] if state.get("ema") else state["model"]
    model = built_model(arch, weights, device, f"checkpoint {path}")
    config = state.get("config") or {}
    train_cfg, data = config.get("train"), config.get("data")
    image_drop = float(train_cfg.get("image_drop") or 0.0) if isinstance(train_cfg, dict) else 0.0
    dataset = data.get("dataset") if isinstance(data, dict) and isinstance(data.get("dataset"), str) else None
    return TrainedModel(model, arch, diffusion, str(state.get("kind", "recon")), list(state.get("categories", [])),
                        int(state["step"]), Path(path), state.get("normalization"), state.get("split"),
                        image_drop, dataset)


def built_model(arch: Any, weights: dict, device: torch.device | str, label: str) -> torch.nn.Module:
    """The network of ``arch`` holding ``weights`` (a state dict), in eval mode on ``device``. A frozen ViT's
    weights are among them: its skeleton is built instead of reading the original encoder file again, so a
    trained model needs nothing but its weights. CheckpointError (one line, ``label`` naming the source) when
    they do not fit the architecture."""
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
        raise CheckpointError(f"{label} does not fit its own architecture "
                              f"({str(err).splitlines()[0][:120]}); retrain or use another checkpoint") from None
    return model.to(device).eval()


def trained_parameter_counts(source: str | Path, warn: Callable[[str], None]) -> Any:
    """The :class:`~pdmcli.eval.efficiency.ParameterCounts` (all, and without the image encoder) of the model in
    ``source`` (:func:`load_trained`), or None after passing the reason to ``warn`` when it cannot be loaded."""

    try:
        model = load_trained(source, "cpu").model
    except UserError as err:
        warn(f"parameter count unavailable: {err}")
        return None
    total = count_parameters(model)
    return ParameterCounts(total, total - count_parameters(model, include_encoder=False))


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

    src = Path(recon_source)
    if missing_fix is None or src.is_file():
        recon = load_trained(src, device, warn=warn)
    elif (found := _newest(src, warn)) is None:
        raise CheckpointError(f"no trained model in {src}; {missing_fix}")
    else:
        recon = _trained(*found, device)
    if recon.arch.conditioning != "image":
        raise CheckpointError(f"{recon.path} is the unconditional prior (pdm train --prior), not a reconstruction "
                              "model; pass a checkpoint of pdm train without --prior")
    prior = None
    if prior_source is not None and (found := _newest(Path(prior_source), warn)) is not None:
        prior = _trained(*found, device)
        check_prior(recon, prior)
    return SamplingModels(recon, prior)


def split_prior(run: Any, split: str) -> Path:
    """The prior folder sampling fuses for ``split`` of ``run`` (a :class:`~pdmcli.rundir.RunDir`): the split's
    own ``RUN/<split>/prior`` (a folder without a checkpoint there means "no prior trained", as in
    :func:`load_for_sampling`). A run trained before per-split priors, whose only prior is the shared
    ``RUN/prior``, is refused with one line naming the command that trains the split's own: that prior saw
    every split's shapes, so fusing it into a 10pct model would not test what the split allows."""

    own = run.prior(split).path
    # The shared folder first: it exists only in an older run, so the split's own is listed once, when loaded.
    if list_checkpoints(_checkpoint_dir(run.shared_prior.path)) and not list_checkpoints(_checkpoint_dir(own)):
        raise CheckpointError(f"{run.shared_prior.path} is one prior shared by every split (an older pdm); the "
                              f"split's own prior is used now: run `pdm train --run {run.path} --prior --split "
                              f"{split}` (or sample without fusion, {option('no_dws')})")
    return own


def check_prior(recon: TrainedModel, prior: TrainedModel) -> None:
    """CheckpointError (one line, naming the prior's file and the fix) unless ``prior`` can be fused with
    ``recon`` by DWS: an unconditional model with the same point count N (the two trajectories are (B, N, 3)
    tensors averaged point by point), the same prediction target (eps / x0 / v outputs are not comparable),
    and, when both embed categories, the same category list (a category id means the same object class)."""
    fix = (f"retrain the prior (pdm train --prior --split {recon.split or 'SPLIT'}) on the same data and model "
           f"settings, or pass {option('no_dws')}")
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


def category_ids(names: list[str], model: TrainedModel, data: str | Path) -> list[int]:
    """The id ``model`` embeds for each of the data's category ``names`` (index = the data's id): categories
    meet by name, never by position (a run whose data lists chair alone, sampled with a model trained on
    airplane, car, chair, must hand the prior chair's id, not airplane's). CheckpointError (one line) for a name
    the model was not trained on. ``data``: the data folder, for the message."""
    known = list(model.categories)
    missing = [n for n in names if n not in known]
    if missing:
        raise CheckpointError(f"{data} holds {', '.join(shown(n) for n in missing)}, which {model.path} was not "
                              f"trained on (it knows {', '.join(known) or 'no category names'}); preprocess only "
                              f"those categories (data.categories) or use a model trained on them")
    return [known.index(n) for n in names]


def _checkpoint_dir(src: Path) -> Path:
    """Where a training folder keeps its checkpoints (``src/checkpoints``, or ``src`` itself), as load_trained."""

    ckpts = ModelDir(src).checkpoints
    return ckpts if ckpts.is_dir() else src
