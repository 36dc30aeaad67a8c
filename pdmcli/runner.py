"""Running a stage against a run directory: skip, resume, refuse, or start afresh.

``execute`` is the one function every run-directory stage goes through:

1. resolve the config (defaults <- RUN/config.yaml <- --config files <- --set overrides);
2. hash the stage's config sections (plus its parameters) and compare with the manifest entry:
   * done with the same hash            -> skip, and say so (unless every output path it names was deleted:
                                           then it runs again, like a changed input);
   * done, same hash, other inputs      -> redo, naming the inputs that changed (see below);
   * another hash (done or not)         -> refuse, listing the changed keys, unless ``--force``;
   * running/failed/interrupted, same   -> resume (the stage's ``run`` picks up its own partial state);
   * only a key the stage lists in ``extendable`` grew (``pdm train``'s ``train.steps``) -> resume, done or
     not: the stage continues from its own partial state to the larger value; the entry's ``extended`` lists
     each such growth (key, from, to), so what ran is on record;
3. hold the run directory's lock while the stage runs; record running/done/failed in the manifest.
   An attempt that stops on a UserError before writing any output (e.g. a wrong --root) is undone:
   config.yaml and manifest.json are put back, so the corrected command needs no --force. ``--force`` deletes
   nothing up front: the old outputs are moved aside (``RunDir.replaced_dir``) and put back when the restarted
   stage stops before writing any output (any error), deleted once it has written its own.

Inputs: a stage that is a pure function of files other stages write (``pdm eval`` of the samples, ``pdm
visualize`` of everything) passes them as ``inputs``: run-directory paths, fingerprinted by content, or named
values (e.g. which sample set is drawn). Their fingerprints are recorded in the manifest entry, outside the config
hash: when only they changed since the stage last finished, it is rerun without ``--force`` and without
removing its outputs, and the runner says which inputs changed (``inputs changed (10pct/samples/ddim50),
re-scoring``: the stage's ``redo_message``). A change of the stage's own config is still refused.

Under ``torchrun`` only rank 0 takes the lock and writes config/manifest; other ranks just run.
"""

from __future__ import annotations

import base64
import contextlib
import copy
import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence, Union

from .atomic import remove_orphans, write_bytes
from .config import Config, diff_keys, dump_config, resolve_config
from .configtools import stable_hash, to_dict
from .console import UI
from .errors import RunDirError, UserError, option
from .rundir import RunDir, now_iso, refuse_demo_folder


#: A stage's inputs: paths (labelled by their run-relative path), or {label: path | JSON-able value}.
Inputs = Union[Sequence[Union[str, os.PathLike]], Mapping[str, Any]]


def dist_rank() -> int:
    """This process's rank under torchrun (0 when not distributed)."""
    return int(os.environ.get("RANK", "0"))


@dataclass
class StageContext:
    """What a stage's ``run`` receives."""

    run: RunDir
    config: Config
    key: str
    params: dict[str, Any]
    ui: UI = field(default_factory=UI)
    force: bool = False
    resumed: bool = False
    #: the ``inputs`` given to :func:`execute`, as {label: path or value}
    inputs: dict[str, Any] = field(default_factory=dict)

    def path(self, *parts: str) -> Path:
        return self.run.path.joinpath(*parts)


@dataclass
class StageResult:
    key: str
    skipped: bool
    outputs: dict[str, Any]


