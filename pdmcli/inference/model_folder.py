"""A model folder: trained weights as this field ships them, loadable without a run and without unpickling.

    DIR/model.safetensors     the reconstruction model's weights (EMA weights when the run kept an EMA)
    DIR/prior.safetensors     the split's prior (DWS), when the run trained one
    DIR/config.json           everything else sampling needs (below)

``config.json``: ``format`` (:data:`FORMAT`), ``pdm_version`` (a folder written by another version is refused:
its architecture switches need not mean the same network), ``models`` (per file: ``file``, its ``sha256``,
``kind``, ``arch`` (every ``model:`` switch), ``diffusion`` (the schedule), ``categories``, ``step``, ``split``,
``image_drop``, ``dataset``), ``normalization`` (per category and typical, :mod:`pdmcli.data.photo_normalization`),
``background`` (what the model saw outside the object), ``sample`` (the sampler defaults: the run's
``sample:`` section) and ``preprocess_hash`` (the config hash of the data the models were trained on).

Written by ``pdm export`` and :meth:`~pdmcli.inference.reconstructor.Reconstructor.save_pretrained`; read by
:meth:`~pdmcli.inference.reconstructor.Reconstructor.from_pretrained`, ``pdm reconstruct --checkpoint DIR``.
Every refusal is one :class:`~pdmcli.errors.CheckpointError` line naming the file and the fix: a missing or
torn config, another format or version, a weights file whose hash is not the config's (tampered or
replaced), settings this pdm cannot build, weights that do not fit their architecture.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Mapping, NamedTuple

from .. import __version__
from ..atomic import write_bytes, write_text
from ..errors import CheckpointError, ConfigError
from .loading import SamplingModels, TrainedModel, built_model, check_prior

FORMAT = "pdm-model-folder/1"
CONFIG = "config.json"
#: The weights file of each model kind.
FILES = {"recon": "model.safetensors", "prior": "prior.safetensors"}


class ModelFolder(NamedTuple):
    """A loaded folder. models: the :class:`~pdmcli.inference.loading.SamplingModels`. sample: the sampler
    defaults (a ``sample:`` mapping). normalization: the photo normalisation. path: the folder."""

    models: SamplingModels
    sample: dict
    normalization: dict | None
    path: Path


def is_model_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding a ``config.json`` and a ``model.safetensors``."""
    p = Path(path)
    return p.is_dir() and (p / CONFIG).is_file() and (p / FILES["recon"]).is_file()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _describe(m: TrainedModel, file: str, sha: str) -> dict[str, Any]:
    return {"file": file, "sha256": sha, "kind": m.kind, "arch": dataclasses.asdict(m.arch),
            "diffusion": dataclasses.asdict(m.diffusion), "categories": list(m.categories), "step": int(m.step),
            "split": m.split, "image_drop": float(m.image_drop), "dataset": m.dataset}


def write_weights(out: Path, kind: str, m: TrainedModel, origin: Mapping | None = None) -> dict[str, Any]:
    """``out/<kind's file>`` (safetensors, atomic) of ``m``'s weights; returns its ``models`` entry (with
    ``origin``, where the model came from, when given)."""
    from safetensors.torch import save

    path = out / FILES[kind]
    state = {k: v.detach().cpu().contiguous() for k, v in m.model.state_dict().items()}
    write_bytes(path, save(state, metadata={"format": FORMAT, "kind": kind}))
    return {**_describe(m, FILES[kind], _sha256(path)), **({"origin": dict(origin)} if origin else {})}


def write_config(out: Path, models: Mapping[str, Any], *, background: str, sample: Mapping,
                 normalization: Mapping | None, preprocess_hash: str | None = None) -> None:
    """``out/config.json`` (atomic) for the ``models`` entries of :func:`write_weights`."""
    config = {"format": FORMAT, "pdm_version": __version__, "models": dict(models),
              "normalization": dict(normalization) if normalization is not None else None,
              "background": background, "sample": dict(sample), "preprocess_hash": preprocess_hash}
    write_text(out / CONFIG, json.dumps(config, indent=2, allow_nan=False) + "\n")


