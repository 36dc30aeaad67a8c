"""The weights ``pdm demo`` ships: trained once by ``bench/release/make_demo_weights.py`` (the project's own ``pdm``
commands on exactly the demo's synthetic data) and stored as package data under ``pdmcli/assets/demo/``:

    card.json        what they are: the data plan they were trained on, the command, config hash, code
                     version, and the scores ``pdm demo`` reproduces with them (the test suite checks them)
    MODEL_CARD.md    the same for people, with the learning curve
    <split>/         one model folder per split (``10pct``, ``100pct``; :mod:`pdmcli.inference.model_folder`):
                     ``model.safetensors`` (the reconstruction model), ``prior.safetensors`` (the split's prior,
                     trained on its shapes) and ``config.json`` (architecture, schedule, categories, the demo
                     data's photo normalisation, the demo's sampler, where each model came from)

``Reconstructor.from_pretrained("demo", split=...)`` loads a folder as it is (:func:`pretrained`); :func:`install`
writes its models as ``pdm train`` checkpoints where training would have left them
(``RUN/<split>/recon/checkpoints/``, ``RUN/<split>/prior/checkpoints/``), so ``pdm sample`` and ``pdm reconstruct``
use them unchanged.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from importlib import resources
from pathlib import Path
from typing import Any, Iterator

from ..atomic import atomic_open
from ..errors import DataError
from ..rundir import RunDir
from ..runstate import Obj, check_state
from ..models.config import ModelConfig

CARD = "card.json"
MODELS = ("10pct", "100pct", "prior-10pct", "prior-100pct")
PRIOR = "prior-"   # a prior's name: PRIOR + its split


def model_split(name: str) -> tuple[str, bool]:
    """``(split, is_prior)`` of a shipped model's name: ``"10pct"`` -> ``("10pct", False)``, ``"prior-10pct"``
    -> ``("10pct", True)``."""
    return (name[len(PRIOR):], True) if name.startswith(PRIOR) else (name, False)


def model_name(split: str, prior: bool) -> str:
    """The inverse of :func:`model_split`."""
    return f"{PRIOR}{split}" if prior else split


def _asset(name: str):
    return resources.files("pdmcli.assets").joinpath("demo", name)


#: The shipped model folders, one per split.
SPLITS = ("10pct", "100pct")


@contextlib.contextmanager
def _folder(split: str) -> Iterator[Path]:
    """The shipped model folder of ``split`` as a path (the package's own files)."""
    from .model_folder import CONFIG

    with resources.as_file(_asset(f"{split}/{CONFIG}")) as config:
        yield Path(config).parent


def card() -> dict[str, Any] | None:
    """The shipped card.json, or None when this installation carries no demo weights."""
    f = _asset(CARD)
    if not f.is_file():
        return None
    try:   # package data torn by a broken install: one line, not a traceback
        data = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise DataError(f"the shipped demo weights' {f} is unreadable ({type(err).__name__}); reinstall pdm "
                        "(`pip install --force-reinstall pdm`), or train the demo's models (`pdm demo --train`)"
                        ) from None
    return check_state(data, Obj(optional={"data": dict}), f, "reinstall pdm (`pip install --force-reinstall pdm`)")


def available(plan: dict[str, Any]) -> bool:
    """True when weights are shipped and were trained on exactly the data ``plan`` describes (categories,
    objects per category, views, seed, test objects per category): other data would put training objects among
    the test objects."""
    from .model_folder import CONFIG, FILES

    c = card()
    if c is None or not all(_asset(f"{split}/{f}").is_file() for split in SPLITS
                            for f in (CONFIG, *FILES.values())):
        return False
    trained = c.get("data", {})
    return all(trained.get(k) == plan.get(k) for k in ("categories", "per_category", "views", "seed",
                                                       "test_per_category"))


def pretrained(split: str, device: Any = "cpu") -> Any:
    """The shipped model folder of ``split`` (``10pct`` or ``100pct``) loaded
    (:class:`~pdmcli.inference.model_folder.ModelFolder`: the models, the demo's sampler, the photo normalisation);
    CheckpointError (one line) for another split or an installation without them."""
    from ..errors import CheckpointError, shown
    from .model_folder import CONFIG, load_model_folder

    if split not in SPLITS:
        raise CheckpointError(f"the demo weights hold the splits {', '.join(SPLITS)}, not {shown(split)}; e.g. "
                              "split='10pct'")
    if not _asset(f"{split}/{CONFIG}").is_file():
        raise CheckpointError("this installation ships no demo weights (pdmcli/assets/demo/); train a model "
                              "(pdm demo --train) and load its run")
    with _folder(split) as folder:
        return load_model_folder(folder, device)


def destination(run_dir: Path, name: str, step: int) -> Path:
    """Where ``pdm train`` keeps model ``name``'s checkpoint of ``step`` in ``run_dir``."""
    from ..checkpoint import checkpoint_path

    split, prior = model_split(name)
    return checkpoint_path(RunDir(run_dir).model(split, prior=prior).checkpoints, step)


def install(run_dir: Path, names: tuple[str, ...] = MODELS) -> dict[str, Path]:
    """The shipped models ``names`` (default all of :data:`MODELS`) written into ``run_dir`` as ``pdm train``
    checkpoints (weights-only: model, architecture, diffusion, categories, normalisation, what loading reads
    of the training config; atomically, and an identical file already there is kept). Returns {model name:
    installed path}."""
    import io

    import torch
    from safetensors.torch import load_file

    from .model_folder import CONFIG, FILES

    unknown = set(names) - set(MODELS)
    if unknown:
        raise ValueError(f"install: no shipped model {sorted(unknown)}; choose from {', '.join(MODELS)}")
    out = {}
    for name in names:
        split, is_prior = model_split(name)
        kind = "prior" if is_prior else "recon"
        with _folder(split) as folder:
            config = json.loads((folder / CONFIG).read_text(encoding="utf-8"))
            desc = config["models"][kind]
            weights = load_file(str(folder / FILES[kind]))
        payload = {"format": "pdm-checkpoint-1", "step": int(desc["step"]), "kind": desc["kind"],
                   "split": desc["split"], "diffusion": desc["diffusion"], "categories": desc["categories"],
                   "normalization": config.get("normalization"), "arch": desc["arch"], "model": weights,
                   "ema": None, "origin": desc.get("origin") or {},
                   "config": {"train": {"image_drop": desc["image_drop"]}, "data": {"dataset": desc["dataset"]}}}
        buf = io.BytesIO()
        torch.save(payload, buf)
        data = buf.getvalue()
        dest = destination(Path(run_dir), name, int(desc["step"]))
        if not (dest.is_file() and dest.read_bytes() == data):
            dest.parent.mkdir(parents=True, exist_ok=True)
            with atomic_open(dest, "wb") as fh:
                fh.write(data)
        out[name] = dest
    return out


def export_folder(checkpoint: Path, name: str, origin: dict[str, Any], *, assets: Path, sample: dict[str, Any],
                  normalization: dict[str, Any] | None) -> Path:
    """Model ``name`` of a ``pdm train`` checkpoint (its EMA weights when it kept one) into its split's model
    folder under ``assets`` (``bench/release/make_demo_weights.py``): its weights file replaced, the folder's other
    model kept, config.json rewritten with ``origin``, the demo's ``sample`` settings and the photo
    ``normalization``. Returns the folder."""
    from .loading import load_trained
    from .model_folder import CONFIG, write_config, write_weights

    split, is_prior = model_split(name)
    folder = Path(assets) / split
    folder.mkdir(parents=True, exist_ok=True)
    models = {}
    if (folder / CONFIG).is_file():
        models = dict(json.loads((folder / CONFIG).read_text(encoding="utf-8")).get("models") or {})
    m = load_trained(checkpoint)
    models["prior" if is_prior else "recon"] = write_weights(folder, "prior" if is_prior else "recon", m, origin)
    write_config(folder, {k: models[k] for k in ("recon", "prior") if k in models},
                 background=m.background, sample=sample, normalization=normalization)
    return folder


#: Model switches tried and removed since the shipped weights' training began: {switch: its settings}. A
#: checkpoint that has the switch off builds the same network without these keys.
RETIRED_SWITCHES: dict[str, tuple[str, ...]] = {"point_knn": ("point_knn_channels",), "hfinet_offsets": ()}


def current_arch(arch: dict[str, Any], retired: dict[str, tuple[str, ...]] = RETIRED_SWITCHES) -> dict[str, Any]:
    """``arch`` without the keys of ``retired`` switches that are off (0 / False) in it. A retired switch that
    is on, or any other key this code does not know, would change the network: ValueError."""

    known = {f.name for f in dataclasses.fields(ModelConfig)}
    drop = {k for switch, settings in retired.items() if not arch.get(switch) for k in (switch, *settings)}
    unknown = {k: v for k, v in arch.items() if k not in known and k not in drop}
    if unknown:
        raise ValueError(f"the checkpoint uses model switches this code does not have: {unknown}")
    return {k: v for k, v in arch.items() if k in known}


def export(checkpoint: Path, dest: Path, origin: dict[str, Any]) -> Path:
    """Write the weights-only copy of a ``pdm train`` checkpoint (``bench/release/make_demo_weights.py``): the
    model (its EMA weights when it kept one), architecture, diffusion, categories and normalisation, the training
    config's ``train.image_drop`` and ``data.dataset``, plus ``origin``."""
    import torch

    from ..checkpoint import load_checkpoint

    state = load_checkpoint(checkpoint)
    keep = ("format", "step", "kind", "split", "diffusion", "categories", "normalization")
    payload = {k: state[k] for k in keep if k in state}
    payload["arch"] = current_arch(state["arch"])
    payload["model"] = state["ema"]["shadow"] if state.get("ema") else state["model"]
    payload["ema"] = None
    payload["origin"] = dict(origin)
    # What loading reads from the training config: the image-drop rate (a model that knows a withheld photo
    # can be guided) and the dataset it was trained on.
    config = state.get("config") or {}
    payload["config"] = {"train": {"image_drop": (config.get("train") or {}).get("image_drop", 0.0)},
                         "data": {"dataset": (config.get("data") or {}).get("dataset")}}
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(dest, "wb") as fh:
        torch.save(payload, fh)
    return dest
