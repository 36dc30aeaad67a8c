"""Where a run's sampling takes its models from: its own ``<split>/recon`` and ``<split>/prior``, another run's
(``pdm sample --models RUN2``: a run directory or a ``pdm demo --out`` folder), or a model folder (``pdm
export``). Models trained elsewhere bring their sampler settings (``sampler_overrides``), unless the user says
otherwise, and meet the run's data categories by name (:func:`pdmcli.inference.loading.category_ids`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable

from ..errors import UserError, option
from ..rundir import RunDir, demo_run
from .loading import SamplingModels, load_for_sampling, split_prior
from .model_folder import CONFIG, FILES, is_model_folder, load_model_folder


def models_source(models: str | Path, run: str | Path) -> Path:
    """The run directory (a demo folder: its run) or model folder ``--models`` names; UserError (one line) when
    it is neither, or is ``run`` itself."""
    source = demo_run(models) or Path(models)
    if not (RunDir(source).config_path.is_file() or is_model_folder(source)):
        raise UserError(f"{option('models')} {models}: neither a run directory (config.yaml) nor a model folder "
                        f"(pdm export); pass the run that trained the models, e.g. {option('models')} runs/demo")
    if source.resolve() == Path(run).resolve():
        raise UserError(f"{option('models')} {models} is the run itself; leave it out to sample with the run's own "
                        "models")
    return source


def sampler_overrides(source: str | Path, given: list[str]) -> list[str]:
    """``sample.KEY=VALUE`` overrides of the ``sample`` section of ``source``'s config (a run's config.yaml, a
    model folder's config.json), but for the keys in ``given`` (the ``sample.KEY`` names the user set)."""
    if is_model_folder(source):
        section = json.loads((Path(source) / CONFIG).read_text(encoding="utf-8")).get("sample") or {}
    else:
        section = (RunDir(source).saved_config() or {}).get("sample") or {}
    return [f"sample.{k}={json.dumps(v)}" for k, v in section.items() if f"sample.{k}" not in given]


def source_has_prior(source: RunDir, split: str) -> bool:
    """Whether ``source`` (a run, or a model folder) holds a prior for ``split`` (sampling fuses it)."""
    from ..checkpoint import list_checkpoints

    if is_model_folder(source.path):
        return (source.path / FILES["prior"]).is_file()
    return bool(list_checkpoints(source.prior(split).checkpoints))


def source_models(source: RunDir, split: str, *, prior: bool, device: Any,
                  warn: Callable[[str], None] | None = None) -> SamplingModels:
    """The reconstruction model and (with ``prior``) the prior of ``split`` in ``source``: a run's
    (:func:`~pdmcli.inference.loading.load_for_sampling`, refusing what cannot be fused) or a model folder's."""
    if is_model_folder(source.path):
        models = load_model_folder(source.path, device).models
        return SamplingModels(models.recon, models.prior if prior else None)
    return load_for_sampling(source.recon(split).path, split_prior(source, split) if prior else None,
                             device=device, warn=warn,
                             missing_fix=f"run `pdm train --run {source.path} --split {split}` first")