def execute(stage: Any, *, run: str | os.PathLike, config_files: Sequence[str] | None = (),
            overrides: Sequence[str] | None = (), force: bool = False, key: str | None = None,
            params: dict[str, Any] | None = None, ui: UI | None = None,
            clean: Sequence[str] = (), inputs: Inputs | None = None,
            call_overrides: Sequence[str] = ()) -> StageResult:
    """Run ``stage`` in run directory ``run`` (see the module docstring).

    key: the manifest key (default: the stage name; e.g. ``train:10pct:recon``). params: stage parameters that
    enter the hash (e.g. the split). clean: run-directory-relative paths of the stage's outputs (moved aside by a
    ``--force`` restart, see the module docstring).
    inputs: the files (and named values) the stage reads that other stages write: a change of only these
    reruns a finished stage (module docstring); None: the stage has none it tracks.
    call_overrides: ``key=value`` overrides of this call only (applied after ``overrides``): they enter the
    resolved config and the stage's hash but not RUN/config.yaml (``pdm sample --guidance 3`` draws one set
    with guidance 3; the next call without it samples with the run's own value again).
    """
    ui = ui or UI()
    rd = RunDir(run)
    refuse_demo_folder(run)
    key = key or stage.name
    params = dict(params or {})
    named_inputs = _named_inputs(rd, inputs)
    saved = rd.saved_config() if rd.config_path.is_file() else None
    cfg = resolve_config(list(config_files or ()), [*(overrides or ()), *call_overrides], base=saved)
    kept = cfg if not call_overrides else resolve_config(list(config_files or ()), list(overrides or ()), base=saved)
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    sections = list(stage.config_sections)
    # Operational knobs (worker counts, error policy) don't change a stage's results: a stage lists them in
    # ``hash_exclude`` (dotted keys) so changing them doesn't block a resume.
    seen = _drop_keys({s: to_dict(getattr(cfg, s)) for s in sections}, getattr(stage, "hash_exclude", ()))
    digest = stable_hash({**seen, "_params": params} if params else seen)
    if dist_rank() != 0:
        ctx = StageContext(rd, cfg, key, params, ui, force, inputs=named_inputs)
        return StageResult(key, False, stage.run(ctx) or {})
    fingerprints = _input_fingerprints(named_inputs) if inputs is not None else None

    with rd.lock(f"pdm {stage.name} ({key})") as note:
        if note:
            ui.warn(note)
        _MovedAside.recover(rd, key, clean, ui)
        entry = rd.stage_entry(key)
        resumed = False
        extended: list[dict] = []
        if entry and not force:
            if entry.get("hash") != digest:
                recorded = _drop_keys(entry.get("config", {}), getattr(stage, "hash_exclude", ()))
                changed = diff_keys(recorded, seen)
                if entry.get("params", {}) != params:
                    changed += [f"param {k}" for k in sorted(set(entry.get("params", {})) | set(params))
                                if entry.get("params", {}).get(k) != params.get(k)]
                extended = _growth(recorded, seen, changed, getattr(stage, "extendable", ()))
                for growth in extended:  # a finished stage continued: its outputs held a finished result
                    growth["after"] = entry.get("status")
                if not extended:
                    what = ", ".join(changed[:6]) + (" ..." if len(changed) > 6 else "") if changed else "config"
                    raise RunDirError(f"stage '{key}' in {rd.path} was run with another config (changed: {what}); "
                                      f"rerun with {option('force')} to start it afresh, or use another "
                                      f"{option('run')}")
            changed_inputs = _changed_inputs(entry, fingerprints)
            # A finished stage whose output paths were all deleted by hand (a sample set removed to redraw it)
            # has nothing to skip to: the next stage would only report its outputs missing.
            gone = entry.get("status") == "done" and not extended and _outputs_gone(rd, clean)
            what = ", ".join(changed_inputs[:4]) + (" ..." if len(changed_inputs) > 4 else "")
            if extended:
                resumed = True
                ui.info(f"[cyan]extend[/cyan] {key}: "
                        + ", ".join(f"{g['key']} {g['from']} -> {g['to']}" for g in extended)
                        + f", continuing its earlier {entry.get('status', 'run')}")
            elif entry.get("status") == "done" and not changed_inputs and not gone:
                ui.info(f"[green]skip[/green] {key}: already done with this config (hash {digest}); "
                        f"{option('force')} reruns it")
                return StageResult(key, True, entry.get("outputs", {}))
            if entry.get("status") == "done" and gone and not changed_inputs:
                ui.info(f"[cyan]redo[/cyan] {key}: its outputs were deleted ({', '.join(clean)}), running it again")
            elif entry.get("status") == "done":
                # Not a resume and not --force: the stage runs again over its own outputs (caches included).
                ui.info(f"[cyan]redo[/cyan] {key}: inputs changed ({what}), "
                        f"{getattr(stage, 'redo_message', 'rerunning')}")
            else:
                resumed = True
                ui.info(f"[cyan]resume[/cyan] {key}: continuing an earlier {entry.get('status', 'run')}"
                        + (f"; inputs changed ({what})" if changed_inputs else ""))
        if resumed:
            # A killed attempt may have left atomic_open's temporary files (a checkpoint's can be GBs); the lock
            # makes this the only writer, so they are orphans.
            for rel in clean:
                remove_orphans(rd.path / rel)
        # An attempt that stops on bad input before writing anything leaves no trace (see _Bookkeeping); a
        # --force restart's old outputs are moved aside, not deleted, until the stage has written its own.
        before = _Bookkeeping.capture(rd, clean)
        aside = _MovedAside.move(rd, key, clean, before) if force and entry else None
        if aside is not None:
            ui.info(f"[yellow]fresh[/yellow] {key}: {option('force')}, starting afresh (the old outputs are kept "
                    "until it has run)")
        rd.write_config(dump_config(kept, header=f"Resolved config of run {rd.path.name}; written by pdm "
                                                f"{stage.name}.\nEdit with --set/--config, not by hand."))
        history = ({"extended": [*(entry or {}).get("extended", []), *extended]} if extended
                   else {"extended": []} if force else {})
        rd.update_stage(key, stage=stage.name, status="running", hash=digest, config=seen, params=params,
                        started=now_iso(), ended=None, pid=os.getpid(), error=None, **history,
                        **({"inputs": fingerprints} if fingerprints is not None else {}))
        ctx = StageContext(rd, cfg, key, params, ui, force, resumed, inputs=named_inputs)
        t0 = time.time()
        try:
            outputs = stage.run(ctx) or {}
        except BaseException as err:
            # A refusal (or an OS error on output) before the stage wrote anything is undone: bookkeeping
            # restored, and the outputs a --force moved aside put back, byte for byte. Once it wrote output, the
            # new attempt is the one to resume and the old outputs go.
            undone = (isinstance(err, (UserError, OSError)) or aside is not None) \
                and before.restore_if_untouched(rd, clean, aside)
            if not undone:
                if aside is not None and _output_files(rd, clean, folders=False):
                    aside.drop()   # the new attempt wrote output: it is the one to resume

                if isinstance(err, KeyboardInterrupt):
                    _record_failure(rd, key, status="interrupted", ended=now_iso())
                else:
                    _record_failure(rd, key, status="failed", ended=now_iso(),
                                    error=f"{type(err).__name__}: {err}"[:500])
            raise
        if aside is not None:
            aside.drop()
        rd.update_stage(key, status="done", ended=now_iso(), seconds=round(time.time() - t0, 3),
                        outputs=_jsonable(outputs))
        return StageResult(key, False, outputs)


