"""Scoring the meshes of a sample set's clouds (``pdm eval --mesh``): what turning a cloud into a surface costs
or gains, in the clouds' own CD / F1.

:func:`evaluate_meshes` takes every cloud of one sample set (``RUN/<split>/samples/<NAME>/``, the rows of its
``index.json``) and, per object:

1. meshes it as it is (all its points) with :func:`pdmcli.geometry.meshing.mesh_from_cloud` and ``method``'s
   defaults (docs/meshing.md);
2. draws as many points on the mesh's surface as the object's ground truth has
   (:func:`~pdmcli.geometry.meshing.sample_mesh_surface`, area-weighted), seeded per object with
   :func:`mesh_seed` (``seed_for("eval-mesh", uid)``), so a rerun draws the same points;
3. scores those points against the ground truth with :func:`pdmcli.eval.metrics.score_object`, the function and
   settings (centring, threshold, cd_scale, min_points, backend) the clouds are scored with.

A cloud that cannot be meshed (``mesh_from_cloud``'s DataError: collinear or flat points, too few distinct
points, NaN, a method that made no triangles) is a failed row whose status is ``mesh: <reason>``; a missing or
unreadable sample or ground truth fails as in :func:`pdmcli.eval.evaluate.evaluate_samples`. Nothing aborts the
set but a missing open3d (the UserError of the first cloud meshed).

Resumable like the cloud scores: each row goes to the mesh evaluation's own ``scores.jsonl``
(:meth:`pdmcli.rundir.RunDir.mesh_eval_files`) as the kind ``model`` with the mesh's face count, watertightness and
meshing seconds, keyed by the metric settings and the method, and signed by the sample file's size and mtime (a
resampled cloud is meshed again).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..runstate import check_data_index
from ..atomic import write_json, write_text
from ..configtools import stable_hash
from ..data.records import seed_for
from ..errors import DataError, option
from ..samplesets.index import count_samples, read_sample_index
from .config import EvalConfig, metric_settings
from .evaluate import (ScoreCache, load_gt, load_json, metric_key, objects_by_uid,
                       read_cloud_safe, sample_object)
from .metrics import ObjectScore, cloud_problem, score_object
from .tables import mesh_table_md, mesh_vs_cloud_table, metrics_record, paper_table_rich, per_object_csv
from ..geometry.meshing import METHODS, mesh_from_cloud, sample_mesh_surface
from ..rundir import RunDir

Progress = Callable[[ObjectScore], None]

#: The first part of every object's surface-sampling seed (:func:`mesh_seed`).
SEED_TAG = "eval-mesh"


def mesh_seed(uid: str) -> int:
    """The seed of object ``uid``'s surface samples (the same for every method and run)."""
    return seed_for(SEED_TAG, uid)


@dataclass
class MeshEval:
    """Result of :func:`evaluate_meshes`. rows: one score per sample (failed rows with the reason); meshes: per
    meshed uid, ``{"faces", "vertices", "watertight", "seconds"}``; n_cached: rows reused from the cache."""

    method: str
    rows: list[ObjectScore]
    meshes: dict[str, dict[str, Any]] = field(default_factory=dict)
    n_cached: int = 0

    def summary(self) -> dict[str, Any]:
        """The ``mesh`` section of metrics.json: the method, how many clouds became meshes, how many of those
        are watertight, their mean face count and meshing seconds."""
        m = list(self.meshes.values())
        return {"method": self.method, "n_meshed": len(m), "n_watertight": sum(bool(x["watertight"]) for x in m),
                "faces_mean": float(np.mean([x["faces"] for x in m])) if m else None,
                "seconds_per_mesh": float(np.mean([x["seconds"] for x in m])) if m else None,
                "points": "as many as the ground truth", "seed": f"seed_for({SEED_TAG!r}, uid)"}


def cache_key(cfg: EvalConfig, method: str) -> str:
    """The score cache's key: the metric settings and the meshing method."""
    return stable_hash({"metrics": metric_key(cfg), "mesh": method, "seed": SEED_TAG})


def score_mesh_of_cloud(uid: str, category: str, pred: np.ndarray, gt: np.ndarray, cfg: EvalConfig,
                        method: str) -> tuple[ObjectScore, dict[str, Any] | None]:
    """(score, mesh facts) of one cloud ``pred (N, 3)`` meshed by ``method`` against ``gt (M, 3)``: its surface
    sampled with M points (seed :func:`mesh_seed`), scored as the clouds are. An unmeshable cloud: a failed row
    ``mesh: <reason>`` and None."""

    kw = dict(threshold=cfg.threshold, center=cfg.center, cd_scale=cfg.cd_scale, backend=cfg.backend,
              min_points=cfg.min_points)
    p_gt = cloud_problem(gt, min_points=cfg.min_points)
    if p_gt is not None:  # no point meshing what cannot be scored
        return score_object(uid, category, pred, gt, problem=f"ground truth: {p_gt}", **kw), None
    try:
        mesh = mesh_from_cloud(pred, method=method)
    except DataError as err:
        return score_object(uid, category, pred, gt, problem=f"mesh: {' '.join(str(err).split())[:200]}",
                            **kw), None
    points = sample_mesh_surface(mesh, len(gt), mesh_seed(uid))
    facts = {"faces": int(len(mesh.faces)), "vertices": int(len(mesh.vertices)), "watertight": bool(mesh.watertight),
             "seconds": round(float(mesh.seconds), 4)}
    return score_object(uid, category, points, gt, **kw), facts


