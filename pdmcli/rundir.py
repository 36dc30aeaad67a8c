"""The run directory: every artifact path of its layout, ``config.yaml``, ``manifest.json`` and one fcntl lock.

This docstring is the one place that documents the whole layout; every path below has an accessor here, and
the code builds no run-directory path from a literal elsewhere (``tests/test_rundir_layout.py`` checks that a
run built by the CLI holds exactly the files these accessors name)::

    RUN/config.yaml                        config_path: the latest resolved config
    RUN/manifest.json                      manifest_path: one entry per stage key (below; a training's key:
                                           train_key(split, prior))
    RUN/.lock                              lock_path: the fcntl lock
    RUN/.replaced/<key>/                   replaced_dir(key): a --force restart's old outputs while it starts
    RUN/data/                              data (a DataDir): pdm preprocess
        index.json                           DataDir.index_path: the objects, their split and order
        objects/<uid>.npz                    DataDir.objects_dir, record_path(uid) (record_file(uid) relative,
                                             entry_path(index entry)): one record per sample (data/records.py)
        datacard.json, datacard.md           DataDir.datacard_json / datacard_md
        .preprocess_state.json, .work/       DataDir.state_path / work_dir: preprocessing's resume state
    RUN/<split>/recon/                     recon(split) (a ModelDir): pdm train --split <split> (trained_splits():
                                           the splits with a finished one; unfinished_splits(): started, never
                                           finished)
    RUN/<split>/prior/                     prior(split) (a ModelDir): pdm train --prior --split <split>, the
                                           split's own unconditional prior (model(split, prior): either)
        checkpoints/step-XXXXXXXX.pt         ModelDir.checkpoints (pdmcli/checkpoint.py names the files)
        metrics.jsonl                        ModelDir.metrics: the training log
        model.safetensors                    ModelDir.weights: the exported weights
    RUN/<split>/samples/                   samples_root(split): the split's sample sets (sample_sets(split),
                                           newest_sample_set(split); splits_with_samples() of the run)
    RUN/<split>/samples/<NAME>/            samples_dir(split, name): pdm sample, one named sample set
        index.json                           sample_index_path(split, name) (pdmcli/samplesets/index.py); what the
                                             set was conditioned on: sample_set_condition(split, name)
        <uid>.ply                            the clouds, named by the index's ``file`` fields
    RUN/<split>/eval/<NAME>/               eval_files(split, name) (an EvalFiles; eval_dir(split, name) the
                                           folder): pdm eval of one set
        metrics.json, per_object.csv,        EvalFiles.metrics / per_object / table
        table.md, scores.jsonl               EvalFiles.table / scores (the per-object score cache)
    RUN/<split>/eval/<NAME>+mesh-<METHOD>/ mesh_eval_files(split, name, method) (mesh_eval_name(name, method)
                                           the folder's name; mesh_evals(split, name) the methods done):
                                           pdm eval --mesh, the same four files for the set's clouds meshed by
                                           METHOD (poisson, ball-pivoting, alpha), cloud and mesh side by side
    RUN/<split>/eval/                      eval_files(split): the split's summary: the main set's record
        metrics.json, per_object.csv,        (the one evaluated last by name, else the newest) with every
        table.md                             evaluated set side by side under ``sets``
        reference-scores.jsonl               EvalFiles.reference_scores: the reference rows' score cache
                                             (mean shape, chance, between instances), shared by the sets
    RUN/eval/                              eval_summary_dir
        summary.md, summary.json             run_summary_md / run_summary_json: every split side by side
    RUN/viz/                               viz_dir: pdm visualize (the files: pdmcli/viz/visualize.py)
        index.html                           viz_report (its heading: the run's title)
        <split>/                             viz_split_dir(split)
        viewer/                              the report's WebGL viewer scripts (pdmcli/viz/viewer.py)

Every file above but a page a user put beside a sample is the run's own (``owns(path)``): a one-shot command's
output may not be one (:func:`check_output`).

``<split>`` is a training fraction (``10pct``, any ``Npct``); ``<NAME>`` a sample-set name
(:mod:`pdmcli.samplesets.names`). ``RunDir.rel(path)`` gives an accessor's path relative to ``RUN`` (the form the
runner's ``clean`` paths and manifest entries take).

Old layouts: a run trained before per-split priors holds one prior shared by every split in ``RUN/prior/``
(``shared_prior``); it is never used, only detected, so that sampling names the command that trains the
split's own (:func:`pdmcli.inference.loading.split_prior`).
A run written before named sample sets held one set directly in ``RUN/<split>/samples/`` (clouds and
``index.json``); :meth:`RunDir.sample_sets` refuses it in one line that says how to move it into a set's folder.

The manifest: one entry per stage key (status running/done/failed/interrupted, the config hash it used, the
config sections it saw, its parameters, the fingerprints of its input files, start/end time, outputs).
The lock is an ``fcntl.flock`` on ``RUN/.lock``: the kernel drops it when its process dies, so a lock file left
by a dead process is simply taken over.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from .atomic import check_not_input, check_writable, write_json, write_text
from .errors import RunDirError, UserError, clip, option
from .configtools import load_yaml
from .runstate import MANIFEST, check_state


#: A split's name (``--split``, a run's split folder): a training fraction written ``<percent>pct``.
_FRACTION = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*pct\s*$")


def parse_fraction(text: str | float, option: str | None = None) -> float:
    """``"10pct"`` -> 0.1 (also ``"2.5pct"``; a float in (0, 1] passes through). UserError for anything else,
    e.g. ``"150pct"``, ``"0pct"``, ``"abc"``, ``"10PCT"`` or ``"1e1pct"``.

    The one rule for a training fraction (``--split``, the dataset subsets, a run's split folders): decimal digits,
    an optional decimal part, then lower-case ``pct``; blanks around the number are ignored. Split names are also
    folder names, so no other spellings (case, exponents, signs) are accepted. ``option`` names the option the
    text came from in the error (e.g. ``"--split"``); without it the error says ``fraction``.
    """
    what = f"{option} {text!r}" if option else f"fraction {text!r}"
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
        if 0.0 < value <= 1.0:
            return value
        raise UserError(f"{what}: must be in (0, 1] or written like '10pct'")
    m = _FRACTION.match(str(text))
    if not m:
        raise UserError(f"{what}: not understood; write it like '10pct', '50pct' or '100pct'")
    value = float(m.group(1)) / 100.0
    if not 0.0 < value <= 1.0:
        raise UserError(f"{what}: must be between 0pct (exclusive) and 100pct")
    return value


#: ``pdm demo --out OUT`` writes its run to ``OUT/<DEMO_RUN>`` and its plan to ``OUT/<DEMO_PLAN>`` (its data to OUT/data).
DEMO_RUN, DEMO_PLAN = "run", "demo.json"


def demo_run(path: str | os.PathLike) -> Path | None:
    """The run directory inside a ``pdm demo --out`` folder ``path`` (``path/run``), when ``path`` is one (it
    holds demo.json and a run with a manifest or config) and is not itself a run directory; else None. Lets a
    command read ``--run runs/demo`` as the demo's run ``runs/demo/run``."""
    p = Path(path)
    inner = RunDir(p / DEMO_RUN)
    if not (p / DEMO_PLAN).is_file() or RunDir(p).manifest_path.is_file() or RunDir(p).config_path.is_file():
        return None
    return inner.path if inner.manifest_path.is_file() or inner.config_path.is_file() else None


def refuse_demo_folder(path: str | os.PathLike) -> None:
    """RunDirError (one line) when ``path`` is the folder of ``pdm demo --out`` rather than a run: a stage run
    there would start a second run beside the demo's. Names the run to pass instead."""
    inner = demo_run(path)
    if inner is not None:
        raise RunDirError(f"{option('run')} {path} is the folder of pdm demo, not a run; its run is {inner}: pass "
                          f"{option('run')} {inner}")


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


@dataclass(frozen=True)
class DataDir:
    """A preprocessed data folder (``RUN/data/``, or any folder ``pdm preprocess`` writes; see the module doc)."""

    path: Path

    @property
    def index_path(self) -> Path:
        return self.path / "index.json"

    @property
    def objects_dir(self) -> Path:
        return self.path / "objects"

    @staticmethod
    def record_file(uid: str) -> str:
        """A record's path relative to the folder, as the index's ``file`` field holds it."""
        return f"objects/{uid}.npz"

    def record_path(self, uid: str) -> Path:
        return self.path / self.record_file(uid)

    def entry_path(self, entry: Any) -> Path:
        """The record of one data-index entry: its ``file`` field, else the record of its ``uid``."""
        return self.path / str(entry.get("file") or self.record_file(str(entry["uid"])))

    @property
    def datacard_json(self) -> Path:
        return self.path / "datacard.json"

    @property
    def datacard_md(self) -> Path:
        return self.path / "datacard.md"

    @property
    def state_path(self) -> Path:
        """The fingerprint of the settings the records were made with (preprocessing's resume test)."""
        return self.path / ".preprocess_state.json"

    @property
    def work_dir(self) -> Path:
        """Preprocessing's per-object ground-truth cache while it runs (removed at the end)."""
        return self.path / ".work"


@dataclass(frozen=True)
class ModelDir:
    """A training output folder: ``RUN/<split>/recon/`` or ``RUN/<split>/prior/``."""

    path: Path

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def metrics(self) -> Path:
        """The training log, one JSON record per line."""
        return self.path / "metrics.jsonl"

    @property
    def weights(self) -> Path:
        """The exported weights (safetensors)."""
        return self.path / "model.safetensors"


@dataclass(frozen=True)
class EvalFiles:
    """The files of one evaluation folder: ``RUN/<split>/eval/<NAME>/`` (a set) or ``RUN/<split>/eval/``."""

    path: Path

    @property
    def metrics(self) -> Path:
        return self.path / "metrics.json"

    @property
    def per_object(self) -> Path:
        return self.path / "per_object.csv"

    @property
    def table(self) -> Path:
        return self.path / "table.md"

    @property
    def scores(self) -> Path:
        """The per-object score cache (a set's folder only)."""
        return self.path / "scores.jsonl"

    @property
    def reference_scores(self) -> Path:
        """The reference rows' score cache (the split's folder only: mean shape, chance and between-instances
        scores depend on the split's data, not on a set, so its sets share them)."""
        return self.path / "reference-scores.jsonl"


_SAMPLES, _INDEX, _EVAL = "samples", "index.json", "eval"
_MESH_EVAL = "+mesh-"  # between a set's name and a meshing method: RUN/<split>/eval/<NAME>+mesh-<METHOD>/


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

    def owns(self, path: str | os.PathLike) -> bool:
        """Whether ``path`` (inside this run directory, or not) is a file the run's stages write: config.yaml,
        manifest.json, the lock, anything under data/, eval/, viz/, a split's recon/, prior/ or eval/, and a
        sample set's index.json and the clouds it lists. A one-shot command's output must not be one
        (:func:`check_output`); other files inside the run (a page beside a sample) may."""
        try:
            rel = Path(os.path.abspath(path)).relative_to(os.path.abspath(self.path)).parts
        except ValueError:
            return False
        if not rel:
            return True
        if rel[0] in {self.config_path.name, self.manifest_path.name, self.lock_path.name, ".replaced",
                      self.data.path.name, self.eval_summary_dir.name, self.viz_dir.name}:
            return True
        if len(rel) >= 2 and rel[1] in ("recon", "prior", _EVAL):
            return True
        if len(rel) == 4 and rel[1] == _SAMPLES:  # a set's index and the clouds it lists
            return rel[-1] == _INDEX or rel[-1] in _listed_files(self.sample_index_path(rel[0], rel[2]))
        return len(rel) == 3 and rel[1] == _SAMPLES and rel[2] == _INDEX

    def replaced_dir(self, key: str) -> Path:
        """``RUN/.replaced/<key>/``: a ``--force`` restart's old outputs, moved aside until the new attempt has
        written its own (pdmcli/runner.py); absent otherwise."""
        return self.path / ".replaced" / key

    @property
    def title(self) -> str:
        """How a report names the run: ``pdm demo`` for the run of a ``pdm demo --out`` folder, else ``pdm run
        NAME`` with its folder's name (and its parent's when the name alone says nothing: ``run``)."""
        parent = self.path.resolve().parent
        if self.path.name == DEMO_RUN and (parent / DEMO_PLAN).is_file():
            return f"pdm demo ({parent.name})" if parent.name != "demo" else "pdm demo"
        name = self.path.resolve().name
        return f"pdm run {parent.name}/{name}" if name == DEMO_RUN else f"pdm run {name}"

    def __truediv__(self, other: str) -> Path:
        return self.path / other

    def rel(self, path: str | os.PathLike) -> str:
        """``path`` (an accessor's) relative to the run directory, e.g. ``10pct/samples/ddim50``."""
        return Path(path).relative_to(self.path).as_posix()

    # data and trained models
    @property
    def data(self) -> DataDir:
        """``RUN/data``: the preprocessed data."""
        return DataDir(self.path / "data")

    def recon(self, split: str) -> ModelDir:
        """``RUN/<split>/recon``: the split's reconstruction model."""
        return ModelDir(self.path / split / "recon")

    def prior(self, split: str) -> ModelDir:
        """``RUN/<split>/prior``: the unconditional prior (DWS, BDM) trained on the split's own training shapes."""
        return ModelDir(self.path / split / "prior")

    @property
    def shared_prior(self) -> ModelDir:
        """``RUN/prior``: where pdm before per-split priors kept one prior for every split (read-only: detected
        to tell the user which split prior to train, never sampled with)."""
        return ModelDir(self.path / "prior")

    def trained_splits(self) -> list[str]:
        """The splits (``Npct`` folders) holding a finished reconstruction model, smallest fraction first: a
        checkpoint in ``RUN/<split>/recon``, and no unfinished ``train:<split>:recon`` entry in the manifest
        (installed weights, e.g. the demo's, have no entry and count as finished)."""
        from .checkpoint import list_checkpoints

        stages = self.manifest()["stages"] if self.manifest_path.is_file() else {}
        found = []
        for d in self.path.glob("*pct"):
            try:
                fraction = parse_fraction(d.name)
            except UserError:
                continue
            entry = stages.get(self.train_key(d.name))
            if list_checkpoints(self.recon(d.name).checkpoints) and (entry is None or finished_once(entry)):
                found.append((fraction, d.name))
        return [name for _, name in sorted(found)]

    def unfinished_splits(self) -> list[str]:
        """The splits whose reconstruction training started and never finished (a ``train:<split>:recon``
        manifest entry running, failed or interrupted, never done before), smallest fraction first: what to name
        when no split has a finished model."""
        stages = self.manifest()["stages"] if self.manifest_path.is_file() else {}
        found = []
        for key, entry in stages.items():
            parts = key.split(":")
            if len(parts) == 3 and parts[0] == "train" and parts[2] == "recon" and not finished_once(entry):
                with contextlib.suppress(UserError):
                    found.append((parse_fraction(parts[1]), parts[1]))
        return [name for _, name in sorted(found)]

    @staticmethod
    def train_key(split: str, prior: bool = False) -> str:
        """The manifest key of ``pdm train --split <split>`` (``--prior``: of the split's prior)."""
        return f"train:prior:{split}" if prior else f"train:{split}:recon"

    def model(self, split: str, prior: bool = False) -> ModelDir:
        """The output folder of ``pdm train --split <split>`` (``--prior``: the split's prior)."""
        return self.prior(split) if prior else self.recon(split)

    # sample sets and their evaluation
    def samples_root(self, split: str) -> Path:
        """``RUN/<split>/samples``: the folder holding the split's sample sets."""
        return self.path / split / _SAMPLES

    def samples_dir(self, split: str, name: str) -> Path:
        """The folder of sample set ``name``: ``samples/<name>/``."""
        return self.samples_root(split) / name

    def sample_index_path(self, split: str, name: str) -> Path:
        """The set's index (:mod:`pdmcli.samplesets.index` reads and writes it)."""
        return self.samples_dir(split, name) / _INDEX

    def sample_sets(self, split: str) -> list[str]:
        """Names of the split's sample sets (those with an ``index.json``), oldest index first. A split holding
        samples in the layout before named sets (``samples/index.json``) is refused (UserError, one line)."""
        root = self.samples_root(split)
        if (root / _INDEX).is_file():
            raise UserError(f"{root} holds samples in the layout before named sample sets (its own index.json); "
                            f"move its files into {root / 'default'}/ to keep them as the set 'default', or "
                            "delete them and sample again")
        found = [(index.stat().st_mtime_ns, index.parent.name) for index in root.glob(f"*/{_INDEX}")]
        return [name for _, name in sorted(found)]

    def newest_sample_set(self, split: str) -> str | None:
        """The set whose index was written last among those conditioned on each object's own photo (the one
        ``pdm visualize`` draws and ``pdm eval`` summarises by default; the reference sets of ``sample.condition``
        swapped / none only when there is nothing else), or None."""
        sets = self.sample_sets(split)
        own = [n for n in sets if self.sample_set_condition(split, n) == "image"]
        return (own or sets)[-1] if sets else None

    def sample_set_condition(self, split: str, name: str) -> str:
        """What set ``name``'s clouds were conditioned on (``sample.condition`` in its index.json's settings:
        image, swapped or none; ``image`` when the index does not say or cannot be read)."""
        try:
            header = json.loads(self.sample_index_path(split, name).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return "image"
        settings = header.get("settings") if isinstance(header, dict) else None
        value = settings.get("condition") if isinstance(settings, dict) else None
        return value if value in ("image", "swapped", "none") else "image"

    def splits_with_samples(self) -> list[str]:
        """Names of the folders ``RUN/<split>`` that hold at least one sample set (unsorted, no duplicates)."""
        return sorted({p.parent.parent.parent.name for p in self.path.glob(f"*/{_SAMPLES}/*/{_INDEX}")})

    def eval_dir(self, split: str, name: str | None = None) -> Path:
        """``RUN/<split>/eval`` (the split's summary), or ``RUN/<split>/eval/<name>`` (one set's files)."""
        root = self.path / split / _EVAL
        return root if name is None else root / name

    def eval_files(self, split: str, name: str | None = None) -> EvalFiles:
        """The files of :meth:`eval_dir` (``metrics``, ``per_object``, ``table``, ``scores``)."""
        return EvalFiles(self.eval_dir(split, name))

    @staticmethod
    def mesh_eval_name(name: str, method: str) -> str:
        """The evaluation name of set ``name``'s clouds meshed by ``method`` (``pdm eval --mesh``), e.g.
        ``ddim50+mesh-poisson``; no sample set can be called that (``+`` is not allowed in set names)."""
        return f"{name}{_MESH_EVAL}{method}"

    def mesh_eval_files(self, split: str, name: str, method: str) -> EvalFiles:
        """``RUN/<split>/eval/<name>+mesh-<method>``: the scores of set ``name``'s meshes (same files as a set)."""
        return self.eval_files(split, self.mesh_eval_name(name, method))

    def mesh_evals(self, split: str, name: str) -> list[str]:
        """The meshing methods whose scores of set ``name`` exist (a ``metrics.json``), sorted."""
        prefix = self.mesh_eval_name(name, "")
        root = self.eval_dir(split)
        return sorted(p.parent.name[len(prefix):] for p in root.glob(f"*/{EvalFiles(root).metrics.name}")
                      if p.parent.name.startswith(prefix) and len(p.parent.name) > len(prefix))

    @property
    def eval_summary_dir(self) -> Path:
        """``RUN/eval``: the all-splits summary."""
        return self.path / _EVAL

    @property
    def run_summary_md(self) -> Path:
        return self.eval_summary_dir / "summary.md"

    @property
    def run_summary_json(self) -> Path:
        return self.eval_summary_dir / "summary.json"

    # pictures
    @property
    def viz_dir(self) -> Path:
        """``RUN/viz``: what ``pdm visualize`` draws."""
        return self.path / "viz"

    def viz_split_dir(self, split: str) -> Path:
        return self.viz_dir / split

    @property
    def viz_report(self) -> Path:
        """``RUN/viz/index.html``: the page linking every picture."""
        return self.viz_dir / "index.html"

    def ensure(self) -> None:
        """Create the directory; a clear RunDirError if it can't be."""
        if self.path.exists() and not self.path.is_dir():
            raise RunDirError(f"{option('run')} {self.path} is a file, not a directory; choose another {option('run')}")
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise RunDirError(f"cannot create run directory {self.path}: {err.strerror}; choose another "
                              f"{option('run')}") from None

    # config
    def saved_config(self) -> dict | None:
        """The run's config.yaml as a dict, or None."""
        if not self.config_path.is_file():
            return None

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
            raise RunDirError(f"{self.manifest_path} is not valid JSON; restore it or start another "
                              f"{option('run')}") from None
        except OSError as err:
            raise RunDirError(f"{self.manifest_path}: cannot be read ({err.strerror}); restore it or start "
                              f"another {option('run')}") from None
        check_state(data, MANIFEST, self.manifest_path, f"restore it (pdm writes it, it is not edited by hand) or "
                                                         f"start another {option('run')}")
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

        A second process gets a RunDirError naming the holder's pid and command. ``RUN/.lock`` is opened without
        following a link and must be a regular file (a link or a folder planted there is refused in one line,
        never written through). What this call created (the lock file; the run directory itself when it did not
        exist) is removed again when the command is refused, so a refusal leaves nothing behind.
        """
        made_dir = not self.path.exists()
        self.ensure()
        fd, made_lock = _open_lock(self.lock_path, self.path)
        ok = False
        try:
            previous = _read_holder(fd)
            note = None
            if previous.get("pid") and not _pid_alive(previous["pid"], previous.get("host")):
                note = f"took over a stale lock left by pid {previous['pid']} ({clip(previous.get('what', ''))})"
            info = {"pid": os.getpid(), "host": socket.gethostname(), "what": what or " ".join(sys.argv[1:3]),
                    "since": now_iso()}
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
            try:
                yield note
                ok = True
            finally:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, 0)
                if not ok and made_lock:
                    # Refused: take back what this call made (still holding the lock: a process that opened
                    # the file meanwhile finds it unlinked and opens the path again, _open_lock).
                    with contextlib.suppress(OSError):
                        os.unlink(self.lock_path)
                    if made_dir:
                        with contextlib.suppress(OSError):
                            self.path.rmdir()  # only when empty: the refused stage wrote nothing there
                fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def _open_lock(path: Path, run: Path, attempts: int = 20) -> tuple[int, bool]:
    """(descriptor, created) of the lock file ``path``, opened without following a link, checked to be a
    regular file and flock-ed (exclusive); RunDirError (one line) otherwise, or when another process holds it.
    A lock file unlinked by a refused holder before this flock succeeded is opened again (the descriptor must
    name the file at ``path``)."""
    import stat

    flags = os.O_RDWR | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NONBLOCK", 0)
    for _ in range(attempts):
        created = False
        try:
            try:
                fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o644)
                created = True
            except FileExistsError:
                fd = os.open(path, flags)
        except FileNotFoundError:
            continue  # unlinked between the two opens
        except OSError as err:
            if err.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
                raise RunDirError(f"run directory {run} is not writable ({err.strerror}); make it writable or "
                                  f"choose another {option('run')}") from None
            if err.errno in (errno.ELOOP, errno.EISDIR, errno.ENXIO, errno.EMLINK):
                raise RunDirError(f"{path} is not a regular file (a link, a folder or a device was found there); "
                                  f"remove it and rerun (pdm makes it itself)") from None
            raise RunDirError(f"{path}: cannot be opened ({err.strerror}); remove it and rerun") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:   # a hard link: writing it would write another file
            os.close(fd)
            raise RunDirError(f"{path} is not a regular file (a link, a folder or a device was found there); "
                              f"remove it and rerun (pdm makes it itself)")
        fcntl.fcntl(fd, fcntl.F_SETFL, fcntl.fcntl(fd, fcntl.F_GETFL) & ~getattr(os, "O_NONBLOCK", 0))
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise RunDirError(f"run directory {run} is in use by pid {clip(holder.get('pid', '?'))} "
                              f"({clip(holder.get('what') or 'another pdm command')}); wait for it to finish or "
                              f"use another {option('run')}") from None
        try:
            same = os.stat(path, follow_symlinks=False).st_ino == st.st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd, created
        os.close(fd)  # closing drops the flock of a file no longer at ``path``
    raise RunDirError(f"{path}: could not be opened steadily (another process keeps replacing it); rerun")


def check_not_run_file(outputs: Any) -> None:
    """Refuse, before any work, an output that is a file a run directory's stages write (:meth:`RunDir.owns`:
    its manifest, its metrics, a sample set's clouds): one line naming the option. outputs: ``(path, option)``
    pairs; None paths are skipped."""
    for path, what in outputs:
        run = run_of(Path(path).parent) if path is not None else None
        if run is not None and run.owns(path):
            raise UserError(f"{what} {path} is a file of run directory {run.path}, which its stages write; choose "
                            "an output path outside it")


def check_output(path: str | os.PathLike, what: str, inputs: Any = ()) -> None:
    """The one output guard of a command, before any work: not an input nor inside an input folder
    (:func:`pdmcli.atomic.check_not_input`), not a file of a run (:func:`check_not_run_file`), and writable
    (:func:`pdmcli.atomic.check_writable`). what: the option (``--out``); inputs: ``(path, option)`` pairs."""
    check_not_input([(path, what)], inputs)
    check_not_run_file([(path, what)])
    check_writable(path, what)


def _listed_files(index_path: Path) -> set[str]:
    """The cloud files a sample set's index lists (``file``, else ``<uid>.ply``); empty when unreadable."""
    try:
        rows = json.loads(index_path.read_text(encoding="utf-8")).get("objects", [])
        return {str(r.get("file") or f"{r.get('uid')}.ply") for r in rows if isinstance(r, dict)}
    except (OSError, ValueError, AttributeError):
        return set()


def run_of(path: str | os.PathLike) -> RunDir | None:
    """The run directory ``path`` lies in (the nearest folder above it holding a ``manifest.json``), or None."""
    p = Path(os.path.abspath(path))
    for folder in (p, *p.parents):
        if RunDir(folder).manifest_path.is_file():
            return RunDir(folder)
    return None


def finished_once(entry: dict) -> bool:
    """Whether a training's manifest entry finished, now or before a continuation to more steps that has not
    finished yet (its checkpoints hold a finished model: the one at the step it ended, and later ones)."""
    return entry.get("status") == "done" or any(g.get("after") == "done" for g in entry.get("extended") or [])


def _read_holder(fd: int) -> dict:
    try:
        raw = os.pread(fd, 4096, 0)
        holder = json.loads(raw.decode() or "{}")
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


def _pid_alive(pid: Any, host: Any) -> bool:
    if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
        return False  # not a pid pdm wrote: nothing holds it
    if host and host != socket.gethostname():
        return True  # can't tell; the flock succeeded, so it is not holding it anyway
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
