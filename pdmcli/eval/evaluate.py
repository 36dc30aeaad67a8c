"""Scoring whole sets of clouds: a run's samples against its ground truth, or any two folders.

* :func:`evaluate_samples` scores one sample set, ``RUN/<split>/samples/<NAME>/<uid>.ply`` (listed in its
  ``index.json``, read by :mod:`pdmcli.samplesets.index`; paths from :class:`~pdmcli.rundir.RunDir`), against the
  ``points`` of the records ``RUN/data/objects/<uid>.npz`` (read by :mod:`pdmcli.data.records`). It is
  resumable: each object's score is appended to ``eval/<NAME>/scores.jsonl`` as soon as it is computed, keyed
  by the metric settings and the sample file's size and mtime, so a killed eval continues where it stopped and
  a resampled object is rescored. Until the first object of a set is scored, failed rows
  are held back, so an evaluation in which nothing could be scored leaves no file behind.
* :func:`evaluate_folders` scores two folders of ``.ply/.npy/.xyz/.npz`` clouds matched by file stem; the
  files present on one side only are listed, unreadable or unscorable clouds become failed rows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from ..runstate import check_data_index
from ..atomic import append_jsonl, read_jsonl
from ..configtools import stable_hash
from ..rundir import DataDir, RunDir, parse_fraction
from ..errors import DataError, UserError, option
from ..samplesets.index import SampleIndex, read_sample_index
from .config import EvalConfig
from .baseline import chance_score, points_like
from .metrics import ObjectScore, score_object
from ..data.records import RecordError, read_record

#: Cloud file types accepted by ``--pred/--gt`` (those :func:`pdmcli.geometry.pointcloud.read_cloud` reads).
CLOUD_SUFFIXES = (".ply", ".npy", ".xyz", ".npz")

Progress = Callable[[ObjectScore], None]


def metric_key(cfg: EvalConfig) -> str:
    """Hash of the settings that change a score (the NN backend does not)."""
    return stable_hash({"threshold": cfg.threshold, "center": cfg.center, "cd_scale": cfg.cd_scale,
                        "min_points": cfg.min_points})


# ------------------------------------------------------------------------------------------ reading inputs
def read_cloud_safe(path: Path) -> tuple[np.ndarray | None, str | None]:
    """(points (N,3), None), or (None, reason) for a missing, unreadable, empty or NaN cloud (the reader's
    one-line message, which names the file); never raises on a bad file."""
    from ..geometry.pointcloud import read_cloud

    try:
        return np.asarray(read_cloud(path)), None
    except (UserError, ValueError, OSError, KeyError, EOFError) as err:
        return None, " ".join(str(err).split())[:240]


def load_json(path: Path, what: str, fix: str) -> Any:
    if not path.is_file():
        raise DataError(f"{what} {path} not found; {fix}")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise DataError(f"{what} {path} is not valid JSON; {fix}") from None


def load_gt(data_dir: Path, entry: Mapping) -> tuple[np.ndarray | None, str | None]:
    """Ground-truth points of one data-index entry from its record, or (None, reason)."""

    path = DataDir(Path(data_dir)).entry_path(entry)
    try:
        return read_record(path, ("points",))["points"], None
    except RecordError as err:
        if err.missing:
            return None, f"ground truth {path.name} missing"
        return None, f"ground truth {path.name} unreadable: {' '.join(str(err).split())[:160]}"


def _signature(path: Path) -> list[int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return [int(st.st_size), int(st.st_mtime_ns)]


def objects_by_uid(data_index: Mapping) -> dict[str, Mapping]:
    """The objects of a data index (``RUN/data/index.json``, loaded) by uid; malformed entries are skipped."""
    return {str(e["uid"]): e for e in data_index.get("objects", []) if isinstance(e, Mapping) and "uid" in e}


def sample_object(entry: Any, sample_index: Any, data_by_uid: Mapping[str, Mapping], cache: "ScoreCache"):
    """What scoring one sampled object starts from: (uid, its data-index entry or None, category, the cloud's
    path, that file's signature, the cached model score for that signature or None)."""
    data_entry = data_by_uid.get(entry.uid)
    path = sample_index.cloud_path(entry)
    sig = _signature(path)
    return entry.uid, data_entry, entry_category(entry, data_entry), path, sig, cache.get("model", entry.uid, sig)


def entry_category(entry: Any, data_entry: Mapping | None) -> str:
    """A sample's category: its sample-index row's, else its data-index entry's, else ``"?"``."""
    if entry.category is not None:
        return entry.category
    return str(data_entry.get("category", "?")) if data_entry else "?"


# ------------------------------------------------------------------------------------------ run samples
@dataclass
class ScoreCache:
    """Append-only per-object score cache (``eval/scores.jsonl``); the last record of a (kind, uid) wins."""

    path: Path
    key: str
    records: dict[tuple[str, str], dict] = field(default_factory=dict)

    @staticmethod
    def open(path: Path, key: str) -> "ScoreCache":
        cache = ScoreCache(path, key)
        for rec in read_jsonl(path):
            if rec.get("key") == key and "uid" in rec:
                cache.records[(str(rec.get("kind", "model")), str(rec["uid"]))] = rec
        return cache

    def get(self, kind: str, uid: str, signature: Any) -> ObjectScore | None:
        rec = self.records.get((kind, uid))
        if rec is None or rec.get("signature") != signature:
            return None
        return ObjectScore.from_record(rec)

    held: list[dict] = field(default_factory=list)
    live: bool = False

    def put(self, kind: str, row: ObjectScore, signature: Any, extra: Mapping[str, Any] | None = None) -> None:
        """Cache ``row``; ``extra``: more JSON fields kept with it (e.g. a mesh's face count), read back from
        ``records``."""
        rec = {"key": self.key, "kind": kind, "signature": signature, **row.to_record(), **(extra or {})}
        self.records[(kind, row.uid)] = rec
        # Nothing is written before the first model row is scored: an evaluation of unscorable samples must
        # leave the run directory as it was (it is refused), and failed rows are cheap to recompute.
        self.live = self.live or (kind == "model" and row.ok) or self.path.is_file()
        if not self.live:
            self.held.append(rec)
            return
        for old in self.held:
            append_jsonl(self.path, old)
        self.held.clear()
        append_jsonl(self.path, rec)


@dataclass
class SplitEval:
    """Result of :func:`evaluate_samples`. rows: model scores; baseline_rows: the mean-shape baseline's
    (empty when disabled); sample_index: the set's ``index.json``; n_cached: rows reused."""

    rows: list[ObjectScore]
    baseline_rows: list[ObjectScore]
    sample_index: SampleIndex
    n_cached: int
    medoids: dict[str, str]
    chance_rows: list[ObjectScore] = field(default_factory=list)
    instance: dict | None = None           # the model's instance section (pdmcli.eval.instance), or None
    baseline_instance: dict | None = None  # the same for the mean-shape row


def evaluate_samples(run_dir: Path, split: str, cfg: EvalConfig, *, name: str | None = None,
                     progress: Progress | None = None) -> SplitEval:
    """Score every sample of the set ``name`` of ``RUN/<split>`` against ``RUN/data`` (resumable, see module
    doc). ``name`` None: the split's only set (a UserError when it has several)."""

    run_dir = Path(run_dir)
    rd = RunDir(run_dir)
    if name is None:
        sets = rd.sample_sets(split)
        if len(sets) > 1:
            raise UserError(f"{rd.samples_root(split)} holds several sample sets ({', '.join(sets)}); name one")
        if not sets:
            raise UserError(f"{rd.samples_root(split)} holds no sample set; run `pdm sample --run {run_dir} "
                            f"--split {split}` first")
        name = sets[0]
    data_dir = rd.data.path
    sample_index = read_sample_index(rd.sample_index_path(split, name),
                                     fix=f"run `pdm sample --run {run_dir} --split {split} --name {name}` first")
    data_index = check_data_index(
        load_json(rd.data.index_path, "data index", f"run `pdm preprocess --run {run_dir}` first"),
        rd.data.index_path, f"rerun `pdm preprocess --run {run_dir} --force`")
    data_by_uid = objects_by_uid(data_index)
    entries = sample_index.rows
    if not entries:
        raise DataError(f"sample index {sample_index.path} lists no samples; rerun `pdm sample --run "
                        f"{run_dir} --split {split}`")
    cache = ScoreCache.open(rd.eval_files(split, name).scores, metric_key(cfg))
    # The reference rows (mean shape, chance, between instances) depend on the split's data and the point count
    # only: scored once per split, shared by its sets (the demo's three sets per split scored them three times,
    # two thirds of its evaluation).
    refs = ScoreCache.open(rd.eval_files(split).reference_scores, metric_key(cfg))

    def put_reference(kind: str, row: ObjectScore, signature: Any) -> None:
        refs.live = refs.live or cache.live        # written once the set's own cache is (a refused set: nothing)
        refs.put(kind, row, signature)
    kw = dict(threshold=cfg.threshold, center=cfg.center, cd_scale=cfg.cd_scale, backend=cfg.backend,
              min_points=cfg.min_points)

    medoids = None
    chance_pool: list[tuple[str, np.ndarray]] = []
    if cfg.baseline:
        medoids, candidates = _baseline_medoids(data_dir, data_index, split, cfg)
        chance_pool = [item for cat in sorted(candidates) for item in candidates[cat]]
    chance_ids = stable_hash([uid for uid, _ in chance_pool])
    # The reference shapes cut to a point count, once per count (every object of a split usually shares one).
    cut: dict[int | None, tuple[dict[str, np.ndarray], list[np.ndarray]]] = {}

    def reference_shapes(n: int | None) -> tuple[dict[str, np.ndarray], list[np.ndarray]]:
        if n not in cut:
            cut[n] = ({c: points_like(m.points, n) for c, m in (medoids or {}).items()},
                      [points_like(p, n) for _, p in chance_pool])
        return cut[n]

    rows: list[ObjectScore] = []
    base_rows: list[ObjectScore] = []
    chance_rows: list[ObjectScore] = []
    n_cached = 0
    for entry in entries:
        uid, data_entry, category, sample_path, sig, row = sample_object(entry, sample_index, data_by_uid, cache)
        gt: np.ndarray | None = None
        gt_problem = None
        if row is None:
            if data_entry is None:
                gt_problem = f"uid {uid} not in {rd.data.index_path}"
            else:
                gt, gt_problem = load_gt(data_dir, data_entry)
            pred, problem = (None, f"sample {sample_path.name} missing") if sig is None else read_cloud_safe(sample_path)
            row = score_object(uid, category, pred, gt, problem=problem or gt_problem, **kw)
            cache.put("model", row, sig)
        else:
            n_cached += 1
        rows.append(row)
        if progress is not None:
            progress(row)
        if medoids is not None:
            # The reference rows predict as many points as the model did for this object (see baseline.py).
            n_pts = row.n_pred or None
            med = medoids.get(category)
            bsig = [med.uid, n_pts] if med is not None else None
            brow = refs.get("baseline", uid, bsig)
            csig = [chance_ids, n_pts]
            crow = refs.get("chance", uid, csig)
            if brow is None or crow is None:
                if gt is None and gt_problem is None:
                    gt, gt_problem = (load_gt(data_dir, data_entry) if data_entry is not None
                                      else (None, f"uid {uid} not in the data index"))
            if brow is None:
                problem = gt_problem or (None if med is not None else f"no training shapes of {category}")
                brow = score_object(uid, category, reference_shapes(n_pts)[0].get(category), gt, problem=problem,
                                    **kw)
                put_reference("baseline", brow, bsig)
            if crow is None:
                crow = (score_object(uid, category, None, None, problem=gt_problem) if gt_problem else
                        chance_score(uid, category, reference_shapes(n_pts)[1], gt, **kw))
                put_reference("chance", crow, csig)
            base_rows.append(brow)
            chance_rows.append(crow)
    instance = baseline_instance = None
    if cfg.instance:
        instance, baseline_instance = _instance_sections(
            rows, {e.uid: sample_index.cloud_path(e) for e in entries}, data_by_uid, data_dir, cfg,
            {c: m.points for c, m in (medoids or {}).items()}, refs, put_reference)
    return SplitEval(rows, base_rows, sample_index, n_cached,
                     {c: m.uid for c, m in (medoids or {}).items()}, chance_rows, instance, baseline_instance)


def _instance_sections(rows: list[ObjectScore], clouds: Mapping[str, Path], data_by_uid: Mapping[str, Mapping],
                       data_dir: Path, cfg: EvalConfig, medoids: Mapping[str, np.ndarray], refs: ScoreCache,
                       put_reference: Callable[[str, ObjectScore, Any], None]):
    """The ``instance`` sections (:mod:`pdmcli.eval.instance`) of the model's clouds and of the mean shape,
    over the first ``cfg.instance_max_objects`` scored objects of each category (both None when no category
    has two). The between-instances and nearest-instance CDs cut each ground truth to the model's point count,
    as the reference rows are cut; they are kept in the split's reference cache ``refs`` (kinds ``between``
    and ``nearest``, one row per category whose ``cd`` is the value), keyed by the objects and the point
    count."""
    from .instance import between_instances, cross_cd, instance_scores, pick_objects, summarize_instances

    ok: dict[str, list[ObjectScore]] = {}
    for r in rows:
        if r.ok:
            ok.setdefault(r.category, []).append(r)
    picked = pick_objects({c: [r.uid for r in rs] for c, rs in ok.items()}, cfg.instance_max_objects)
    if not picked:
        return None, None
    n_pred = {r.uid: r.n_pred for rs in ok.values() for r in rs}
    kw = dict(center=cfg.center, cd_scale=cfg.cd_scale)
    model, base, between, nearest = {}, {}, {}, {}
    for cat, uids in picked.items():
        preds, gts = [], []
        for uid in uids:
            pred, _ = read_cloud_safe(clouds[uid])
            gt, _ = load_gt(data_dir, data_by_uid[uid])
            preds.append(pred)
            gts.append(gt)
        model[cat] = instance_scores(cross_cd(preds, gts, **kw))
        n = int(np.median([n_pred[u] for u in uids])) or None
        bsig = [stable_hash(uids), n]
        cached, near = refs.get("between", cat, bsig), refs.get("nearest", cat, bsig)
        if cached is None or near is None:
            dist = between_instances(gts, n, **kw)
            cached = ObjectScore(uid=cat, category=cat, cd=dist.mean)
            near = ObjectScore(uid=cat, category=cat, cd=dist.nearest)
            put_reference("between", cached, bsig)
            put_reference("nearest", near, bsig)
        between[cat], nearest[cat] = cached.cd, near.cd
        if cat in medoids:
            same = points_like(medoids[cat], n)
            # one prediction for every object: one column, repeated
            base[cat] = instance_scores(np.repeat(cross_cd([same], gts, **kw), len(gts), axis=1))
    return (summarize_instances(model, between, nearest),
            summarize_instances(base, between, nearest) if base else None)


def _baseline_medoids(data_dir: Path, data_index: Mapping, split: str, cfg: EvalConfig):
    from .baseline import category_medoids, training_candidates

    def load_points(entry: Mapping) -> np.ndarray:
        pts, problem = load_gt(data_dir, entry)
        if pts is None:
            raise DataError(f"{problem}; rerun `pdm preprocess` to rebuild {data_dir}")
        return pts

    cands = training_candidates(data_index, load_points, fraction=parse_fraction(split),
                                max_shapes=cfg.baseline_max_shapes)
    medoids = category_medoids(cands, max_shapes=cfg.baseline_max_shapes, n_points=cfg.baseline_points,
                               center=cfg.center, backend=cfg.backend)
    return medoids, cands


# ------------------------------------------------------------------------------------------ two folders
@dataclass
class FolderEval:
    """Result of :func:`evaluate_folders`: rows for the matched stems; stems found on one side only."""

    rows: list[ObjectScore]
    only_pred: list[str]
    only_gt: list[str]


def _cloud_files(folder: Path, what: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise UserError(f"--{what} {folder} is not a directory; pass a folder of {'/'.join(CLOUD_SUFFIXES)} files")
    out: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in CLOUD_SUFFIXES:
            if p.stem in out:
                raise UserError(f"--{what} {folder} holds two clouds named {p.stem} ({out[p.stem].name}, {p.name}); "
                                "keep one per name")
            out[p.stem] = p
    return out


def evaluate_folders(pred_dir: Path, gt_dir: Path, cfg: EvalConfig, *,
                     progress: Progress | None = None) -> FolderEval:
    """Score ``pred_dir/<name>.*`` against ``gt_dir/<name>.*`` for every name present in both (the suffixes
    may differ). Folders carry no categories: every row gets category ``"all"``."""
    preds = _cloud_files(Path(pred_dir), "pred")
    gts = _cloud_files(Path(gt_dir), "gt")
    common = sorted(set(preds) & set(gts))
    if not common:
        raise UserError(f"{option('pred')} {pred_dir} and {option('gt')} {gt_dir} share no file names; name each "
                        "prediction like its ground truth (e.g. chair_001.ply and chair_001.npy)")
    kw = dict(threshold=cfg.threshold, center=cfg.center, cd_scale=cfg.cd_scale, backend=cfg.backend,
              min_points=cfg.min_points)
    rows = []
    for stem in common:
        pred, p1 = read_cloud_safe(preds[stem])
        gt, p2 = read_cloud_safe(gts[stem])
        row = score_object(stem, "all", pred, gt, problem=(f"prediction: {p1}" if p1 else None)
                           or (f"ground truth: {p2}" if p2 else None), **kw)
        rows.append(row)
        if progress is not None:
            progress(row)
    return FolderEval(rows, sorted(set(preds) - set(gts)), sorted(set(gts) - set(preds)))


def iter_splits(run_dir: Path) -> Iterable[str]:
    """Splits of a run that have at least one sample set, sorted by fraction."""

    found = []
    for name in RunDir(run_dir).splits_with_samples():
        try:
            found.append((parse_fraction(name), name))
        except UserError:
            continue
    return [name for _, name in sorted(found)]
