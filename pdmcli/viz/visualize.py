"""Everything ``pdm visualize`` draws for a run, written under ``RUN/viz/``.

Each split shows one sample set (``sets[split]``; default the newest, see :meth:`RunDir.newest_sample_set`), and
its report section lists every evaluated set of the split side by side.

Per split (``RUN/viz/<split>/``): ``grid.png`` (input | reconstruction | ground truth for ``n_objects``
test objects, picked round-robin over categories in sample order), ``turntable_<uid>.gif`` for the first
``turntables`` of them, ``cd_hist.png`` when the split has been evaluated, ``curves_recon.png`` from
``RUN/<split>/recon/metrics.jsonl``. For the run: ``curves_prior.png`` from ``RUN/prior/metrics.jsonl`` and
``index.html`` linking all of it with the eval tables.
"""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..atomic import read_jsonl
from ..errors import DataError
from ..eval.config import VizConfig
from .report import Figure, Section, write_report

Log = Callable[[str], None]


def _safe_name(uid: str) -> str:
    """A file-name-safe version of a uid (uids may hold slashes or spaces)."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", uid)[:120] or "object"


def pick_objects(entries: Sequence[Mapping], n: int) -> list[Mapping]:
    """Up to ``n`` entries, taking one per category in turn (categories in order of first appearance), so
    every category shows up in a short grid."""
    by_cat: dict[str, list[Mapping]] = {}
    for e in entries:
        by_cat.setdefault(str(e.get("category", "?")), []).append(e)
    queues = list(by_cat.values())
    out: list[Mapping] = []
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


def _load_npz(path: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    if not path.is_file():
        return None, None
    try:
        with np.load(path, allow_pickle=False) as z:
            return (np.asarray(z["image"]) if "image" in z.files else None,
                    np.asarray(z["points"]) if "points" in z.files else None)
    except (OSError, ValueError, EOFError):
        return None, None


def visualize_split(run_dir: Path, split: str, cfg: VizConfig, *, name: str | None = None,
                    log: Log | None = None) -> Section:
    """Draw one split's pictures from sample set ``name`` (default: the newest); returns its section of the
    report (paths relative to ``RUN/viz``)."""
    from ..eval.evaluate import load_json, read_cloud_safe, sample_entries
    from . import curves
    from .grid import GridItem, render_grid, save_png
    from .turntable import save_turntable

    from ..rundir import RunDir
    from ..samplesets import LEGACY_NAME

    run_dir = Path(run_dir)
    rd = RunDir(run_dir)
    viz = run_dir / "viz"
    out = viz / split
    name = name or rd.newest_sample_set(split) or LEGACY_NAME
    samples_dir = rd.samples_dir(split, name)
    sample_index = load_json(samples_dir / "index.json", "sample index",
                             f"run `pdm sample --run {run_dir} --split {split} --name {name}` first")
    data_index = load_json(run_dir / "data" / "index.json", "data index",
                           f"run `pdm preprocess --run {run_dir}` first")
    data_by_uid = {str(e["uid"]): e for e in data_index.get("objects", []) if isinstance(e, Mapping) and "uid" in e}
    entries = sample_entries(sample_index)
    if not entries:
        raise DataError(f"sample index {samples_dir / 'index.json'} lists no samples; rerun `pdm sample`")
    eval_dir = rd.set_eval_files(split, name)
    scores = _read_per_object(eval_dir / "per_object.csv")
    metrics = json.loads((eval_dir / "metrics.json").read_text(encoding="utf-8")) \
        if (eval_dir / "metrics.json").is_file() else None
    summary = rd.eval_dir(split) / "metrics.json"
    others = (json.loads(summary.read_text(encoding="utf-8")).get("sets") or {}) if summary.is_file() else {}
    sec = Section(title=f"split {split} · samples {name}", metrics=metrics,
                  sets=others if len(others) > 1 else None,
                  note="" if metrics else f"not evaluated yet: run `pdm eval --run {run_dir} --split {split}`")

    items, clouds = [], []
    for e in pick_objects(entries, cfg.n_objects):
        uid = str(e["uid"])
        pred, problem = read_cloud_safe(samples_dir / str(e.get("file", f"{uid}.ply")))
        d = data_by_uid.get(uid)
        image, gt = _load_npz(run_dir / "data" / str(d.get("file", f"objects/{uid}.npz"))) if d else (None, None)
        s = scores.get(uid)
        label = f"{uid}  ·  {e.get('category', '?')}"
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
            curves.save(out / "cd_hist.png", curves.cd_histogram_png(by_cat, base_mean, title=f"CD per object, {split}"))
            sec.figures.append(Figure(f"{split}/cd_hist.png", "per-object CD; dashed: the mean-shape baseline"))
        except ValueError:  # every object failed: nothing to draw
            pass
    recs = read_jsonl(run_dir / split / "recon" / "metrics.jsonl")
    if recs:
        try:
            curves.save(out / "curves_recon.png", curves.training_curves_png(recs, title=f"recon {split}"))
            sec.figures.append(Figure(f"{split}/curves_recon.png", f"training curves, reconstruction model {split}"))
        except ValueError:
            pass
    return sec


def visualize_run(run_dir: Path, splits: Sequence[str], cfg: VizConfig, *, log: Log | None = None,
                  sets: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Draw every split in ``splits`` (the sample set ``sets[split]``, default the newest) and the prior's
    curves, then write ``RUN/viz/index.html``."""
    from . import curves

    run_dir = Path(run_dir)
    viz = run_dir / "viz"
    sections = [visualize_split(run_dir, s, cfg, name=(sets or {}).get(s), log=log) for s in splits]
    prior = read_jsonl(run_dir / "prior" / "metrics.jsonl")
    if prior:
        try:
            curves.save(viz / "curves_prior.png", curves.training_curves_png(prior, title="prior"))
            sections.append(Section("generative prior", [Figure("curves_prior.png", "training curves, prior")]))
        except ValueError:
            pass
    page = write_report(viz / "index.html", f"pdm run {run_dir.name}", sections)
    files = sorted(str(p.relative_to(viz)) for p in viz.rglob("*") if p.is_file())
    return {"index": str(page), "files": files}
