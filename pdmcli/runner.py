"""Running a stage against a run directory: skip, resume, refuse, or start afresh.

``execute`` is the one function every run-directory stage goes through:

1. resolve the config (defaults <- RUN/config.yaml <- --config files <- --set overrides);
2. hash the stage's config sections (plus its parameters) and compare with the manifest entry:
   * done with the same hash            -> skip, and say so;
   * another hash (done or not)         -> refuse, listing the changed keys, unless ``--force``;
   * running/failed/interrupted, same   -> resume (the stage's ``run`` picks up its own partial state);
3. hold the run directory's lock while the stage runs; record running/done/failed in the manifest.
   A first attempt that stops on a UserError before writing any output (e.g. a wrong --root) is undone:
   config.yaml and manifest.json are put back, so the corrected command needs no --force.

Under ``torchrun`` only rank 0 takes the lock and writes config/manifest; other ranks just run.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from .atomic import remove_orphans
from .config import Config, diff_keys, dump_config, resolve_config
from .configtools import stable_hash, to_dict
from .console import UI
from .errors import ConfigError, RunDirError, UserError
from .rundir import RunDir, now_iso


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

    @property
    def is_main_process(self) -> bool:
        return dist_rank() == 0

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
            clean: Sequence[str] = ()) -> StageResult:
    """Run ``stage`` in run directory ``run`` (see the module docstring).

    key: the manifest key (default: the stage name; e.g. ``train:10pct:recon``). params: stage parameters that
    enter the hash (e.g. the split). clean: run-directory-relative paths removed before a ``--force`` restart.
    """
    ui = ui or UI()
    rd = RunDir(run)
    key = key or stage.name
    params = dict(params or {})
    saved = rd.saved_config() if (rd.path / "config.yaml").is_file() else None
    cfg = resolve_config(list(config_files or ()), list(overrides or ()), base=saved)
    if cfg.threads:
        import torch

        torch.set_num_threads(cfg.threads)
    sections = list(stage.config_sections)
    # Operational knobs (worker counts, error policy) don't change a stage's results: a stage lists them in
    # ``hash_exclude`` (dotted keys) so changing them doesn't block a resume.
    seen = _drop_keys({s: to_dict(getattr(cfg, s)) for s in sections}, getattr(stage, "hash_exclude", ()))
    digest = stable_hash({**seen, "_params": params} if params else seen)
    if dist_rank() != 0:
        ctx = StageContext(rd, cfg, key, params, ui, force)
        return StageResult(key, False, stage.run(ctx) or {})

    with rd.lock(f"pdm {stage.name} ({key})") as note:
        if note:
            ui.warn(note)
        entry = rd.stage_entry(key)
        resumed = False
        if entry and not force:
            if entry.get("hash") != digest:
                changed = diff_keys(entry.get("config", {}), seen)
                if entry.get("params", {}) != params:
                    changed += [f"param {k}" for k in sorted(set(entry.get("params", {})) | set(params))
                                if entry.get("params", {}).get(k) != params.get(k)]
                what = ", ".join(changed[:6]) + (" ..." if len(changed) > 6 else "") if changed else "config"
                raise RunDirError(f"stage '{key}' in {rd.path} was run with another config (changed: {what}); "
                                  "rerun with --force to start it afresh, or use another --run")
            if entry.get("status") == "done":
                ui.info(f"[green]skip[/green] {key}: already done with this config (hash {digest}); "
                        "--force reruns it")
                return StageResult(key, True, entry.get("outputs", {}))
            resumed = True
            ui.info(f"[cyan]resume[/cyan] {key}: continuing an earlier {entry.get('status', 'run')}")
        if resumed:
            # A killed attempt may have left atomic_open's temporary files (a checkpoint's can be GBs); the lock
            # makes this the only writer, so they are orphans.
            for rel in clean:
                remove_orphans(rd.path / rel)
        if force and entry:
            for rel in clean:
                target = (rd.path / rel).resolve()
                if rd.path.resolve() in target.parents and target.exists():
                    shutil.rmtree(target) if target.is_dir() else target.unlink()
            ui.info(f"[yellow]fresh[/yellow] {key}: --force, starting afresh")
        # A first attempt that stops on bad input before writing anything leaves no trace (see _Bookkeeping).
        before = _Bookkeeping.capture(rd, clean) if entry is None else None
        rd.write_config(dump_config(cfg, header=f"Resolved config of run {rd.path.name}; written by pdm "
                                                f"{stage.name}.\nEdit with --set/--config, not by hand."))
        rd.update_stage(key, stage=stage.name, status="running", hash=digest, config=seen, params=params,
                        started=now_iso(), ended=None, pid=os.getpid(), error=None)
        ctx = StageContext(rd, cfg, key, params, ui, force, resumed)
        t0 = time.time()
        try:
            outputs = stage.run(ctx) or {}
        except KeyboardInterrupt:
            _record_failure(rd, key, status="interrupted", ended=now_iso())
            raise
        except BaseException as err:
            if not (isinstance(err, UserError) and before is not None and before.restore_if_untouched(rd, clean)):
                _record_failure(rd, key, status="failed", ended=now_iso(), error=f"{type(err).__name__}: {err}"[:500])
            raise
        rd.update_stage(key, status="done", ended=now_iso(), seconds=round(time.time() - t0, 3),
                        outputs=_jsonable(outputs))
        return StageResult(key, False, outputs)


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

    def restore_if_untouched(self, rd: RunDir, clean: Sequence[str]) -> bool:
        """Put config.yaml and manifest.json back when no output changed; True when done."""
        from .atomic import write_bytes

        try:
            if _output_files(rd, clean) != self.outputs:
                return False
            for path, data in ((rd.config_path, self.config), (rd.manifest_path, self.manifest)):
                if data is None:
                    path.unlink(missing_ok=True)
                else:
                    write_bytes(path, data)
        except (UserError, OSError):
            return False
        return True


def _output_files(rd: RunDir, clean: Sequence[str]) -> dict[str, tuple[int, int]]:
    """(size, mtime_ns) of every file under the stage's output paths (usually absent on a first attempt)."""
    out: dict[str, tuple[int, int]] = {}
    for rel in clean:
        root = rd.path / rel
        paths = [root] if root.is_file() else (p for p in root.rglob("*") if p.is_file()) if root.is_dir() else []
        for p in paths:
            st = p.stat()
            out[str(p.relative_to(rd.path))] = (st.st_size, st.st_mtime_ns)
        if root.is_dir():
            out.setdefault(f"{rel}/", (0, 0))  # an empty output folder counts as written
    return out


def _drop_keys(tree: dict, dotted: Sequence[str]) -> dict:
    """A copy of ``tree`` without the given dotted keys (e.g. ``data.workers``)."""
    import copy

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


def resolve_device(name: str) -> "Any":
    """``auto`` -> cuda when available, else cpu. Returns a torch.device."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} requested but CUDA is not available; use --set device=cpu")
    return dev