def _named_inputs(rd: RunDir, inputs: Inputs | None) -> dict[str, Any]:
    """{label: path or value}: a sequence's paths are labelled by their run-relative path."""
    if inputs is None:
        return {}
    if isinstance(inputs, Mapping):
        return {str(k): v for k, v in inputs.items()}
    out: dict[str, Any] = {}
    for p in inputs:
        p = Path(p)
        try:
            label = rd.rel(p)
        except ValueError:  # outside the run directory
            label = str(p)
        out[label] = p
    return out


def file_fingerprint(path: Path) -> str:
    """A short hash of a file's bytes ("missing" when absent); of a folder, of its files' names, sizes and
    modification times (a folder of records need not be read whole)."""
    path = Path(path)
    h = hashlib.sha256()
    if path.is_dir():
        for p in sorted(q for q in path.rglob("*") if q.is_file()):
            st = p.stat()
            h.update(f"{p.relative_to(path).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\0".encode("utf-8"))
        return "dir:" + h.hexdigest()[:16]
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return "missing"
    return h.hexdigest()[:16]


def _input_fingerprints(named: Mapping[str, Any]) -> dict[str, str]:
    """{label: fingerprint}: a path's content hash, a value's stable hash."""
    return {label: file_fingerprint(Path(v)) if isinstance(v, os.PathLike) else "value:" + stable_hash(v)
            for label, v in named.items()}