def evaluate_meshes(run_dir: Path, split: str, cfg: EvalConfig, *, name: str, method: str,
                    progress: Progress | None = None) -> MeshEval:
    """Mesh, sample and score every cloud of sample set ``name`` of ``RUN/<split>`` (see the module doc).
    UserError when open3d is missing, DataError for a missing or empty sample index or data index."""

    if method not in METHODS:
        raise ValueError(f"evaluate_meshes: method must be one of {METHODS}, got {method!r}")
    run_dir = Path(run_dir)
    rd = RunDir(run_dir)
    sample_index = read_sample_index(rd.sample_index_path(split, name),
                                     fix=f"run `pdm sample --run {run_dir} --split {split} --name {name}` first")
    if not sample_index.rows:
        raise DataError(f"sample index {sample_index.path} lists no samples; rerun `pdm sample --run {run_dir} "
                        f"--split {split}`")
    data_index = check_data_index(
        load_json(rd.data.index_path, "data index", f"run `pdm preprocess --run {run_dir}` first"),
        rd.data.index_path, f"rerun `pdm preprocess --run {run_dir} --force`")
    data_by_uid = objects_by_uid(data_index)
    cache = ScoreCache.open(rd.mesh_eval_files(split, name, method).scores, cache_key(cfg, method))
    out = MeshEval(method, [])
    for entry in sample_index.rows:
        uid, data_entry, category, sample_path, sig, row = sample_object(entry, sample_index, data_by_uid, cache)
        facts = cache.records.get(("model", uid), {}).get("mesh") if row is not None else None
        if row is None:
            gt, problem = (None, f"uid {uid} not in {rd.data.index_path}") if data_entry is None else \
                load_gt(rd.data.path, data_entry)
            pred, p_pred = (None, f"sample {sample_path.name} missing") if sig is None else \
                read_cloud_safe(sample_path)
            problem = p_pred or problem
            if problem is None:
                row, facts = score_mesh_of_cloud(uid, category, pred, gt, cfg, method)
            else:
                row = score_object(uid, category, pred, gt, problem=problem)
            cache.put("model", row, sig, extra={"mesh": facts} if facts else None)
        else:
            out.n_cached += 1
        if facts:
            out.meshes[uid] = facts
        out.rows.append(row)
        if progress is not None:
            progress(row)
    return out


def write_mesh_scores(ctx: Any) -> dict[str, Any]:
    """The stage run of ``eval:<split>:<NAME>+mesh-<METHOD>`` (``ctx``: its StageContext, params split, name,
    mesh): the set's clouds meshed, sampled and scored (:func:`evaluate_meshes`) into ``RUN/<split>/eval/<NAME>+mesh-<METHOD>/``, next to the set's cloud
    scores (which ``pdm eval`` (``stages/eval.py``) computes first)."""
    split, name, method = ctx.params["split"], ctx.params["name"], ctx.params["mesh"]
    rd = ctx.run
    mesh_name = rd.mesh_eval_name(name, method)
    out = rd.mesh_eval_files(split, name, method)
    cloud = load_json(rd.eval_files(split, name).metrics, "metrics",
                      f"run `pdm eval --run {rd.path} --split {split} --name {name}` first")
    with ctx.ui.progress(f"eval {split} {mesh_name}", total=count_samples(rd.sample_index_path(split, name))) as bar:
        res = evaluate_meshes(rd.path, split, ctx.config.eval, name=name, method=method,
                              progress=lambda row: bar.advance(1, cd=row.cd, f1=row.f1))
    if not any(r.ok for r in res.rows):
        first = res.rows[0]
        raise DataError(f"no cloud of sample set {name} of {rd.path}/{split} could be meshed by {method} and "
                        f"scored (first: {first.uid}: {first.status}); try another {option('mesh_method')}")
    if res.n_cached:
        ctx.ui.info(f"eval {split} {mesh_name}: {res.n_cached} of {len(res.rows)} objects taken from the score "
                    "cache")
    metrics = metrics_record(res.rows, split=split, settings=metric_settings(ctx.config.eval),
                             extra={"set": name, "mesh": res.summary()})
    write_text(out.per_object, per_object_csv(res.rows))
    write_json(out.metrics, metrics)
    write_text(out.table, mesh_table_md(cloud, metrics, run_name=rd.path.name, split=split, cloud_name=name,
                                        mesh_name=mesh_name))
    ctx.ui.print(paper_table_rich(mesh_vs_cloud_table(cloud, metrics, split=split, cloud_name=name,
                                                      mesh_name=mesh_name),
                                  title=f"{rd.path.name} {split}: clouds vs {method} meshes, CD↓ (x1000) / F1↑"))
    for f in metrics["failed"][:10]:
        ctx.ui.warn(f"{f['uid']}: {f['status']}")
    if len(metrics["failed"]) > 10:
        ctx.ui.warn(f"... {len(metrics['failed']) - 10} more failed objects, see {out.per_object}")
    mean = metrics["class_mean"]
    return {"metrics": str(out.metrics), "cd": mean["cd"], "f1": mean["f1"], "n_failed": metrics["n_failed"],
            "method": method}
