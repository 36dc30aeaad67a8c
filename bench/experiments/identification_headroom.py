"""How near must a reconstruction be to be identified? The identification headroom of a run's test objects.

``pdm eval``'s identification asks each object's own reconstruction to be nearer (CD) to its ground truth than
every other test object's reconstruction of its category. How near that is depends on the test set (how alike
its instances are) and on the *kind* of error, not only on its size. This script replaces every reconstruction
by the object's own ground truth, cut to the model's point count, degraded in one controlled way at growing
strength, and scores the result with the eval's own instance metrics (:mod:`pdmcli.eval.instance`):

* ``jitter``: Gaussian noise of std ``level`` x the object's RMS radius on every point (points off the surface,
  the instance's proportions kept);
* ``proportions``: each axis scaled by exp(``level`` z), z ~ N(0, 1) per object and axis (the right parts in
  the wrong proportions);
* ``toward-mean``: a share ``level`` of the points replaced by as many of the category's mean shape (the
  training medoid of the eval's mean-shape row) - a cloud that follows its category in part.

Two reference rows without a level: **nearest training shape** (each object "reconstructed" by the training
shape of its category nearest (CD) to its truth: the best a model that retrieves one of its training objects can
score) and, with ``--set``, **the model's nearest training shape** (the training shape nearest to the model's own
reconstruction: if it scores like the model, the model's cloud says no more about the object than which training
shape it resembles).

Each row prints the class-mean CD, identification and own/other; at the end, per family, the CD at which
identification crosses the model's own and 80 % (linear interpolation between rows), beside the model's own
sample set when ``--set`` names one. Reading: if an error of the family costs the model's CD and still
identifies 80 %, the model's error is not of that kind; the family whose curve passes through the model's
point is the kind of error the model makes.

    python -m bench.experiments.identification_headroom --run runs/demo/run --split 100pct --set ddim25-eta1-g2-dws
    python -m bench.experiments.identification_headroom --quick     # synthetic boxes, seconds (tests/test_bench.py)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np


#: the degradation families and their default strengths (0 = the cut ground truth itself)
LEVELS = {
    "jitter": (0.0, 0.04, 0.08, 0.10, 0.13, 0.16, 0.20, 0.25, 0.30),
    "proportions": (0.0, 0.04, 0.08, 0.10, 0.13, 0.16, 0.20, 0.25, 0.30, 0.40),
    "toward-mean": (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 0.9),
}


def degrade(points: np.ndarray, kind: str, level: float, rng: np.random.Generator,
            mean_shape: np.ndarray | None = None) -> np.ndarray:
    """``points`` (N, 3) degraded by ``kind`` at ``level`` (module docstring); (N, 3), float64.

    ``rng`` draws the noise (one generator per object, so an object's degradation is the same at every
    strength up to scale); ``mean_shape`` (M, 3) is needed by ``toward-mean``."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"degrade: points must be (N, 3), got {p.shape}")
    if kind == "jitter":
        radius = float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()))
        return p + level * radius * rng.standard_normal(p.shape)
    if kind == "proportions":
        c = p.mean(0)
        return c + (p - c) * np.exp(level * rng.standard_normal(3))
    if kind == "toward-mean":
        if mean_shape is None:
            raise ValueError("degrade: toward-mean needs the category's mean shape")
        k = int(round(level * len(p)))
        out = p.copy()
        if k:
            which = rng.permutation(len(p))[:k]
            m = np.asarray(mean_shape, dtype=np.float64)
            # the mean shape centred where the object is (the scorer centres both clouds anyway)
            pick = rng.permutation(len(m))[:k] if len(m) >= k else rng.integers(0, len(m), k)
            out[which] = m[pick] - m.mean(0) + p.mean(0)
        return out
    raise ValueError(f"degrade: unknown kind {kind!r}; choose from {', '.join(LEVELS)}")


def headroom(gts: Mapping[str, Sequence[np.ndarray]], kind: str, levels: Sequence[float], *, n_points: int,
             mean_shapes: Mapping[str, np.ndarray] | None = None, seed: int = 0) -> list[dict]:
    """One row per level: the class means of CD, identification and own/other when each object of ``gts``
    (category -> ground truths, each (M_i, 3)) is reconstructed by its own truth cut to ``n_points`` and
    degraded by ``kind`` at the level."""
    from pdmcli.eval.baseline import points_like
    from pdmcli.eval.instance import cross_cd, instance_scores

    rows = []
    for level in levels:
        per_cat = {}
        for ci, (cat, objs) in enumerate(sorted(gts.items())):
            preds = [degrade(points_like(g, n_points, seed=i), kind, level,
                             np.random.default_rng([seed, ci, i]),
                             None if mean_shapes is None else mean_shapes.get(cat))
                     for i, g in enumerate(objs)]
            per_cat[cat] = instance_scores(cross_cd(preds, list(objs)))
        rows.append(class_means(per_cat, kind=kind, level=float(level)))
    return rows