def save_model_folder(out: str | Path, recon: TrainedModel, prior: TrainedModel | None, *, sample: Mapping,
                      normalization: Mapping | None, preprocess_hash: str | None = None) -> Path:
    """Write the folder ``out`` (created; files replaced atomically): the weights as safetensors, then
    ``config.json`` last, so a folder whose config is there is whole. Returns ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    models = {}
    for kind, m in (("recon", recon), ("prior", prior)):
        if m is None:
            (out / FILES[kind]).unlink(missing_ok=True)        # a prior of an earlier export is not this one's
            continue
        models[kind] = write_weights(out, kind, m)
    write_config(out, models, background=recon.background, sample=sample, normalization=normalization,
                 preprocess_hash=preprocess_hash)
    return out


def _read_config(folder: Path) -> dict[str, Any]:
    path = folder / CONFIG
    fix = "export the model again (pdm export --run RUN --out DIR)"
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CheckpointError(f"{path}: not found; a model folder holds config.json beside model.safetensors") \
            from None
    except (OSError, UnicodeDecodeError, ValueError):
        raise CheckpointError(f"{path}: not valid JSON; {fix}") from None
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a pdm model folder (format {str((config or {}).get('format'))[:40]!r}"
                              f" if a mapping; want {FORMAT!r}); {fix}")
    if config.get("pdm_version") != __version__:
        raise CheckpointError(f"{path}: written by pdm {str(config.get('pdm_version'))[:20]}, this is pdm "
                              f"{__version__} (its switches need not build the same network); export it with "
                              "this version")
    models = config.get("models")
    if not isinstance(models, dict) or not isinstance(models.get("recon"), dict) or not all(
            isinstance(v, dict) for v in models.values()) or not set(models) <= set(FILES):
        raise CheckpointError(f"{path}: its 'models' field must map recon (and prior) to their settings; {fix}")
    if not isinstance(config.get("sample"), dict):
        raise CheckpointError(f"{path}: its 'sample' field must be the sampler settings (a mapping); {fix}")
    return config


def _load_one(folder: Path, kind: str, desc: Mapping[str, Any], normalization: Any, device: Any) -> TrainedModel:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from ..checkpoint import saved_arch
    from ..configtools import from_dict
    from ..diffusion.config import DiffusionConfig

    path = folder / FILES[kind]
    label = f"{folder / CONFIG} ({kind})"
    if not path.is_file():
        raise CheckpointError(f"{path}: not found, though {CONFIG} lists it; export the model again")
    if desc.get("sha256") != _sha256(path):
        raise CheckpointError(f"{path}: its contents are not the ones {CONFIG} records (sha256 differs: replaced or "
                              "edited); export the model again")
    try:
        arch = saved_arch(desc["arch"])
        diffusion = from_dict(DiffusionConfig, dict(desc.get("diffusion") or {}), "diffusion")
        categories = [str(c) for c in desc.get("categories") or []]
        step, split = int(desc["step"]), desc.get("split")
        image_drop, dataset = float(desc.get("image_drop") or 0.0), desc.get("dataset")
    except ConfigError as err:
        raise CheckpointError(f"{label}: settings this version of pdm cannot build ({err}); export it again") \
            from None
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{label}: a malformed field ({type(err).__name__}: {str(err)[:80]}); export it "
                              "again") from None
    try:
        weights = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as err:
        raise CheckpointError(f"{path}: not readable as safetensors ({str(err)[:80]}); export it again") from None
    model = built_model(arch, weights, device, str(path))
    return TrainedModel(model, arch, diffusion, kind, categories, step, path, normalization, split, image_drop,
                        dataset if isinstance(dataset, str) else None)


def load_model_folder(path: str | Path, device: Any = "cpu") -> ModelFolder:
    """The models, sampler defaults and normalisation of the folder ``path`` (module docstring); nothing is
    unpickled (safetensors and JSON only). CheckpointError (one line) for every refusal."""
    from ..data.photo_normalization import check_normalization

    folder = Path(path)
    config = _read_config(folder)
    norm = config.get("normalization")
    if norm is not None and not check_normalization(norm):
        raise CheckpointError(f"{folder / CONFIG}: its 'normalization' needs a finite mean (3 numbers) and a "
                              "positive scale, for itself and each category; export the model again")
    recon = _load_one(folder, "recon", config["models"]["recon"], norm, device)
    if recon.arch.conditioning != "image":
        raise CheckpointError(f"{folder / FILES['recon']}: an unconditional prior, not a reconstruction model; "
                              "export the run's recon model")
    prior = None
    if "prior" in config["models"]:
        prior = _load_one(folder, "prior", config["models"]["prior"], norm, device)
        check_prior(recon, prior)
    return ModelFolder(SamplingModels(recon, prior), dict(config["sample"]), norm, folder)
