"""Everything ``pdm visualize`` draws for a run, written under ``RUN/viz/``.

Each split shows one sample set (``sets[split]``; default the newest, see :meth:`RunDir.newest_sample_set`), and
its report section lists every evaluated set of the split side by side.

Per split (``RUN/viz/<split>/``): ``grid.png`` (input | reconstruction | ground truth for ``n_objects``
test objects, picked round-robin over categories in sample order), ``turntable_<uid>.gif`` for the first
``turntables`` of them, ``cd_hist.png`` when the split has been evaluated, ``curves_recon.png`` and
``curves_prior.png`` from ``RUN/<split>/recon/metrics.jsonl`` and ``RUN/<split>/prior/metrics.jsonl``. For
the run: ``index.html`` linking all of it with the eval tables, each split's section opening with a rotatable
WebGL view of the grid's objects (reconstruction next to ground truth; scripts in ``RUN/viz/viewer/``, see
:mod:`pdmcli.viz.viewer`).
"""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..runstate import check_data_index
from ..atomic import read_jsonl
from ..errors import DataError, UserError
from .config import VizConfig
from .report import Figure, Section, write_report
from ..data.records import RecordError, read_record
from ..eval.evaluate import load_json, read_cloud_safe
from ..samplesets.index import read_sample_index
from ..rundir import RunDir

Log = Callable[[str], None]


def _safe_name(uid: str) -> str:
    """A file-name-safe version of a uid (uids may hold slashes or spaces)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", uid)[:120] or "object"


def pick_objects(entries: Sequence[Any], n: int) -> list[Any]:
    """Up to ``n`` entries (sample-index rows, or mappings with a ``category``), taking one per category in
    turn (categories in order of first appearance), so every category shows up in a short grid."""
    by_cat: dict[str, list[Any]] = {}
    for e in entries:
        cat = e.get("category") if isinstance(e, Mapping) else e.category
        by_cat.setdefault(str(cat if cat is not None else "?"), []).append(e)
    queues = list(by_cat.values())
    out: list[Any] = []
    k = 0
    while len(out) < n and any(k < len(q) for q in queues):
        for q in queues:
            if k < len(q) and len(out) < n:
                out.append(q[k])
        k += 1
    return out


def _read_per_object(path: Path) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    if not path.is_file():
        return out
    with open(path, newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            vals = {}
            for key in ("cd", "f1", "baseline_cd"):
                try:
                    vals[key] = float(row.get(key) or "nan")
                except ValueError:
                    vals[key] = math.nan
            out[row["uid"]] = {**vals, "category": row.get("category", "?")}
    return out


def _load_record(path: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(image, points) of a data record, each None when absent; both None when it cannot be read."""

    try:
        z = read_record(path, (), optional=("image", "points"))
    except RecordError:
        return None, None
    return z.get("image"), z.get("points")