def class_means(per_cat: Mapping[str, object], **fields) -> dict:
    """One row: ``fields``, the eval's class means of ``per_cat`` (category ->
    :class:`pdmcli.eval.instance.InstanceScores`; :func:`pdmcli.eval.instance.summarize_instances`) and the
    identification per category."""
    from pdmcli.eval.instance import summarize_instances

    cm = summarize_instances(per_cat)["class_mean"]
    return {**fields, "cd": cm["own_cd"], "identification": cm["identification"], "own_other": cm["ratio"],
            "per_category": {c: round(s.identification, 4) for c, s in per_cat.items()}}


def nearest_training(gts: Mapping[str, Sequence[np.ndarray]], train: Mapping[str, Sequence[np.ndarray]], *,
                     n_points: int, queries: Mapping[str, Sequence[np.ndarray]] | None = None) -> dict:
    """The row of the nearest training shape as each object's reconstruction: per category the training shape
    (of ``train``, each (M_k, 3)) nearest (CD) to the object's truth, or to its entry in ``queries`` (the
    model's clouds) when given, cut to ``n_points``; scored against ``gts`` like :func:`headroom`'s rows."""
    from pdmcli.eval.baseline import points_like
    from pdmcli.eval.instance import cross_cd, instance_scores

    per_cat = {}
    for cat, objs in sorted(gts.items()):
        cut = [points_like(t, n_points, seed=k) for k, t in enumerate(train[cat])]
        if queries is None:
            near = cross_cd(cut, list(objs)).argmin(axis=1)              # (n_objects,) over training shapes
        else:
            near = cross_cd(list(queries[cat]), list(train[cat])).argmin(axis=0)
        per_cat[cat] = instance_scores(cross_cd([cut[k] for k in near], list(objs)))
    return class_means(per_cat, kind="nearest-training" if queries is None else "model-nearest-training",
                       level=None)


def cd_at_identification(rows: Sequence[dict], target: float) -> float | None:
    """The CD at which identification first falls to ``target`` along ``rows`` (in order of level), by linear
    interpolation between the two rows around it; None when it never gets there (or starts below it)."""
    for a, b in zip(rows, rows[1:]):
        ia, ib = a["identification"], b["identification"]
        if ia >= target > ib or (ia >= target and ib == target):
            t = (ia - target) / (ia - ib) if ia != ib else 1.0
            return float(a["cd"] + t * (b["cd"] - a["cd"]))
    return None


def load_run_objects(run: Path, split: str, set_name: str | None, max_objects: int):
    """(ground truths by category, the sample set's clouds by category or None, n_points, mean shapes by
    category, training shapes by category: every object the split's model trained on) for the first
    ``max_objects`` test objects per category in the set's order (the data index's test objects when no set
    is given)."""
    from pdmcli.config import resolve_config
    from pdmcli.eval.baseline import category_medoids, training_candidates
    from pdmcli.eval.evaluate import load_gt, load_json, objects_by_uid, read_cloud_safe
    from pdmcli.eval.instance import pick_objects
    from pdmcli.rundir import RunDir, parse_fraction
    from pdmcli.samplesets.index import read_sample_index

    rd = RunDir(run)
    cfg = resolve_config([], base=rd.saved_config() if rd.config_path.is_file() else None)
    index = load_json(rd.data.index_path, "data index", f"run `pdm preprocess --run {run}` first")
    by_uid = objects_by_uid(index)
    clouds: dict[str, list[np.ndarray]] | None = None
    if set_name:
        si = read_sample_index(rd.sample_index_path(split, set_name), fix="name an existing sample set")
        rows = {e.uid: e for e in si.rows}
        found = [(e.category or by_uid[e.uid]["category"], e.uid) for e in si.rows]
    else:
        found = [(e["category"], uid) for uid, e in by_uid.items() if e.get("split") == "test"]
    listed: dict[str, list[str]] = {}
    for cat, uid in found:
        listed.setdefault(cat, []).append(uid)
    # the eval's choice: the first max_objects per category, categories with fewer than two left out
    order = pick_objects(listed, max_objects)
    if set_name:
        clouds = {}
        for cat, uids in order.items():
            for uid in uids:
                pts, problem = read_cloud_safe(si.cloud_path(rows[uid]))
                if pts is None:
                    raise SystemExit(f"{si.cloud_path(rows[uid])}: {problem}")
                clouds.setdefault(cat, []).append(pts)

    def load_points(entry):
        pts, problem = load_gt(rd.data.path, entry)
        if pts is None:
            raise SystemExit(problem)
        return pts

    gts = {cat: [load_points(by_uid[uid]) for uid in uids] for cat, uids in order.items()}
    n_points = int(np.median([len(c) for cs in clouds.values() for c in cs])) if clouds else 512
    train = training_candidates(index, load_points, fraction=parse_fraction(split), max_shapes=10 ** 6)
    e = cfg.eval
    # the eval's mean shape: the medoid of the first baseline_max_shapes training shapes
    medoids = category_medoids(train, max_shapes=e.baseline_max_shapes, n_points=e.baseline_points,
                               center=e.center, backend=e.backend)
    return (gts, clouds, n_points, {c: m.points for c, m in medoids.items()},
            {c: [p for _, p in v] for c, v in train.items()})


