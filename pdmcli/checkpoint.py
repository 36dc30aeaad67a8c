"""Checkpoints that carry everything needed to resume, and load without executing code.

A checkpoint is one file ``<dir>/step-XXXXXXXX.pt`` written atomically with ``torch.save`` of plain containers
(dicts, lists, tensors, numbers, strings) and read with ``torch.load(weights_only=True)``, which refuses any
pickled object that isn't one of those, so a malicious file cannot run code. It holds:

    step, model, optimizer, scheduler, ema (optional), rng (python/numpy/torch/cuda), config, config_hash,
    arch (the architecture config; a mismatch on load lists the differing keys), extra (stage-specific state,
    e.g. the data sampler's position)

Only the newest ``keep_last`` files are kept. :func:`load_latest` falls back to the previous checkpoint when the
newest one is corrupt or truncated, and says so. Final weights can be exported as safetensors.
"""

from __future__ import annotations

import dataclasses
import random
import re
import warnings
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from .atomic import atomic_open
from .configtools import from_dict
from .errors import CheckpointError, ConfigError, Worded, option
from .models.config import ModelConfig

_NAME = re.compile(r"^step-(\d{8,})\.pt$")


def checkpoint_path(directory: str | Path, step: int) -> Path:
    return Path(directory) / f"step-{int(step):08d}.pt"


def list_checkpoints(directory: str | Path) -> list[Path]:
    """Checkpoint files in ``directory``, oldest first."""
    d = Path(directory)
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


