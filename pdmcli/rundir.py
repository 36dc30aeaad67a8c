"""The run directory: ``config.yaml``, ``manifest.json`` and one fcntl lock.

Layout (see docs/architecture.md): ``RUN/config.yaml`` (the latest resolved config), ``RUN/manifest.json``
(one entry per stage key: status running/done/failed/interrupted, the config hash it used, the config
sections it saw, start/end time, outputs), ``RUN/.lock``. The lock is an ``fcntl.flock`` on ``RUN/.lock``:
the kernel drops it when its process dies, so a lock file left by a dead process is simply taken over.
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