def quick_objects(n_per_category: int = 6, n_points: int = 1024, seed: int = 0):
    """Synthetic ground truths: per category, boxes (surface points) whose sides differ by object."""
    rng = np.random.default_rng(seed)
    gts = {}
    for cat, base in (("box", np.array([1.0, 0.5, 0.3])), ("slab", np.array([1.0, 0.1, 0.8]))):
        objs = []
        for _ in range(n_per_category):
            sides = base * np.exp(0.3 * rng.standard_normal(3))
            u = rng.uniform(-0.5, 0.5, (n_points, 3))
            axis = rng.integers(0, 3, n_points)
            u[np.arange(n_points), axis] = np.sign(u[np.arange(n_points), axis]) * 0.5
            objs.append(u * sides)
        gts[cat] = objs
    means = {c: np.mean(np.stack(o), axis=0) for c, o in gts.items()}
    return gts, means


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path)
    ap.add_argument("--split", default="100pct")
    ap.add_argument("--set", dest="set_name", default=None, help="a sample set of the split: its own row")
    ap.add_argument("--max-objects", type=int, default=20, help="test objects per category (the eval's first)")
    ap.add_argument("--kinds", default=",".join(LEVELS))
    ap.add_argument("--quick", action="store_true", help="synthetic boxes instead of a run")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from bench._machine import describe
    from pdmcli.eval.instance import cross_cd, instance_scores

    print(describe())
    model = None
    if args.quick:
        gts, means = quick_objects()
        train, _ = quick_objects(seed=1)
        clouds, n_points = None, 256
    else:
        if args.run is None:
            ap.error("--run is required (or --quick)")
        gts, clouds, n_points, means, train = load_run_objects(args.run, args.split, args.set_name, args.max_objects)
        if clouds:
            model = class_means({c: instance_scores(cross_cd(clouds[c], gts[c])) for c in sorted(gts)},
                                kind="model", level=None)
    print(f"{sum(len(v) for v in gts.values())} objects ({', '.join(f'{c} {len(v)}' for c, v in sorted(gts.items()))}),"
          f" {n_points} points per reconstruction")
    if model:
        print(f"the model's set {args.set_name}: CD {model['cd']:.2f}, identified "
              f"{100 * model['identification']:.1f} %, own/other {model['own_other']:.2f}")
    kinds = [k.strip() for k in args.kinds.split(",") if k.strip()]
    unknown = [k for k in kinds if k not in LEVELS]
    if unknown:
        ap.error(f"--kinds: unknown {', '.join(unknown)}; choose from {', '.join(LEVELS)}")
    out = {"n_points": n_points, "model": model, "families": {}}
    print(f"{'family':12s} {'level':>6s} {'CD':>8s} {'ident':>7s} {'own/oth':>7s}  per category")
    for kind in kinds:
        rows = headroom(gts, kind, LEVELS[kind], n_points=n_points, mean_shapes=means)
        for r in rows:
            print(f"{kind:12s} {r['level']:6.3f} {r['cd']:8.2f} {100 * r['identification']:6.1f}% "
                  f"{r['own_other']:7.2f}  " + " ".join(f"{c} {100 * v:.0f}%" for c, v in r["per_category"].items()))
        at80 = cd_at_identification(rows, 0.8)
        at_model = cd_at_identification(rows, model["identification"]) if model else None
        out["families"][kind] = {"rows": rows, "cd_at_80": at80, "cd_at_model_identification": at_model}
        print(f"  {kind}: identification falls to 80 % at CD "
              f"{'-' if at80 is None else f'{at80:.2f}'}"
              + (f", to the model's {100 * model['identification']:.1f} % at CD "
                 f"{'-' if at_model is None else f'{at_model:.2f}'} (the model: {model['cd']:.2f})" if model else ""))
    refs = [nearest_training(gts, train, n_points=n_points)]
    if clouds:
        refs.append(nearest_training(gts, train, n_points=n_points, queries=clouds))
    for r in refs:
        print(f"{r['kind']:22s} CD {r['cd']:8.2f}  identified {100 * r['identification']:5.1f} %  own/other "
              f"{r['own_other']:.2f}  " + " ".join(f"{c} {100 * v:.0f}%" for c, v in r["per_category"].items()))
    out["references"] = refs
    if args.json:
        from pdmcli.atomic import write_json
        write_json(args.json, out)
    print(json.dumps({k: {"cd_at_80": v["cd_at_80"], "cd_at_model_identification": v["cd_at_model_identification"]}
                      for k, v in out["families"].items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