def _changed_inputs(entry: Mapping[str, Any], fingerprints: Mapping[str, str] | None) -> list[str]:
    """Labels of the inputs whose fingerprint differs from the entry's (sorted); [] when none are tracked."""
    if fingerprints is None:
        return []
    old = entry.get("inputs")
    if not isinstance(old, Mapping):
        return sorted(fingerprints)
    return sorted(k for k in set(old) | set(fingerprints) if old.get(k) != fingerprints.get(k))


def _outputs_gone(rd: RunDir, clean: Sequence[str]) -> bool:
    """True when the stage names output paths and none of them exists any more."""
    return bool(clean) and not any((rd.path / rel).exists() for rel in clean)


def _record_failure(rd: RunDir, key: str, **fields: Any) -> None:
    """Mark the entry failed/interrupted. When that write fails too (a full disk), the stage's own error is the
    one worth reporting: the manifest keeps its valid "running" entry, which the next run resumes."""
    try:
        rd.update_stage(key, **fields)
    except (UserError, OSError):
        pass


@dataclass
class _Bookkeeping:
    """The run directory's config.yaml / manifest.json bytes and the stage's output files before a first
    attempt. A mistake in the input (a UserError) found before the stage wrote any output is then undone: a
    "failed" entry with the mistaken config would otherwise make the corrected command need --force (which
    deletes the outputs), and a mistaken --set would stay in config.yaml for the next command."""

    config: bytes | None
    manifest: bytes | None
    outputs: dict[str, tuple[int, int]]

    @staticmethod
    def capture(rd: RunDir, clean: Sequence[str]) -> "_Bookkeeping":
        read = lambda p: p.read_bytes() if p.is_file() else None  # noqa: E731
        return _Bookkeeping(read(rd.config_path), read(rd.manifest_path), _output_files(rd, clean))

    def restore_if_untouched(self, rd: RunDir, clean: Sequence[str], aside: "_MovedAside | None" = None) -> bool:
        """Put config.yaml and manifest.json back when no output changed (a --force restart: when it wrote no
        output, and its moved-aside outputs back too); True when done."""

        try:
            if aside is not None and _output_files(rd, clean, folders=False):
                return False
            if aside is None and _output_files(rd, clean) != self.outputs:
                return False
            if aside is not None:
                aside.restore()
            for path, data in ((rd.config_path, self.config), (rd.manifest_path, self.manifest)):
                if data is None:
                    path.unlink(missing_ok=True)
                else:
                    write_bytes(path, data)
        except (UserError, OSError):
            return False
        return True


