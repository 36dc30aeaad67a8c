"""Input fingerprints for the eval and visualize stages.

Both stages are pure functions of files other stages write (samples, metrics). Their manifest entries carry
a fingerprint of those files as a stage parameter: when only the fingerprint changed (someone resampled), the
stage is redone instead of being skipped as "done" or refused as "run with another config"; a change of the
stage's own config is still refused by the runner unless ``--force``.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Iterable, Mapping

#: the stage parameter that holds the fingerprint.
INPUTS = "inputs"


def files_fingerprint(paths: Iterable[Path]) -> str:
    """A short hash of the paths' contents (missing files hash as absent)."""
    h = hashlib.sha256()
    for p in sorted(Path(p) for p in paths):
        h.update(str(p).encode("utf-8") + b"\0")
        try:
            h.update(p.read_bytes())
        except OSError:
            h.update(b"<missing>")
        h.update(b"\0")
    return h.hexdigest()[:16]


def only_inputs_changed(run: str | os.PathLike, key: str, params: Mapping[str, Any],
                        config_files: Iterable[str] = (), overrides: Iterable[str] = (),
                        sections: Iterable[str] = ()) -> bool:
    """True when the manifest entry ``key`` exists, saw the same config ``sections`` (as resolved now from
    the run's config, ``config_files`` and ``overrides``) and the same parameters except :data:`INPUTS`."""
    from ..config import resolve_config
    from ..configtools import to_dict
    from ..rundir import RunDir

    rd = RunDir(run)
    if not rd.manifest_path.is_file():
        return False
    entry = rd.stage_entry(key)
    if not entry:
        return False
    saved = rd.saved_config() if rd.config_path.is_file() else None
    cfg = resolve_config(list(config_files), list(overrides), base=saved)
    if entry.get("config", {}) != {s: to_dict(getattr(cfg, s)) for s in sections}:
        return False
    old = dict(entry.get("params", {}))
    new = dict(params)
    if old.get(INPUTS) == new.get(INPUTS):
        return False
    old.pop(INPUTS, None)
    new.pop(INPUTS, None)
    return old == new