# ------------------------------------------------------------------------------------------------ RNG states
def capture_rng() -> dict[str, Any]:
    """The state of every global RNG, as weights_only-safe containers."""
    version, state, gauss = random.getstate()
    np_state = np.random.get_state()
    out: dict[str, Any] = {
        "python": {"version": version, "state": torch.tensor(state, dtype=torch.int64), "gauss": gauss},
        "numpy": {"kind": np_state[0], "keys": torch.from_numpy(np_state[1].astype(np.int64)),
                  "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def restore_rng(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng`. The generator states are host tensors (torch's setters take CPU byte
    tensors only): states that were mapped to a device on loading are copied back first."""
    py = state["python"]
    random.setstate((py["version"], tuple(int(v) for v in _host(py["state"]).tolist()), py["gauss"]))
    n = state["numpy"]
    np.random.set_state((n["kind"], _host(n["keys"]).numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached"]))
    torch.set_rng_state(_host(state["torch"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([_host(t) for t in state["cuda"]])


def _host(t: torch.Tensor) -> torch.Tensor:
    return t if t.device.type == "cpu" else t.cpu()


def _to_device(obj: Any, device: str | torch.device) -> Any:
    """Every tensor in plain containers moved to ``device``."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: _to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_device(v, device) for v in obj)
    return obj


# ------------------------------------------------------------------------------------------------ save / load
def save_checkpoint(directory: str | Path, step: int, state: Mapping[str, Any], *, keep_last: int = 3) -> Path:
    """Write ``state`` (plus ``step``) atomically as ``step-XXXXXXXX.pt`` and prune to ``keep_last`` files."""
    path = checkpoint_path(directory, step)
    payload = dict(state)
    payload["step"] = int(step)
    payload["format"] = "pdm-checkpoint-1"
    with atomic_open(path, "wb") as fh:
        torch.save(payload, fh)
    if keep_last > 0:
        for old in list_checkpoints(directory)[:-keep_last]:
            old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load one checkpoint safely (``weights_only=True``). CheckpointError on a missing, corrupt or unsafe file.
    Every tensor goes to ``map_location`` except the RNG states (``rng``), which stay on the CPU."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"checkpoint {p} not found; pass an existing file or train first (pdm train)")
    bad = _failed_crc_record(p)
    if bad is not None:
        raise CheckpointError(f"checkpoint {p} is corrupt (record {bad} fails its CRC check); delete it to fall "
                              "back to an older one")
    try:
        with warnings.catch_warnings():
            # A hand-made pickle (protocol > 2) makes torch warn before it refuses it; the refusal is the message.
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            # Read on the host, then everything but the RNG states to map_location: the states must stay host
            # tensors (restore_rng), whatever device the weights go to.
            data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # unpickling errors, zip errors, truncation
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        if "weights_only" in str(err) or "Unsupported global" in str(err) or "GLOBAL" in str(err):
            raise CheckpointError(f"checkpoint {p} contains pickled code or objects, which pdm refuses to load "
                                  "(only plain tensors and containers are allowed); use a checkpoint written by "
                                  "pdm") from None
        raise CheckpointError(f"checkpoint {p} is corrupt or truncated ({type(err).__name__}: {msg[:120]}); "
                              "delete it to fall back to an older one") from None
    if not isinstance(data, dict) or data.get("format") != "pdm-checkpoint-1":
        raise CheckpointError(f"checkpoint {p} is not a pdm checkpoint; pass a file written by pdm train")
    if torch.device(map_location).type != "cpu":
        data = {k: (v if k == "rng" else _to_device(v, map_location)) for k, v in data.items()}
    return data


def _failed_crc_record(path: Path) -> str | None:
    """The first record of a zip checkpoint whose CRC-32 does not match, else None. torch.load does not check
    the CRCs, so a checkpoint damaged inside its tensor data would load with wrong weights. A file that is not
    a readable zip is left to torch.load to judge (and refuse)."""

    try:
        with zipfile.ZipFile(path) as zf:
            return zf.testzip()
    except Exception:  # not a zip, a damaged directory, truncation: torch.load reports it below
        return None


def load_latest(directory: str | Path, *, warn: Callable[[str], None] | None = None,
                map_location: str | torch.device = "cpu") -> tuple[dict[str, Any], Path] | None:
    """The newest loadable checkpoint in ``directory`` (None when there is none). A corrupt newest file is
    skipped with a warning naming it and the one used instead."""
    files = list_checkpoints(directory)
    for i, path in enumerate(reversed(files)):
        try:
            return load_checkpoint(path, map_location), path
        except CheckpointError as err:
            older = files[-i - 2] if len(files) > i + 1 else None
            if warn:
                warn(Worded(f"{err.message}; "
                            + (f"falling back to {older.name}" if older else "no older checkpoint left")))
    return None


def saved_arch(saved: Mapping[str, Any]) -> ModelConfig:
    """The :class:`ModelConfig` of a checkpoint's saved ``model:`` mapping. The mapping must name every field:
    one that lacks a field was written by an older pdm, and today's default for that switch need not be the
    network it trained. ConfigError (one line) naming the missing or unknown keys."""

    missing = sorted(f.name for f in dataclasses.fields(ModelConfig) if f.name not in saved)
    if missing:
        names = ", ".join(f"model.{k}" for k in missing[:5]) + (f" (+{len(missing) - 5} more)" if missing[5:] else "")
        raise ConfigError(f"its architecture lacks {names}: it was written by an older pdm")
    return from_dict(ModelConfig, dict(saved), "model")


def check_architecture(saved: Mapping[str, Any], requested: Mapping[str, Any], source: str = "checkpoint") -> None:
    """Raise a CheckpointError listing the keys where two architecture configs differ."""
    keys = sorted(set(saved) | set(requested))
    diffs = [f"{k}: {saved.get(k)!r} in {source} vs {requested.get(k)!r} requested" for k in keys
             if saved.get(k) != requested.get(k)]
    if diffs:
        more = f" (+{len(diffs) - 4} more)" if len(diffs) > 4 else ""
        raise CheckpointError(f"{source} was trained with another architecture: {'; '.join(diffs[:4])}{more}; "
                              f"use the matching {option('config')} or another checkpoint")


def export_safetensors(state_dict: Mapping[str, torch.Tensor], path: str | Path,
                       metadata: Mapping[str, str] | None = None) -> None:
    """Write model weights as safetensors (atomically)."""
    from safetensors.torch import save

    tensors = {k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
    data = save(tensors, metadata=dict(metadata or {}))
    with atomic_open(path, "wb") as fh:
        fh.write(data)
