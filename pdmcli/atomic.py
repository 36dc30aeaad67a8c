"""Atomic file writes: write to a temporary file in the same directory, fsync, then ``os.replace``.

A crash at any point leaves either the old file or the new one, never a half-written file. All writers in the
project go through these helpers.

Finished files get the mode any other tool's would: ``0o666`` less the umask (0644 under the usual 022), or what a
default ACL of the directory prescribes. The temporary file is created with ``os.open(..., 0o666)`` so that the
kernel applies the umask itself (``tempfile.mkstemp`` would leave 0600); reading the umask would need
``os.umask``, which changes it process-wide for a moment, and would ignore default ACLs.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import secrets
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

from .errors import UserError, option


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file beside ``path``; on a clean exit it replaces ``path`` atomically.

    On an exception the temporary file is removed and ``path`` is untouched. A full disk (``ENOSPC``) or a
    read-only directory becomes a :class:`UserError` naming the path.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = _create_temp(path)
    except OSError as err:
        raise _as_user_error(err, path) from err
    try:
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise _as_user_error(err, path) from err
        raise


#: The name :func:`atomic_open` gives its temporary files: ``.<target name>.<8 random chars>.tmp``.
_TEMP_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")


def _create_temp(path: Path, attempts: int = 100) -> tuple[int, str]:
    """Create ``.<name>.<8 hex chars>.tmp`` beside ``path``, exclusively, mode ``0o666`` less the umask (applied
    by the kernel, as for any new file); returns (descriptor, name). Like ``tempfile.mkstemp`` except the mode."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)
    for _ in range(attempts):
        tmp = str(path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue  # a name another writer holds: draw again
    raise FileExistsError(errno.EEXIST, f"no free temporary name beside {path} after {attempts} tries")


def remove_orphans(directory: str | os.PathLike) -> list[Path]:
    """Delete the temporary files that writers killed inside :func:`atomic_open` left under ``directory``
    (recursively); returns them. Only safe while no other process writes there (hold the run's lock)."""
    root = Path(directory)
    if not root.is_dir():
        return []
    found = [p for p in root.rglob(".*.tmp") if _TEMP_NAME.match(p.name) and p.is_file()]
    for p in found:
        p.unlink(missing_ok=True)
    return found


def check_writable(path: str | os.PathLike, option: str = option("out")) -> None:
    """Refuse an output path that cannot be written, with a one-line UserError naming ``option``, before any
    work is done: ``path`` is a directory, or its folder (or the nearest existing ancestor, where the missing
    folders would be created) is not a directory or not writable. Leaves nothing behind."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{option} {path} is a directory; pass a file path")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"{option} {path}: {parent} is not a directory; choose another path")
    # Permission bits do not tell (root ignores them, /proc refuses anyway): try the real thing.
    try:
        fd, tmp = _create_temp(parent / ".pdm-write-check")
    except OSError as err:
        raise UserError(f"{option} {path}: cannot write in {parent} ({err.strerror}); choose a writable "
                        "folder") from None
    os.close(fd)
    os.unlink(tmp)


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two paths name one file: the same inode (through links, ``..``, case-folding mounts) when both
    exist, else the same absolute path with symlinks resolved."""
    a, b = Path(a), Path(b)
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return a.resolve() == b.resolve()


def check_not_input(outputs: Iterable[tuple[str | os.PathLike, str]],
                    inputs: Iterable[tuple[str | os.PathLike, str]] = ()) -> None:
    """Refuse, before any work, an output that would destroy what is read: one of the inputs, or a path inside
    an input folder (``--gt DIR``); a one-line UserError naming both options. outputs, inputs: ``(path,
    option)`` pairs, e.g. ``(Path("a.ply"), "--out")``, ``(Path("a.ply"), "CLOUD")``; None paths are skipped.
    With a run's own files and :func:`check_writable`: :func:`pdmcli.rundir.check_output`, the one output
    guard of every command."""
    ins = [(Path(p), o) for p, o in inputs if p is not None]
    for path, option in outputs:
        if path is None:
            continue
        path = Path(path)
        for src, what in ins:
            if same_file(path, src):
                raise UserError(f"{option} {path} is the input {what} {src}; writing it would overwrite the "
                                "input: choose another output path")
            if src.is_dir() and _inside(path, src):
                raise UserError(f"{option} {path} is inside the input folder {what} {src}; writing there would "
                                "change what is read: choose an output path outside it")


def _inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` lies (at any depth) inside ``folder``, links resolved."""
    try:
        Path(path).resolve().relative_to(Path(folder).resolve())
    except (ValueError, OSError):
        return False
    return True


def _as_user_error(err: OSError, path: Path) -> Exception:
    if err.errno == errno.ENOSPC:
        return UserError(f"no space left on device while writing {path}; free some disk space and rerun "
                         "(the previous version of the file is intact)")
    if err.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
        return UserError(f"cannot write {path}: {err.strerror}; make the run directory writable or choose "
                         f"another {option('run')}")
    if err.errno in (errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.EEXIST):
        return UserError(f"cannot write {path}: {err.strerror}; choose a path in an existing, writable folder")
    return err


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Atomically write ``data`` to ``path``."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Atomically write ``text`` (UTF-8) to ``path``."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any, *, indent: int = 2) -> None:
    """Atomically write ``obj`` as JSON. NaN/inf are refused (they are not JSON)."""
    write_text(path, json.dumps(obj, indent=indent, allow_nan=False, sort_keys=False) + "\n")


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append one JSON line. Appends of one short line are atomic enough on POSIX; a torn last line left by
    a crash is skipped by :func:`read_jsonl`."""
    path = Path(path)
    line = json.dumps(record, allow_nan=True) + "\n"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a", encoding="utf-8") as fh:
            fh.write(line)
            fh.flush()
    except OSError as err:
        raise _as_user_error(err, path) from err


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Read a JSON-lines file, skipping a torn (unparseable) final line."""
    out: list[dict] = []
    path = Path(path)
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out