@dataclass
class _MovedAside:
    """A ``--force`` restart's old outputs, renamed into ``RUN/.replaced/<key>/`` (same file system: nothing is
    copied) with the config.yaml / manifest.json bytes from before (``.bookkeeping.json``), while the new attempt
    starts: all put back when it stops before writing any output, deleted once it has written one. A restart
    killed before either leaves the folder; the next command of that key puts it back (:meth:`recover`)."""

    root: Path
    moved: list[tuple[Path, Path]]

    _BOOKKEEPING = ".bookkeeping.json"

    @staticmethod
    def move(rd: RunDir, key: str, clean: Sequence[str], before: "_Bookkeeping") -> "_MovedAside":
        root = rd.replaced_dir(key)
        root.mkdir(parents=True, exist_ok=True)
        text = lambda b: None if b is None else base64.b64encode(b).decode("ascii")  # noqa: E731
        write_bytes(root / _MovedAside._BOOKKEEPING,
                    json.dumps({"config": text(before.config), "manifest": text(before.manifest)}).encode())
        moved: list[tuple[Path, Path]] = []
        for rel in sorted(clean, key=lambda r: len(Path(r).parts)):   # a folder before the paths inside it
            target = rd.path / rel
            inside = any(t == target or t in target.parents for t, _ in moved)
            if inside or not target.exists() or rd.path.resolve() not in target.resolve().parents:
                continue
            dest = root / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.rename(target, dest)
            moved.append((target, dest))
        return _MovedAside(root, moved)

    @staticmethod
    def recover(rd: RunDir, key: str, clean: Sequence[str], ui: UI) -> None:
        """Put back what a ``--force`` restart killed before writing any output left in ``.replaced/<key>/``
        (outputs, config.yaml, manifest.json); drop it when the restart had written outputs of its own."""
        root = rd.replaced_dir(key)
        if not root.is_dir():
            return
        if _output_files(rd, clean, folders=False):
            _MovedAside(root, []).drop()
            return
        moved = [(rd.path / rel, root / rel) for rel in clean if (root / rel).exists()]
        try:
            saved = json.loads((root / _MovedAside._BOOKKEEPING).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            saved = None
        _MovedAside(root, moved).restore()
        if isinstance(saved, dict):
            for path, data in ((rd.config_path, saved.get("config")), (rd.manifest_path, saved.get("manifest"))):
                if data is None:
                    path.unlink(missing_ok=True)
                else:
                    write_bytes(path, base64.b64decode(data))
        ui.warn(f"put back the outputs of {key} that an interrupted {option('force')} restart had moved aside "
                f"({rd.rel(root)})")

    def restore(self) -> None:
        for target, dest in reversed(self.moved):
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)  # folders the new attempt made, without a file (restore_if_untouched)
            os.rename(dest, target)
        self.drop()

    def drop(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)
        with contextlib.suppress(OSError):
            self.root.parent.rmdir()  # RUN/.replaced/ when no other restart's outputs are there


def _output_files(rd: RunDir, clean: Sequence[str], folders: bool = True) -> dict[str, tuple[int, int]]:
    """(size, mtime_ns) of every file under the stage's output paths (usually absent on a first attempt);
    folders: an empty output folder counts too."""
    out: dict[str, tuple[int, int]] = {}
    for rel in clean:
        root = rd.path / rel
        paths = [root] if root.is_file() else (p for p in root.rglob("*") if p.is_file()) if root.is_dir() else []
        for p in paths:
            st = p.stat()
            out[str(p.relative_to(rd.path))] = (st.st_size, st.st_mtime_ns)
        if root.is_dir() and folders:
            out.setdefault(f"{rel}/", (0, 0))  # an empty output folder counts as written
    return out


def _growth(old: Mapping[str, Any], new: Mapping[str, Any], changed: Sequence[str],
            extendable: Sequence[str]) -> list[dict]:
    """[{key, from, to}] when every changed key is in ``extendable`` and grew (numbers only), else []. An old
    value of 0 or less is a stage's "default" (``train.steps: 0`` = 1000 x the split's percentage), whose real
    value the runner cannot compare: not a growth."""
    if not changed or not set(changed) <= set(extendable):
        return []
    out = []
    for k in changed:
        a, b = _dotted(dict(old), k), _dotted(dict(new), k)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (a, b)) or not 0 < a < b:
            return []
        out.append({"key": k, "from": a, "to": b, "at": now_iso()})
    return out


def _dotted(tree: dict, key: str) -> Any:
    """The value at the dotted ``key`` of a nested dict (None when absent)."""
    node: Any = tree
    for part in key.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def _drop_keys(tree: dict, dotted: Sequence[str]) -> dict:
    """A copy of ``tree`` without the given dotted keys (e.g. ``data.workers``)."""

    out = copy.deepcopy(tree)
    for key in dotted:
        *parents, last = key.split(".")
        node = out
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
            if node is None:
                break
        if isinstance(node, dict):
            node.pop(last, None)
    return out


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)
