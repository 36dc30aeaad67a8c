"""``pdm preprocess``: turn a dataset folder (R2N2, Pix3D, or any meshes) into ``RUN/data/``.

Output (docs/architecture.md, "Preprocessed data")::

    DATA/index.json              written last: its presence means the folder is complete
    DATA/objects/<uid>.npz       one per sample (object x view), written atomically
    DATA/datacard.json, .md      counts per category and split, skipped entries with reasons, normalisation
    DATA/.preprocess_state.json  the fingerprint of the settings the npz files were made with
    DATA/.work/geom/<key>.npz    per-object ground truth while preprocessing runs (removed at the end)

Passes: (1) the loader indexes the dataset (split, order); (2) ground truth per object, in parallel, cached in
``.work``; (3) normalisation statistics, combined in sorted object order; (4) one npz per sample, in parallel.

Determinism: every random choice is seeded from (config seed, object key), statistics are summed in a fixed
order and the npz files are written with fixed zip timestamps, so the output is byte-identical whatever the
number of workers. Resumability: a run that dies keeps every finished npz (atomic writes) and its geometry
cache; the next run with the same settings validates and keeps them, and redoes the rest. Different settings
(a new fingerprint) discard the old files.

Bad input: a loader raises :class:`DataError` for a bad entry; with ``on_error="skip"`` (default) the entry is
left out and its reason recorded in the datacard, with ``on_error="fail"`` the first one is raised.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import shutil
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..atomic import write_json, write_text
from ..errors import DataError, option
from ..rundir import DataDir
from .config import DataConfig
from .records import (RECORD_KEYS, EntryRef, Geometry, LoaderIndex, NormStats, ObjectRef, Skip, combine_stats,
                      npz_bytes, read_npz, write_record)

#: Bump when the npz content changes meaning: old folders are then rebuilt instead of reused.
FORMAT_VERSION = 1
NPZ_KEYS = RECORD_KEYS
#: std ddof per normalisation scope: the reference's split-wide statistics are torch.std (ddof 1), its
#: per-shape ones numpy .std (ddof 0).
SCOPE_DDOF = {"split": 1, "shape": 0}
Progress = Callable[[str, int, int], None]


@dataclass
class PreprocessReport:
    """data_dir: the folder written. counts: category -> split -> samples. objects: category -> split ->
    distinct objects. written / reused: npz files made now / kept from an interrupted run. skipped: left-out
    entries with reasons. stats: the normalisation statistics (as in datacard.json)."""

    data_dir: Path
    counts: dict[str, dict[str, int]]
    objects: dict[str, dict[str, int]]
    written: int
    reused: int
    skipped: list[Skip] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return sum(n for c in self.counts.values() for n in c.values())


# npz writing and reading live in .records (the one place that opens them); re-exported for callers.
__all__ = ["preprocess", "PreprocessReport", "normalise_sample", "npz_bytes", "read_npz"]


# ------------------------------------------------------------------------------------------- workers
def _loader(dataset: str):
    return importlib.import_module(f"pdmcli.data.{dataset}")


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)  # one process per core; nested threads would oversubscribe


def _geometry_path(data_dir: Path, key: str) -> Path:
    return DataDir(data_dir).work_dir / "geom" / f"{key}.npz"


def _read_geometry(path: Path, num_points: int) -> Geometry | None:
    z = read_npz(path)
    if z is None or z.get("points") is None or z["points"].shape != (num_points, 3):
        return None
    return Geometry(z["points"], int(z["stat_count"]), z["stat_sum"], float(z["stat_sumsq"]), z["canonical"])


def _geometry_task(args: tuple) -> tuple[str, tuple | None, str | None]:
    """(object, root, cfg, data_dir) -> (key, ((count, sum, sumsq), canonical) | None, error reason | None)."""
    obj, root, cfg, data_dir = args
    path = _geometry_path(data_dir, obj.key)
    geo = _read_geometry(path, cfg.num_points)
    if geo is None:
        try:
            geo = _loader(cfg.dataset).load_geometry(obj, root, cfg)
        except (DataError, OSError) as err:
            return obj.key, None, str(err)
        write_record(path, {"points": geo.points, "stat_count": np.int64(geo.stat_count),
                                     "stat_sum": geo.stat_sum, "stat_sumsq": np.float64(geo.stat_sumsq),
                            "canonical": geo.canonical})
    return obj.key, ((geo.stat_count, geo.stat_sum, geo.stat_sumsq), geo.canonical), None


def normalise_sample(points: np.ndarray, R: np.ndarray, T: np.ndarray, K: np.ndarray, image_size: int,
                     stats: NormStats, canonical: np.ndarray):
    """Normalise points (N, 3) and fold the normalisation into the camera (R, T, K) that sees them.

    p_n = C (p - mean) / scale with C = canonical; the returned camera maps p_n to the same pixels as (R, T)
    maps p. Returns (points_n (N,3), R', T', K, norm_mean = C mean, norm_scale): ``norm_scale * p_n +
    norm_mean`` is the object in the canonical frame, in the dataset's original units.
    """
    from ..geometry.cameras import Camera

    C = np.asarray(canonical, dtype=np.float64)
    mean = np.asarray(stats.mean, dtype=np.float64)
    pts = ((np.asarray(points, dtype=np.float64) - mean) / stats.scale) @ C.T
    cam = Camera.from_numpy(np.asarray(R) @ C.T, T, K, (image_size, image_size), dtype=_float64())
    cam = cam.fold_normalization(C @ mean, stats.scale)
    return (pts, cam.R[0].numpy(), cam.T[0].numpy(), cam.K[0].numpy(), C @ mean, stats.scale)


def _float64():
    import torch

    return torch.float64


def _sample_arrays(entry: EntryRef, view, geo: Geometry, stats: NormStats, image_size: int) -> dict:
    pts, R, T, K, nm, ns = normalise_sample(geo.points, view.R, view.T, view.K, image_size, stats, geo.canonical)
    if not (np.isfinite(pts).all() and np.isfinite(R).all() and np.isfinite(T).all()):
        raise DataError(f"{entry.source_id}: normalisation produced NaN/inf (degenerate ground truth)")
    return {"image": np.ascontiguousarray(view.image, dtype=np.uint8),
            "mask": np.ascontiguousarray(view.mask, dtype=np.uint8),
            "points": pts.astype(np.float32), "R": R.astype(np.float32), "T": T.astype(np.float32),
            "K": K.astype(np.float32), "norm_mean": np.asarray(nm, np.float32),
            "norm_scale": np.asarray(ns, np.float32), "category": np.array(entry.category),
            "uid": np.array(entry.uid), "source_id": np.array(entry.source_id)}


def _sample_task(args: tuple) -> tuple[str, str | None]:
    """(entry, root, cfg, data_dir, stats) -> (uid, error reason | None); writes objects/<uid>.npz."""
    entry, root, cfg, data_dir, stats = args
    loader = _loader(cfg.dataset)
    try:
        geo = _read_geometry(_geometry_path(data_dir, entry.object_key), cfg.num_points)
        if geo is None:
            raise DataError(f"{entry.source_id}: ground-truth cache {entry.object_key} vanished while "
                            "preprocessing ran; rerun pdm preprocess")
        view = loader.load_view(entry, root, cfg)
        arrays = _sample_arrays(entry, view, geo, stats, cfg.image_size)
    except (DataError, OSError) as err:
        return entry.uid, str(err)
    write_record(DataDir(data_dir).record_path(entry.uid), arrays)
    return entry.uid, None


class _Workers:
    """Runs task functions in this process (workers == 1) or in one spawn pool shared by every pass of a
    preprocess call (spawning costs seconds: the workers import torch). Results arrive in any order; callers
    record them by key. An exception from ``on_result`` (an interrupt) cancels what has not started."""

    def __init__(self, workers: int):
        self.workers = workers
        self._ex: ProcessPoolExecutor | None = None

    def run(self, fn: Callable, tasks: list, on_result: Callable[[Any], None]) -> None:
        if self.workers <= 1 or len(tasks) <= 1:
            for t in tasks:
                on_result(fn(t))
            return
        if self._ex is None:
            import multiprocessing as mp

            self._ex = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"),
                                           initializer=_init_worker)
        futures = [self._ex.submit(fn, t) for t in tasks]
        try:
            for fut in as_completed(futures):
                on_result(fut.result())
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise

    def __enter__(self) -> "_Workers":
        return self

    def __exit__(self, *exc) -> None:
        if self._ex is not None:
            self._ex.shutdown(wait=True, cancel_futures=True)
            self._ex = None


# ------------------------------------------------------------------------------------------- orchestration
def _fingerprint(cfg: DataConfig, root: Path) -> str:
    keys = ("dataset", "categories", "image_size", "num_points", "views", "gt_source", "split_file",
            "train_fraction", "norm_stats", "exclude_occluded", "exclude_truncated", "mesh_views", "seed")
    if cfg.up_axis != "+y":  # a new key enters only when set, so the folders made before it keep their fingerprint
        keys = keys + ("up_axis",)
    payload = {k: getattr(cfg, k) for k in keys}
    if cfg.gt_replacement:          # a key added later: absent at its old behaviour, so old folders are kept
        payload["gt_replacement"] = True
    for key in ("pc15k_root", "exclude_slightly_occluded"):   # the same for these
        if getattr(cfg, key):
            payload[key] = getattr(cfg, key)
    payload["root"] = str(root.resolve())
    payload["format"] = FORMAT_VERSION
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _prepare_dir(data_dir: Path, fingerprint: str) -> None:
    """Keep earlier files only if they were made with the same settings."""
    dd = DataDir(data_dir)
    state = dd.state_path
    old = None
    if state.is_file():
        try:
            old = json.loads(state.read_text(encoding="utf-8")).get("fingerprint")
        except (OSError, json.JSONDecodeError):
            old = None
    if old != fingerprint:
        for sub in (dd.objects_dir, dd.work_dir):
            if sub.exists():
                shutil.rmtree(sub)
        dd.index_path.unlink(missing_ok=True)
    dd.objects_dir.mkdir(parents=True, exist_ok=True)
    write_json(state, {"fingerprint": fingerprint, "format": FORMAT_VERSION})


def _fail_message(skip: Skip) -> str:
    where = "" if skip.source and skip.source in skip.reason else f"{skip.source}: "
    return f"{where}{skip.reason} (data.on_error=fail; set data.on_error=skip to leave bad entries out)"


def _is_exclusion(skip: Skip) -> bool:
    return skip.reason.startswith("excluded:")


def _valid_npz(path: Path, entry: EntryRef, stats: NormStats, canonical: np.ndarray, cfg: DataConfig) -> bool:
    """An npz from an earlier run is kept only if it is complete and made with these statistics."""
    z = read_npz(path)
    if z is None or any(k not in z for k in NPZ_KEYS):
        return False
    S, N = cfg.image_size, cfg.num_points
    shapes = {"image": (S, S, 3), "mask": (S, S), "points": (N, 3), "R": (3, 3), "T": (3,), "K": (3, 3)}
    if any(z[k].shape != s for k, s in shapes.items()):
        return False
    return (str(z["uid"]) == entry.uid and z["image"].dtype == np.uint8
            and float(z["norm_scale"]) == float(np.float32(stats.scale))
            and np.array_equal(z["norm_mean"], (canonical @ stats.mean).astype(np.float32))
            and bool(np.isfinite(z["points"]).all()))


def _entry_stats(index: LoaderIndex, entries: list[EntryRef], obj_parts: dict[str, tuple], cfg: DataConfig
                 ) -> tuple[dict[str, NormStats], dict[str, Any]]:
    """Statistics per entry uid, and their summary for the datacard."""
    ddof = SCOPE_DDOF[index.scope]
    if index.scope == "shape":
        per_obj = {k: combine_stats([p], ddof) for k, p in obj_parts.items()}
        scales = np.array([s.scale for s in per_obj.values()]) if per_obj else np.zeros(1)
        summary = {"scope": "shape", "std_ddof": ddof, "objects": len(per_obj),
                   "scale": {"min": float(scales.min()), "median": float(np.median(scales)),
                             "max": float(scales.max())}}
        return {e.uid: per_obj[e.object_key] for e in entries}, summary
    groups: dict[tuple[str, str], set[str]] = {}
    for e in entries:
        groups.setdefault((e.category, e.split), set()).add(e.object_key)
    split_stats = {g: combine_stats([obj_parts[k] for k in sorted(keys)], ddof) for g, keys in groups.items()}
    if cfg.norm_stats == "train":
        for (cat, split) in list(split_stats):
            if split != "train":
                if (cat, "train") not in split_stats:
                    raise DataError(f"category {cat}: no training objects, so norm_stats=train has no statistics; "
                                    "set data.norm_stats=split")
                split_stats[(cat, split)] = split_stats[(cat, "train")]
    summary = {"scope": "split", "std_ddof": ddof, "norm_stats": cfg.norm_stats, "per_split": {}}
    for (cat, split), s in sorted(split_stats.items()):
        summary["per_split"].setdefault(cat, {})[split] = {"mean": [float(v) for v in s.mean],
                                                           "scale": float(s.scale),
                                                           "objects": len(groups[(cat, split)])}
    return {e.uid: split_stats[(e.category, e.split)] for e in entries}, summary


def preprocess(dataset: str, root: str | Path, out_dir: str | Path, *, cfg: DataConfig | None = None,
               progress: Progress | None = None) -> PreprocessReport:
    """Preprocess ``root`` (a ``dataset`` layout) into ``out_dir`` (= RUN/data). ``cfg.dataset`` and
    ``cfg.root`` are overridden by the arguments. ``progress(phase, done, total)`` is called after every
    object ("geometry") and sample ("samples"); an exception it raises aborts the run (resumable).

    Raises DataError at once for a missing root or an unknown layout, and for the first bad entry with
    ``on_error="fail"``. Returns a :class:`PreprocessReport`.
    """
    root = Path(root)
    data_dir = Path(out_dir)
    cfg = dataclasses.replace(cfg or DataConfig(), dataset=dataset, root=str(root),
                              categories=list((cfg or DataConfig()).categories))
    cfg.validate()
    if not root.exists():
        raise DataError(f"dataset root {root}: not found; pass {option('root')} pointing at the {dataset} folder")
    if not root.is_dir():
        raise DataError(f"dataset root {root}: not a folder; pass {option('root')} pointing at the {dataset} folder")
    loader = _loader(dataset)
    index: LoaderIndex = loader.build_index(root, cfg)
    if len({e.uid for e in index.entries}) != len(index.entries):   # a loader's bug, not the user's input
        raise ValueError(f"{dataset} loader produced duplicate uids")
    skipped = list(index.skipped)
    if cfg.on_error == "fail":
        bad = [s for s in skipped if not _is_exclusion(s)]
        if bad:
            raise DataError(_fail_message(bad[0]))
    if not index.entries:
        raise DataError(f"{root}: no usable {dataset} entries (skipped {len(skipped)}"
                        f"{': ' + skipped[0].reason if skipped else ''}); check {option('root')} and "
                        f"{option('categories')}")

    _prepare_dir(data_dir, _fingerprint(cfg, root))
    tick = progress or (lambda phase, done, total: None)

    # Passes 2-4 share one worker pool.
    with _Workers(cfg.workers) as pool:
        return _run_passes(pool, index, root, data_dir, cfg, skipped, tick)


def _run_passes(pool: "_Workers", index: LoaderIndex, root: Path, data_dir: Path, cfg: DataConfig,
                skipped: list[Skip], tick: Progress) -> PreprocessReport:
    """Passes 2-4 and the outputs (see the module docstring)."""
    # Pass 2: ground truth per object.
    used = {e.object_key for e in index.entries}
    objects: list[ObjectRef] = sorted((o for o in index.objects if o.key in used), key=lambda o: o.key)
    obj_by_key = {o.key: o for o in objects}
    obj_parts: dict[str, tuple] = {}
    obj_errors: dict[str, str] = {}
    canonical: dict[str, np.ndarray] = {}
    done = [0]

    def on_geometry(res: tuple) -> None:
        key, parts, err = res
        if err is not None:
            if cfg.on_error == "fail":
                raise DataError(_fail_message(Skip(obj_by_key[key].source, obj_by_key[key].category, err)))
            obj_errors[key] = err
        else:
            obj_parts[key], canonical[key] = parts
        done[0] += 1
        tick("geometry", done[0], len(objects))

    pool.run(_geometry_task, [(o, root, cfg, data_dir) for o in objects], on_geometry)
    for key in sorted(obj_errors):
        o = obj_by_key[key]
        skipped.append(Skip(o.source, o.category, obj_errors[key]))
    entries = [e for e in index.entries if e.object_key in obj_parts]

    # Pass 3: normalisation statistics.
    stats, stats_summary = _entry_stats(index, entries, obj_parts, cfg)

    # Pass 4: one npz per sample (valid ones from an interrupted run are kept).
    todo, reused = [], 0
    done[0] = 0
    for e in entries:
        if _valid_npz(DataDir(data_dir).record_path(e.uid), e, stats[e.uid], canonical[e.object_key], cfg):
            reused += 1
            done[0] += 1
            tick("samples", done[0], len(entries))
        else:
            todo.append(e)
    entry_by_uid = {e.uid: e for e in entries}
    sample_errors: dict[str, str] = {}

    def on_sample(res: tuple) -> None:
        uid, err = res
        if err is not None:
            if cfg.on_error == "fail":
                e = entry_by_uid[uid]
                raise DataError(_fail_message(Skip(e.source_id, e.category, err)))
            sample_errors[uid] = err
        done[0] += 1
        tick("samples", done[0], len(entries))

    pool.run(_sample_task, [(e, root, cfg, data_dir, stats[e.uid]) for e in todo], on_sample)
    for e in entries:
        if e.uid in sample_errors:
            skipped.append(Skip(e.source_id, e.category, sample_errors[e.uid]))
    final = [e for e in entries if e.uid not in sample_errors]
    if not final:
        raise DataError(f"{root}: every {index.dataset} entry was skipped (first reason: "
                        f"{skipped[0].reason if skipped else '?'}); check the dataset files")

    # Index: dense order of the surviving objects per (category, split); stale npz files removed.
    report = _write_outputs(data_dir, index, final, skipped, stats_summary, cfg, root, reused,
                            len(todo) - len(sample_errors))
    shutil.rmtree(DataDir(data_dir).work_dir, ignore_errors=True)
    return report


def _write_outputs(data_dir: Path, index: LoaderIndex, final: list[EntryRef], skipped: list[Skip],
                   stats_summary: dict, cfg: DataConfig, root: Path, reused: int, written: int
                   ) -> PreprocessReport:
    cat_idx = {c: i for i, c in enumerate(index.categories)}
    split_idx = {"train": 0, "test": 1}
    final = sorted(final, key=lambda e: (cat_idx[e.category], split_idx[e.split], e.rank, e.view))
    listed = index.listed
    order: dict[tuple[str, str, int], int] = {}
    next_order: dict[tuple[str, str], int] = {}
    rows = []
    counts: dict[str, dict[str, int]] = {c: {"train": 0, "test": 0} for c in index.categories}
    n_objects: dict[str, dict[str, int]] = {c: {"train": 0, "test": 0} for c in index.categories}
    for e in final:
        k = (e.category, e.split, e.rank)
        if k not in order:
            order[k] = next_order.get(k[:2], 0)
            next_order[k[:2]] = order[k] + 1
            n_objects[e.category][e.split] += 1
        counts[e.category][e.split] += 1
        rows.append({"uid": e.uid, "category": e.category, "split": e.split, "order": order[k],
                     "file": DataDir.record_file(e.uid), "source_id": e.source_id, "object": e.object_key,
                     "view": e.view, **({"listed": e.rank} if listed is not None else {})})
    dd = DataDir(data_dir)
    keep = {dd.record_path(e.uid) for e in final}
    for p in dd.objects_dir.glob("*.npz"):
        if p not in keep:
            p.unlink()

    exclusions = [s for s in skipped if _is_exclusion(s)]
    errors = [s for s in skipped if not _is_exclusion(s)]
    card = {"dataset": index.dataset, "root": str(root.resolve()), "categories": index.categories,
            "samples": counts, "objects": n_objects, "total_samples": len(rows),
            "skipped": [s._asdict() for s in errors], "excluded": [s._asdict() for s in exclusions],
            "normalization": stats_summary, "notes": index.notes, "warnings": list(index.warnings),
            "config": dataclasses.asdict(cfg)}
    write_json(dd.datacard_json, card)
    write_text(dd.datacard_md, _datacard_md(card))
    write_json(dd.index_path, {
        "dataset": index.dataset, "categories": index.categories, "image_size": cfg.image_size,
        "num_points": cfg.num_points, "views": cfg.views, "val_fraction": cfg.val_fraction,
        "normalization": {"scope": stats_summary["scope"], "std_ddof": stats_summary["std_ddof"]},
        "fingerprint": _fingerprint(cfg, root),
        **({"listed": dict(listed), "split_source": str(index.notes.get("split", ""))} if listed is not None
           else {}),
        "objects": rows})
    return PreprocessReport(data_dir, counts, n_objects, written, reused, skipped, stats_summary,
                            list(index.warnings))


def _datacard_md(card: dict) -> str:
    lines = [f"# Data card: {card['dataset']}", "", f"Root: `{card['root']}`", "",
             "| category | train samples | test samples | train ids | test ids |",
             "|---|---:|---:|---:|---:|"]
    for c in card["categories"]:
        s, o = card["samples"][c], card["objects"][c]
        lines.append(f"| {c} | {s['train']} | {s['test']} | {o['train']} | {o['test']} |")
    lines += ["", f"Total samples: {card['total_samples']}", ""]
    norm = card["normalization"]
    lines.append(f"## Normalisation ({norm['scope']} scope, std ddof {norm['std_ddof']})")
    lines.append("")
    if norm["scope"] == "split":
        lines += ["| category | split | mean | scale (std) | objects |", "|---|---|---|---:|---:|"]
        for c, per in norm["per_split"].items():
            for split, s in per.items():
                mean = ", ".join(f"{v:.4f}" for v in s["mean"])
                lines.append(f"| {c} | {split} | ({mean}) | {s['scale']:.5f} | {s['objects']} |")
    else:
        sc = norm["scale"]
        lines.append(f"Per-shape std over {norm['objects']} objects: min {sc['min']:.4f}, median "
                     f"{sc['median']:.4f}, max {sc['max']:.4f}.")
    lines += ["", f"## Skipped entries ({len(card['skipped'])})", ""]
    lines += [f"- `{s['source']}` ({s['category'] or '?'}): {s['reason']}" for s in card["skipped"][:200]]
    if len(card["skipped"]) > 200:
        lines.append(f"- ... and {len(card['skipped']) - 200} more (see datacard.json)")
    if card["excluded"]:
        lines += ["", f"## Excluded by option ({len(card['excluded'])})", ""]
        lines += [f"- `{s['source']}`: {s['reason']}" for s in card["excluded"][:200]]
    lines += ["", "## Notes", ""] + [f"- {k}: {v}" for k, v in card["notes"].items()]
    lines += [f"- warning: {w}" for w in card.get("warnings", [])]
    return "\n".join(lines) + "\n"
