"""A replication ledger: one small JSON file per finished job, kept in the repository, so an experiment that
needs more CPU-hours than one sitting (or one machine) has can be run in pieces and the pieces add up.

    LEDGER/<job name>.json   {"key": ..., "job": {...}, "metrics": {...}, ..., "code_version": ..., "finished": ...}

A job's *key* is a hash of everything that decides its numbers: the resolved preset, the data, the steps, the
job's own overrides and seed, the sampler overrides and where the prior came from. An entry whose key differs
from the job's current key is stale (the experiment or the preset changed since) and is ignored, never mixed
into a table. The code version is recorded but not part of the key: a later session's code is meant to
produce the same numbers (the tests hold it to that), and the report lists the versions an entry set spans.

A config key added to pdm changes every job's key (the frozen preset holds every key). When the new key's
default keeps the numbers as they were (the bit-identical tests say so), ``bench/experiments/replicate.py --rekey``
records the current keys in the existing entries (each keeps the keys it had under ``rekeyed``); otherwise the
entries are stale and the jobs rerun.

Each entry is written atomically by the process that ran the job, and no two jobs share a file, so several
processes (``bench/experiments/replicate.py --shard i/n``) can fill one ledger at the same time.
"""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any, Mapping


def job_key(spec: Mapping[str, Any]) -> str:
    """A short stable hash of a JSON-able mapping (sorted keys): 16 hex digits."""
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


#: ``train`` keys that never change a run's numbers on the CPU (the feature cache is exact, data-loader workers
#: and compilation change speed only): left out of the key.
RESULT_NEUTRAL_TRAIN_KEYS = ("feature_cache_mb", "num_workers", "compile")


def canonical_config(resolved: Mapping[str, Any]) -> dict[str, Any]:
    """A resolved config (the parsed frozen preset) in the form the key is computed from: without the keys that
    cannot change the numbers - the ViT / timm encoder's settings when the model uses neither, and
    :data:`RESULT_NEUTRAL_TRAIN_KEYS`."""

    out = copy.deepcopy(dict(resolved))
    model = out.get("model")
    if isinstance(model, dict) and model.get("encoder") not in ("vit", "timm"):
        for key in ("encoder_size", "encoder_patch_size", "encoder_name", "encoder_weights"):
            model.pop(key, None)
    train = out.get("train")
    if isinstance(train, dict):
        for key in RESULT_NEUTRAL_TRAIN_KEYS:
            train.pop(key, None)
    return out


def entry_path(ledger: Path, name: str) -> Path:
    return Path(ledger) / f"{name}.json"


def read_entry(ledger: Path | None, name: str, key: str) -> dict[str, Any] | None:
    """The entry of job ``name`` when it exists and was made under ``key``; else None (absent or stale).
    A file that is not valid JSON is treated as absent (a later run rewrites it)."""
    if ledger is None:
        return None
    path = entry_path(ledger, name)
    try:
        entry = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return entry if isinstance(entry, dict) and entry.get("key") == key else None


def write_entry(ledger: Path | None, name: str, entry: Mapping[str, Any]) -> None:
    """Write job ``name``'s entry atomically (no-op without a ledger). ``entry`` must hold its ``key``."""
    if ledger is None:
        return
    if "key" not in entry:
        raise ValueError("a ledger entry needs its 'key'")
    from pdmcli.atomic import write_json

    Path(ledger).mkdir(parents=True, exist_ok=True)
    write_json(entry_path(ledger, name), json_safe(dict(entry)))


def json_safe(value: Any) -> Any:
    """``value`` with every NaN / inf float replaced by None (JSON has no NaN: a score of nothing, e.g. the
    CD of a subset in which no object was scored, is stored as null)."""
    import math

    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def stale_entries(ledger: Path | None, current: Mapping[str, str]) -> list[str]:
    """Names of the ledger's entries that no current job claims under its current key ({name: key})."""
    if ledger is None or not Path(ledger).is_dir():
        return []
    out = []
    for path in sorted(Path(ledger).glob("*.json")):
        try:
            key = json.loads(path.read_text(encoding="utf-8")).get("key")
        except (OSError, ValueError, AttributeError):
            key = None
        if current.get(path.stem) != key:
            out.append(path.stem)
    return out


def rekey_entries(ledger: Path, current: Mapping[str, str], version: str) -> list[str]:
    """Give each existing entry of a current job ({name: key}) its current key, keeping the key it had under
    ``rekeyed`` ([{"from": key, "code_version": version}, ...]). Returns the names re-keyed."""
    done = []
    for name, key in current.items():
        path = entry_path(ledger, name)
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if not isinstance(entry, dict) or entry.get("key") == key:
            continue
        entry["rekeyed"] = [*entry.get("rekeyed", []), {"from": entry.get("key"), "code_version": version}]
        entry["key"] = key
        write_entry(ledger, name, entry)
        done.append(name)
    return done


def code_version(repo: Path) -> str:
    """``git describe --always --dirty`` of ``repo``, or "unknown" outside a git checkout."""
    import subprocess

    try:
        out = subprocess.run(["git", "-C", str(repo), "describe", "--always", "--dirty"], capture_output=True,
                             text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"