def visualize_split(run_dir: Path, split: str, cfg: VizConfig, *, name: str | None = None,
                    log: Log | None = None) -> Section:
    """Draw one split's pictures from sample set ``name`` (default: the newest); returns its section of the
    report (paths relative to ``RUN/viz``)."""
    from . import plots
    from .grid import GridItem, render_grid, save_png
    from .splat import BLUE, ORANGE
    from .turntable import save_turntable
    from .viewer import Panel, Viewer, ViewerItem

    run_dir = Path(run_dir)
    rd = RunDir(run_dir)
    out = rd.viz_split_dir(split)
    name = name or rd.newest_sample_set(split)
    if name is None:
        raise UserError(f"{rd.samples_root(split)} holds no sample set; run `pdm sample --run {run_dir} --split "
                        f"{split}` first")
    sample_index = read_sample_index(rd.sample_index_path(split, name),
                                     fix=f"run `pdm sample --run {run_dir} --split {split} --name {name}` first")
    data_index = check_data_index(
        load_json(rd.data.index_path, "data index", f"run `pdm preprocess --run {run_dir}` first"),
        rd.data.index_path, f"rerun `pdm preprocess --run {run_dir} --force`")
    data_by_uid = {str(e["uid"]): e for e in data_index.get("objects", []) if isinstance(e, Mapping) and "uid" in e}
    entries = sample_index.rows
    if not entries:
        raise DataError(f"sample index {sample_index.path} lists no samples; rerun `pdm sample`")
    eval_files = rd.eval_files(split, name)
    scores = _read_per_object(eval_files.per_object)
    metrics = json.loads(eval_files.metrics.read_text(encoding="utf-8")) if eval_files.metrics.is_file() else None
    summary = rd.eval_files(split).metrics
    others = (json.loads(summary.read_text(encoding="utf-8")).get("sets") or {}) if summary.is_file() else {}
    sec = Section(title=f"split {split} · samples {name}", metrics=metrics,
                  sets=others if len(others) > 1 else None,
                  note="" if metrics else f"not evaluated yet: run `pdm eval --run {run_dir} --split {split}`")

    items, clouds = [], []
    for e in pick_objects(entries, cfg.n_objects):
        uid = e.uid
        pred, problem = read_cloud_safe(sample_index.cloud_path(e))
        d = data_by_uid.get(uid)
        image, gt = _load_record(rd.data.entry_path(d)) if d else (None, None)
        s = scores.get(uid)
        label = f"{uid}  ·  {e.category or '?'}"
        if s and math.isfinite(s["cd"]):
            label += f"  ·  CD {s['cd']:.1f}  F1 {s['f1']:.3f}"
            if math.isfinite(s.get("baseline_cd", math.nan)):
                label += f"  (mean shape CD {s['baseline_cd']:.1f})"
        if problem:  # drawn as blank cells; say why
            label += "  ·  prediction unreadable"
        if gt is None:
            label += "  ·  ground truth missing"
        items.append(GridItem(label, image, pred, gt))
        clouds.append((uid, pred, gt))
    grid = render_grid(items, azimuths=cfg.azimuths, elevation=cfg.elevation, cell=cfg.image_size,
                       point_radius=cfg.point_radius, projection=cfg.projection)
    save_png(out / "grid.png", grid)
    sec.figures.append(Figure(f"{split}/grid.png", f"{split}: input | reconstruction (blue) | ground truth "
                                                   f"(orange), azimuths {', '.join(f'{a:g}' for a in cfg.azimuths)}°"))
    # The same objects in the report's interactive view (the grid above stays as its static fallback).
    sec.viewer = Viewer([ViewerItem(it.label, [Panel("reconstruction", it.pred, BLUE, missing="prediction unreadable"),
                                               Panel("ground truth", it.gt, ORANGE, missing="ground truth missing")])
                         for it in items], azimuth=cfg.azimuths[0], elevation=cfg.elevation)
    if log:
        log(f"wrote {out / 'grid.png'} ({len(items)} objects)")
    for uid, pred, gt in clouds[:cfg.turntables]:
        name = f"turntable_{_safe_name(uid)}.gif"
        save_turntable(out / name, pred, gt, fps=cfg.gif_fps, n_frames=cfg.gif_frames, elevation=cfg.gif_elevation,
                       size=cfg.image_size, point_radius=cfg.point_radius, projection=cfg.projection)
        sec.figures.append(Figure(f"{split}/{name}", f"{uid}: reconstruction | ground truth"))
    if scores:
        by_cat: dict[str, list[float]] = {}
        for s in scores.values():
            by_cat.setdefault(str(s["category"]), []).append(s["cd"])
        base = (metrics or {}).get("baseline") or {}
        base_mean = {c: g.get("cd") for c, g in base.get("per_category", {}).items() if g.get("cd") is not None}
        try:
            plots.save(out / "cd_hist.png", plots.cd_histogram_png(by_cat, base_mean, title=f"CD per object, {split}"))
            sec.figures.append(Figure(f"{split}/cd_hist.png", "per-object CD; dashed: the mean-shape baseline"))
        except ValueError:  # every object failed: nothing to draw
            pass
    for kind, model, what in (("recon", rd.recon(split), "reconstruction model"),
                              ("prior", rd.prior(split), "prior")):
        recs = read_jsonl(model.metrics)
        if recs:
            try:
                plots.save(out / f"curves_{kind}.png", plots.training_curves_png(recs, title=f"{kind} {split}"))
                sec.figures.append(Figure(f"{split}/curves_{kind}.png", f"training curves, {what} {split}"))
            except ValueError:
                pass
    return sec


def visualize_run(run_dir: Path, splits: Sequence[str], cfg: VizConfig, *, log: Log | None = None,
                  sets: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Draw every split in ``splits`` (the sample set ``sets[split]``, default the newest), then write
    ``RUN/viz/index.html``."""

    run_dir = Path(run_dir)
    rd = RunDir(run_dir)
    viz = rd.viz_dir
    sections = [visualize_split(run_dir, s, cfg, name=(sets or {}).get(s), log=log) for s in splits]
    page = write_report(rd.viz_report, rd.title, sections)
    files = sorted(str(p.relative_to(viz)) for p in viz.rglob("*") if p.is_file())
    return {"index": str(page), "files": files}
