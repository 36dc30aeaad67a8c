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
    normalization: {"mean": [3], "scale"} of the training clouds' normalised units (None if unknown)."""

    model: torch.nn.Module
    arch: Any
    diffusion: Any
    kind: str
    categories: list[str]
    step: int
    path: Path
    normalization: dict | None = None


def load_trained(source: str | Path, device: torch.device | str = "cpu",
                 warn: Callable[[str], None] | None = None) -> TrainedModel:
    """From a checkpoint file, or a training output folder (``RUN/10pct/recon``, ``RUN/prior``: its newest
    loadable checkpoint). CheckpointError (one line) when there is none or it is not a pdm model checkpoint."""
    from ..configtools import from_dict
    from ..diffusion.config import DiffusionConfig
    import dataclasses

    from ..models.config import ModelConfig, complete_arch
    from ..models.encoders import RANDOM_WEIGHTS
    from ..models.pdm import build_model

    src = Path(source)
    if src.is_dir():
        found = load_latest(src / "checkpoints" if (src / "checkpoints").is_dir() else src, warn=warn,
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
                        int(state["step"]), Path(path), state.get("normalization"))
