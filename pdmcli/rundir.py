"""The run directory: ``config.yaml``, ``manifest.json`` and one fcntl lock.

Layout (see docs/architecture.md): ``RUN/config.yaml`` (the latest resolved config), ``RUN/manifest.json``
(one entry per stage key: status running/done/failed/interrupted, the config hash it used, the config
sections it saw, start/end time, outputs), ``RUN/.lock``. The lock is an ``fcntl.flock`` on ``RUN/.lock``:
the kernel drops it when its process dies, so a lock file left by a dead process is simply taken over.

Sample sets and their evaluation (see :mod:`pdmcli.samplesets` for the names):

* ``RUN/<split>/samples/<NAME>/``: one named sample set, ``<uid>.ply`` clouds and ``index.json``; a run written
  before sets existed has one set directly in ``RUN/<split>/samples/`` (read as the set ``default``);
* ``RUN/<split>/eval/<NAME>/``: that set's ``metrics.json``, ``per_object.csv``, ``table.md`` and score cache
  ``scores.jsonl``;
* ``RUN/<split>/eval/{metrics.json, per_object.csv, table.md}``: the split's summary: the main set's record
  (the one evaluated last by name, else the newest) with every evaluated set side by side under ``sets``;
* ``RUN/eval/summary.{md,json}``: every split side by side.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any, Iterator

from .atomic import write_json, write_text
from .errors import RunDirError


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


class RunDir:
    """A run directory. Cheap to construct; nothing is created until :meth:`ensure`."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    # paths
    @property
    def config_path(self) -> Path:
        return self.path / "config.yaml"

    @property
    def manifest_path(self) -> Path:
        return self.path / "manifest.json"

    @property
    def lock_path(self) -> Path:
        return self.path / ".lock"

    def __truediv__(self, other: str) -> Path:
        return self.path / other

    # sample sets and their evaluation
    def samples_root(self, split: str) -> Path:
        """``RUN/<split>/samples``: the folder holding the split's sample sets."""
        return self.path / split / "samples"

    def has_legacy_samples(self, split: str) -> bool:
        """Whether the split holds samples in the layout before named sets (``samples/index.json``)."""
        return (self.samples_root(split) / "index.json").is_file()

    def samples_dir(self, split: str, name: str) -> Path:
        """The folder of sample set ``name``: ``samples/<name>/``, or ``samples/`` itself for the legacy set of
        a run written before named sets."""
        from .samplesets import LEGACY_NAME

        if name == LEGACY_NAME and self.has_legacy_samples(split):
            return self.samples_root(split)
        return self.samples_root(split) / name

    def sample_index_path(self, split: str, name: str) -> Path:
        return self.samples_dir(split, name) / "index.json"

    def sample_sets(self, split: str) -> list[str]:
        """Names of the split's sample sets (those with an ``index.json``), oldest index first."""
        from .samplesets import LEGACY_NAME

        root = self.samples_root(split)
        found: list[tuple[int, str]] = []
        if self.has_legacy_samples(split):
            found.append(((root / "index.json").stat().st_mtime_ns, LEGACY_NAME))
        if root.is_dir():
            for index in root.glob("*/index.json"):
                if index.parent.name != LEGACY_NAME or not self.has_legacy_samples(split):
                    found.append((index.stat().st_mtime_ns, index.parent.name))
        return [name for _, name in sorted(found)]

    def newest_sample_set(self, split: str) -> str | None:
        """The set whose index was written last (the one ``pdm visualize`` draws by default), or None."""
        sets = self.sample_sets(split)
        return sets[-1] if sets else None

    def splits_with_samples(self) -> list[str]:
        """Names of the folders ``RUN/<split>`` that hold at least one sample set (unsorted, no duplicates)."""
        found = {p.parent.parent.name for p in self.path.glob("*/samples/index.json")}
        found |= {p.parent.parent.parent.name for p in self.path.glob("*/samples/*/index.json")}
        return sorted(found)

    def eval_dir(self, split: str, name: str | None = None) -> Path:
        """``RUN/<split>/eval`` (the split's summary), or ``RUN/<split>/eval/<name>`` (one set's files)."""
        root = self.path / split / "eval"
        return root if name is None else root / name

    def set_eval_files(self, split: str, name: str) -> Path:
        """Where set ``name``'s metrics.json / per_object.csv are read from: its own eval folder, or for the
        legacy set of an old run never evaluated since, the split's eval folder the old version wrote."""
        from .samplesets import LEGACY_NAME

        own = self.eval_dir(split, name)
        if name == LEGACY_NAME and not (own / "metrics.json").is_file() and self.has_legacy_samples(split):
            return self.eval_dir(split)
        return own

    @property
    def eval_summary_dir(self) -> Path:
        """``RUN/eval``: the all-splits summary."""
        return self.path / "eval"

    def ensure(self) -> None:
        """Create the directory; a clear RunDirError if it can't be."""
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"--run {self.path} is a file, not a directory; choose another --run")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunDirError(f"cannot create run directory {self.path}: {err.strerror}; choose another --run") from None

    # config
    def saved_config(self) -> dict | None:
        """The run's config.yaml as a dict, or None."""
        if not self.config_path.is_file():
            return None
        from .configtools import load_yaml

        return load_yaml(str(self.config_path))

    def write_config(self, text: str) -> None:
        write_text(self.config_path, text)

    # manifest
    def manifest(self) -> dict:
        """``{"stages": {key: entry}}``; an unreadable manifest is an error (it is never half-written)."""
        if not self.manifest_path.is_file():
            return {"stages": {}}
        try:
            data = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise RunDirError(f"{self.manifest_path} is not valid JSON; restore it or start another --run") from None
        data.setdefault("stages", {})
        return data

    def stage_entry(self, key: str) -> dict | None:
        return self.manifest()["stages"].get(key)

    def update_stage(self, key: str, **fields: Any) -> dict:
        """Merge ``fields`` into the manifest entry of ``key`` and rewrite the manifest atomically."""
        data = self.manifest()
        entry = data["stages"].setdefault(key, {})
        entry.update(fields)
        write_json(self.manifest_path, data)
        return entry

    # lock
    @contextlib.contextmanager
    def lock(self, what: str = "") -> Iterator[str | None]:
        """Hold the run directory's exclusive lock. Yields a note when a stale lock was taken over.

        A second process gets a RunDirError naming the holder's pid and command.
        """
        self.ensure()
        try:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            if err.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
                raise RunDirError(f"run directory {self.path} is not writable ({err.strerror}); make it "
                                  "writable or choose another --run") from None
            raise
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                raise RunDirError(f"run directory {self.path} is in use by pid {holder.get('pid', '?')} "
                                  f"({holder.get('what') or 'another pdm command'}); wait for it to finish "
                                  "or use another --run") from None
            previous = _read_holder(fd)
            note = None
            if previous.get("pid") and not _pid_alive(int(previous["pid"]), previous.get("host")):
                note = f"took over a stale lock left by pid {previous['pid']} ({previous.get('what', '')})"
            info = {"pid": os.getpid(), "host": socket.gethostname(), "what": what or " ".join(sys.argv[1:3]),
                    "since": now_iso()}
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
            try:
                yield note
            finally:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, 0)
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def _read_holder(fd: int) -> dict:
    try:
        raw = os.pread(fd, 4096, 0)
        return json.loads(raw.decode() or "{}")
    except (OSError, ValueError):
        return {}


def _pid_alive(pid: int, host: str | None) -> bool:
    if host and host != socket.gethostname():
        return True  # can't tell; the flock succeeded, so it is not holding it anyway
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
