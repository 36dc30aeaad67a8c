"""pdmcli.eval: metrics against hand-computed values, tables, efficiency report, folder and run evaluation."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from pdmcli.eval.baseline import category_medoids, medoid_index, training_candidates
from pdmcli.eval.config import EvalConfig
from pdmcli.eval.efficiency import (CPU_PEAK_RSS, ParameterCounts, efficiency_report, efficiency_table_md,
                                    parameter_counts, track_peak_memory)
from pdmcli.eval.metrics import (ObjectScore, cloud_problem, score_clouds, score_clouds_naive, score_object,
                                 summarize)
from pdmcli.eval.tables import (BASELINE_NAME, category_table_md, metrics_record, paper_table, paper_table_md,
                                per_object_csv, split_table_md)

from builders.eval_run import invoke_eval, make_run


# ------------------------------------------------------------------------------------------ metrics by hand
def test_two_point_clouds_by_hand_centered():
    # pred centred: (+-0.5, 0, 0); gt centred: (0, +-0.5, 0). Every NN squared distance is 0.25 + 0.25 = 0.5.
    pred = np.array([[0.0, 0, 0], [1, 0, 0]])
    gt = np.array([[3.0, 0, 0], [3, 1, 0]])
    s = score_clouds(pred, gt)
    assert s.cd == pytest.approx(1000 * (0.5 + 0.5))
    assert s.f1 == 0.0 and s.precision == 0.0 and s.recall == 0.0
    # The threshold is strict and applies to the squared distance: 0.5 is not < 0.5, but < 0.51.
    assert score_clouds(pred, gt, threshold=0.5).f1 == 0.0
    assert score_clouds(pred, gt, threshold=0.51).f1 == 1.0


def test_uncentered_by_hand_and_f1_formula():
    pred = np.array([[0.0, 0, 0], [1, 0, 0]])
    gt = np.array([[0.0, 0, 0], [0, 1, 0]])
    s = score_clouds(pred, gt, center=False)
    # pred->gt: 0 and 1 (mean 0.5); gt->pred: 0 and 1 (mean 0.5)
    assert s.cd == pytest.approx(1000.0)
    assert (s.precision, s.recall, s.f1) == (0.5, 0.5, 0.5)
    # Different sizes: one point vs two at +-0.1 -> all squared distances 0.01; CD = 1000 * 0.02 = 20.
    s2 = score_clouds(np.zeros((1, 3)), np.array([[0.1, 0, 0], [-0.1, 0, 0]]), center=False, threshold=0.02)
    assert s2.cd == pytest.approx(20.0)
    assert s2.f1 == pytest.approx(1.0)
    # Precision 1, recall 0.5 -> F = 2 * 0.5 / 1.5.
    s3 = score_clouds(np.zeros((1, 3)), np.array([[0.0, 0, 0], [1, 0, 0]]), center=False)
    assert (s3.precision, s3.recall) == (1.0, 0.5)
    assert s3.f1 == pytest.approx(2 / 3)


def test_self_is_zero_and_translation_invariance():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 3))
    s = score_clouds(x, x)
    assert s.cd == 0.0 and s.f1 == 1.0
    y = rng.normal(size=(250, 3)) * 0.3
    moved = score_clouds(x + np.array([5.0, -2.0, 1.0]), y)
    base = score_clouds(x, y)
    assert moved.cd == pytest.approx(base.cd, rel=1e-9) and moved.f1 == base.f1
    # Without centring the translation does change the score (so the test above is not vacuous).
    assert score_clouds(x + 5.0, y, center=False).cd > 10 * base.cd


@pytest.mark.parametrize("backend", ["kdtree", "torch"])
def test_fast_matches_naive(backend):
    rng = np.random.default_rng(1)
    pred, gt = rng.normal(size=(200, 3)) * 0.2, rng.normal(size=(180, 3)) * 0.2 + 0.05
    fast = score_clouds(pred, gt, backend=backend)
    slow = score_clouds_naive(pred, gt)
    assert fast.cd == pytest.approx(slow.cd, rel=1e-5)
    assert fast.f1 == pytest.approx(slow.f1, abs=1e-9)


def test_problems_are_reported_not_raised():
    good = np.zeros((10, 3))
    nan = good.copy()
    nan[3, 1] = np.nan
    assert "1 of 10 points are NaN/inf" in cloud_problem(nan)
    assert "expected (N, 3)" in cloud_problem(np.zeros((5, 2)))
    assert "fewer than min_points=20" in cloud_problem(good, min_points=20)
    assert cloud_problem(good) is None
    row = score_object("a", "chair", nan, good)
    assert not row.ok and row.status.startswith("prediction:") and math.isnan(row.cd)
    row = score_object("b", "chair", good, None)
    assert row.status == "ground truth missing"
    row = score_object("c", "chair", np.zeros((0, 3)), good)
    assert "fewer than min_points=1" in row.status
    with pytest.raises(ValueError):
        score_clouds(nan, good)


def test_summary_per_category_and_failed_excluded():
    rows = [ObjectScore("a", "chair", cd=10.0, f1=0.5, precision=0.5, recall=0.5),
            ObjectScore("b", "chair", cd=30.0, f1=0.7, precision=0.7, recall=0.7),
            ObjectScore("c", "car", cd=100.0, f1=0.1, precision=0.1, recall=0.1),
            ObjectScore("d", "car", status="prediction missing")]
    s = summarize(rows)
    assert s.per_category["chair"].cd == pytest.approx(20.0)
    assert s.per_category["car"].n == 1 and s.per_category["car"].n_failed == 1
    assert s.overall.cd == pytest.approx(140 / 3)  # object-weighted
    assert s.class_mean.cd == pytest.approx(60.0)  # mean of category means
    assert s.class_mean.f1 == pytest.approx((0.6 + 0.1) / 2)


# ------------------------------------------------------------------------------------------ baseline
def test_medoid_is_the_central_shape():
    d = np.array([[0, 1, 4], [1, 0, 1], [4, 1, 0]], float)
    assert medoid_index(d) == 1
    rng = np.random.default_rng(2)
    base = rng.normal(size=(64, 3))
    # Three shapes along a line of scales: the middle one is closest to both others.
    cands = {"chair": [("s0", base * 0.5), ("s1", base * 1.0), ("s2", base * 1.5)],
             "car": [("only", base)]}
    med = category_medoids(cands, n_points=32)
    assert med["chair"].uid == "s1" and med["chair"].n_candidates == 3
    assert med["chair"].points.shape == (64, 3)  # scored with all points, chosen on a subsample
    assert med["car"].uid == "only"


def test_training_candidates_respect_fraction_and_views():
    objs = [{"uid": f"c{i}", "category": "chair", "split": "train", "order": i, "source_id": f"s{i // 2}"}
            for i in range(10)] + [{"uid": "t0", "category": "chair", "split": "test", "order": 0}]
    got = training_candidates({"objects": objs}, lambda e: np.zeros((4, 3)), fraction=0.5, max_shapes=10)
    # first 5 train entries by order (c0..c4), views of one source once: c0, c2, c4
    assert [u for u, _ in got["chair"]] == ["c0", "c2", "c4"]
    # What pdm preprocess writes for data.views=train-all: eight views of each object, each with its own
    # source_id (.../<object>/<view>) and the shared `object`: one candidate per object, not per view
    # (the medoid of 16 "shapes" had been chosen among 2 objects).
    objs = [{"uid": f"o{i}_{v:02d}", "category": "car", "split": "train", "order": i, "object": f"o{i}",
             "source_id": f"ShapeNetRendering/02958343/o{i}/{v:02d}", "view": v} for i in range(5) for v in range(8)]
    got = training_candidates({"objects": objs}, lambda e: np.zeros((4, 3)), fraction=1.0, max_shapes=3)
    assert [u for u, _ in got["car"]] == ["o0_00", "o1_00", "o2_00"]
    # Exactly the split's training subset: 10pct of 24 objects is ceil(2.4) = 3 objects, as the model trains on.
    from pdmcli.data.dataset import select_rows
    objs = [{"uid": f"o{i}", "category": "car", "split": "train", "order": i} for i in range(24)]
    got = training_candidates({"objects": objs}, lambda e: np.zeros((4, 3)), fraction=0.1, max_shapes=10)
    trained = [r["uid"] for r in select_rows({"objects": objs}, "train", 0.1, None)]
    assert [u for u, _ in got["car"]] == trained == ["o0", "o1", "o2"]


# ------------------------------------------------------------------------------------------ tables
def _rows():
    return [ObjectScore("a|1", "chair", cd=10.0, f1=0.5, precision=0.5, recall=0.5, n_pred=4, n_gt=4),
            ObjectScore("b", "car", cd=30.0, f1=0.25, precision=0.25, recall=0.25, n_pred=4, n_gt=4),
            ObjectScore("c", "car", n_pred=4, n_gt=4, status="prediction: 2 of 4 points are NaN/inf")]


def test_per_object_csv_and_metrics_record():
    rows = _rows()
    base = [ObjectScore("a|1", "chair", cd=50.0, f1=0.1, precision=0.1, recall=0.1),
            ObjectScore("b", "car", cd=60.0, f1=0.2, precision=0.2, recall=0.2),
            ObjectScore("c", "car", cd=70.0, f1=0.3, precision=0.3, recall=0.3)]
    text = per_object_csv(rows, base)
    parsed = list(csv.DictReader(io.StringIO(text)))
    assert [r["uid"] for r in parsed] == ["a|1", "b", "c"]
    assert float(parsed[0]["cd"]) == 10.0 and float(parsed[0]["baseline_cd"]) == 50.0
    assert parsed[2]["cd"] == "" and "NaN" in parsed[2]["status"]
    rec = metrics_record(rows, split="10pct", settings={"threshold": 0.01}, baseline_rows=base,
                         medoids={"car": "m1"})
    json.dumps(rec, allow_nan=False)  # no NaN leaks into metrics.json
    assert rec["n_objects"] == 3 and rec["n_scored"] == 2 and rec["n_failed"] == 1
    assert rec["failed"][0]["uid"] == "c"
    assert rec["per_category"]["car"]["cd"] == 30.0
    assert rec["baseline"]["per_category"]["car"]["cd"] == pytest.approx(65.0)
    md = category_table_md(rec)
    assert "a\\|1" not in md  # uids are not in the category table
    assert "| car | 1 | 1 | 30.00 | 0.250 |" in md
    full = split_table_md(rec, run_name="run|x")
    assert "run\\|x" in full and "`c` (car)" in full


def test_paper_table_layout_side_by_side():
    a10 = metrics_record(_rows()[:2], split="10pct", settings={}, baseline_rows=_rows()[:2])
    a50 = metrics_record(_rows()[:1], split="50pct", settings={})
    b10 = metrics_record(_rows()[1:2], split="10pct", settings={})
    t = paper_table([("A", {"10pct": a10, "50pct": a50}), ("B", {"10pct": b10})])
    assert t.columns == [("car", "10pct"), ("car", "50pct"), ("chair", "10pct"), ("chair", "50pct"),
                         ("mean", "10pct"), ("mean", "50pct")]
    assert [name for name, _ in t.rows] == ["A", "B", BASELINE_NAME]
    md = paper_table_md(t)
    lines = md.strip().splitlines()
    assert lines[0].startswith("| method | car 10% CD↓ | car 10% F1↑ | car 50% CD↓")
    row_a = lines[2].split(" | ")
    assert row_a[1] == "30.00" and row_a[2] == "0.250"  # car 10%
    assert row_a[3] == "–"  # A has no car object at 50 %
    assert "20.00" in lines[2]  # mean of categories at 10 %: (10 + 30) / 2
    row_b = lines[3].split(" | ")
    assert row_b[5] == "–"  # B has no chair


# ------------------------------------------------------------------------------------------ efficiency
def test_efficiency_report_fields():
    torch = pytest.importorskip("torch")

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.head = torch.nn.Linear(3, 4)  # 16
            self.encoder = torch.nn.Linear(2, 2)  # 6
            self.tied = self.head  # shared: counted once

    counts = parameter_counts(Net())
    assert counts == ParameterCounts(22, 6) and counts.without_encoder == 16
    index = {"device": "CPU test", "dws": True, "batch_size": 1, "peak_memory_bytes": 2 * 1024 ** 3, "memory_kind": CPU_PEAK_RSS,
             "objects": [{"uid": "a", "seconds": 9.0, "nfe": 1016, "steps": 1000, "sampler": "ddpm"},
                         {"uid": "b", "seconds": 1.0, "nfe": 1016, "steps": 1000, "sampler": "ddpm"},
                         {"uid": "c", "seconds": 3.0, "nfe": 1000, "steps": 1000, "sampler": "ddpm"}]}
    rep = efficiency_report(index, ParameterCounts(56_340_000, 21_000_000))
    assert rep.seconds_per_sample == pytest.approx(2.0)  # the warm-up sample (9 s) is dropped
    assert rep.n_timed == 2
    assert rep.nfe_per_sample == pytest.approx(1010.6666, rel=1e-4)
    assert rep.parameters_m == pytest.approx(56.34) and rep.parameters_m_without_encoder == pytest.approx(35.34)
    assert rep.peak_memory_gb == pytest.approx(2.0) and rep.sampler == "ddpm + DWS" and rep.steps == 1000
    rec = rep.to_record()
    json.dumps(rec, allow_nan=False)
    md = efficiency_table_md(rec)
    assert "| parameters (M) | 56.34 | 56.34 |" in md and "CPU memory, peak RSS (GB)" in md
    assert "runtime per sample, batch 1 (s) | 2.000 |" in md and rep.batch_size == 1
    empty = efficiency_report({"objects": [{"uid": "a"}]})  # the minimal index (a bare list is not one)
    assert empty.seconds_per_sample is None and empty.parameters_m is None and empty.n_timed == 0


def test_cpu_peak_memory_at_least_current_rss():
    status = Path("/proc/self/status")
    if not status.exists():
        pytest.skip("needs /proc")
    with track_peak_memory("cpu") as mem:
        block = np.ones(8 * 1024 * 1024)  # 64 MiB, touched
        rss_kib = next(int(line.split()[1]) for line in status.read_text().splitlines() if line.startswith("VmRSS"))
        del block
    assert mem.kind == CPU_PEAK_RSS
    # The kernel's high-water mark trails the resident size by a few pages (per-thread RSS counters): 1 MiB slack.
    assert mem.bytes >= rss_kib * 1024 - (1 << 20)
    assert rss_kib * 1024 >= 64 * 1024 * 1024


# ------------------------------------------------------------------------------------------ config
def test_eval_config_checks():
    assert EvalConfig().threshold == 0.01 and EvalConfig().center is True and EvalConfig().cd_scale == 1000
    with pytest.raises(ValueError):
        EvalConfig(threshold=0)
    with pytest.raises(ValueError):
        EvalConfig(min_points=0)


# ------------------------------------------------------------------------------------------ fake run / folders
def test_evaluate_samples_matches_direct_scores(tmp_path):
    from pdmcli.eval.evaluate import evaluate_samples
    from pdmcli.geometry.pointcloud import read_cloud

    run = make_run(tmp_path)
    res = evaluate_samples(run, "10pct", EvalConfig(baseline_max_shapes=4, baseline_points=64))
    assert len(res.rows) == 6 and all(r.ok for r in res.rows) and res.n_cached == 0
    for r in res.rows:
        pred = read_cloud(run / "10pct" / "samples" / "default" / f"{r.uid}.ply")
        gt = np.load(run / "data" / "objects" / f"{r.uid}.npz")["points"]
        assert r.cd == pytest.approx(score_clouds_naive(pred, gt).cd, rel=1e-6)
    # The baseline predicts one training shape per category: worse than a 2 %-noise reconstruction.
    assert set(res.medoids) == {"car", "chair"} and all("_train_" in u for u in res.medoids.values())
    assert len(res.baseline_rows) == 6
    assert np.mean([b.cd for b in res.baseline_rows]) > 3 * np.mean([r.cd for r in res.rows])


def test_reference_rows_use_the_samples_point_count_and_chance_is_the_candidate_mean(tmp_path):
    from pdmcli.eval.baseline import points_like
    from pdmcli.eval.evaluate import evaluate_samples
    from pdmcli.geometry.pointcloud import read_cloud, write_ply

    run = make_run(tmp_path)
    for ply in (run / "10pct" / "samples" / "default").glob("*.ply"):      # the model predicts a third of the points
        pts = read_cloud(ply)
        write_ply(ply, pts[: len(pts) // 3])
    res = evaluate_samples(run, "10pct", EvalConfig(baseline_max_shapes=4, baseline_points=64))
    n_model = {r.uid: r.n_pred for r in res.rows}
    assert all(b.n_pred == n_model[b.uid] < b.n_gt for b in res.baseline_rows)
    # Chance by brute force: every training shape of every category (the 10pct candidates: 1 per category,
    # order 0), cut to the sample's size, scored against the ground truth, averaged.
    pool = [np.load(run / "data" / "objects" / f"{c}_train_0.npz")["points"] for c in ("car", "chair")]
    for row in res.chance_rows:
        gt = np.load(run / "data" / "objects" / f"{row.uid}.npz")["points"]
        want = np.mean([score_clouds_naive(points_like(p, n_model[row.uid]), gt).cd for p in pool])
        assert row.cd == pytest.approx(want, rel=1e-6) and row.n_pred == n_model[row.uid]
    # Knowing the category helps: the medoid of one's own category beats the cross-category mean.
    assert np.mean([c.cd for c in res.chance_rows]) > np.mean([b.cd for b in res.baseline_rows])
    # The chance row is cached like the others, and reaches metrics.json and the paper table.
    again = evaluate_samples(run, "10pct", EvalConfig(baseline_max_shapes=4, baseline_points=64))
    assert [c.cd for c in again.chance_rows] == [c.cd for c in res.chance_rows]
    rec = metrics_record(res.rows, split="10pct", settings={}, baseline_rows=res.baseline_rows,
                         chance_rows=res.chance_rows)
    names = [name for name, _ in paper_table([("run", {"10pct": rec})]).rows]
    assert names == ["run", "mean shape (train medoid)", "chance (random train shape)"]


def test_the_sets_of_a_split_share_its_reference_rows(tmp_path, monkeypatch):
    """Two sample sets of one split: the second takes the mean-shape, chance and between-instances scores
    from the split's reference cache (none recomputed) and gets exactly what it gets evaluated alone."""
    import shutil

    import pdmcli.eval.evaluate as evaluate
    import pdmcli.eval.instance as instance

    run = make_run(tmp_path / "shared")
    samples = run / "10pct" / "samples"
    for name in ("a", "b"):
        shutil.copytree(samples / "default", samples / name)
    shutil.rmtree(samples / "default")
    (samples / "b" / "car_test_0.ply").write_bytes((samples / "b" / "car_test_1.ply").read_bytes())  # b differs
    alone_run = tmp_path / "alone" / "run"
    shutil.copytree(run, alone_run)
    cfg = EvalConfig(baseline_max_shapes=4, baseline_points=64)
    alone = evaluate.evaluate_samples(alone_run, "10pct", cfg, name="b")
    evaluate.evaluate_samples(run, "10pct", cfg, name="a")
    assert (run / "10pct" / "eval" / "reference-scores.jsonl").is_file()
    calls = []
    real_chance, real_between = evaluate.chance_score, instance.between_instances
    monkeypatch.setattr(evaluate, "chance_score", lambda *a, **k: calls.append("chance") or real_chance(*a, **k))
    monkeypatch.setattr(instance, "between_instances",
                        lambda *a, **k: calls.append("between") or real_between(*a, **k))
    shared = evaluate.evaluate_samples(run, "10pct", cfg, name="b")
    assert calls == []
    assert [r.cd for r in shared.rows] == [r.cd for r in alone.rows]
    assert shared.rows[0].cd != evaluate.evaluate_samples(run, "10pct", cfg, name="a").rows[0].cd
    for got, want in ((shared.baseline_rows, alone.baseline_rows), (shared.chance_rows, alone.chance_rows)):
        assert [(r.uid, r.cd, r.f1, r.n_pred) for r in got] == [(r.uid, r.cd, r.f1, r.n_pred) for r in want]
    assert shared.instance == alone.instance and shared.baseline_instance == alone.baseline_instance
    assert shared.instance is not None


def test_evaluate_samples_resumes_and_rescores_changed_files(tmp_path):
    from pdmcli.eval.evaluate import evaluate_samples
    from pdmcli.geometry.pointcloud import write_ply

    run = make_run(tmp_path)
    cfg = EvalConfig(baseline=False)
    seen = []

    def die_after_two(row):
        seen.append(row.uid)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        evaluate_samples(run, "10pct", cfg, progress=die_after_two)
    again = evaluate_samples(run, "10pct", cfg)
    assert again.n_cached == 2
    full = evaluate_samples(run, "10pct", cfg)
    assert full.n_cached == 6
    assert [r.cd for r in full.rows] == [r.cd for r in again.rows]
    # A resampled object is rescored (the cache is keyed by the file's size and mtime) ...
    write_ply(run / "10pct" / "samples" / "default" / "car_test_0.ply", np.full((10, 3), np.nan, np.float32))
    third = evaluate_samples(run, "10pct", cfg)
    assert third.n_cached == 5
    bad = next(r for r in third.rows if r.uid == "car_test_0")
    assert not bad.ok and "NaN" in bad.status
    # ... and another metric setting is not served from the cache.
    assert evaluate_samples(run, "10pct", EvalConfig(baseline=False, threshold=0.02)).n_cached == 0


def test_evaluate_samples_reports_missing_sample(tmp_path):
    from pdmcli.eval.evaluate import evaluate_samples

    run = make_run(tmp_path)
    (run / "10pct" / "samples" / "default" / "chair_test_1.ply").unlink()
    res = evaluate_samples(run, "10pct", EvalConfig(baseline=False))
    bad = [r for r in res.rows if not r.ok]
    assert [(r.uid, r.status) for r in bad] == [("chair_test_1", "sample chair_test_1.ply missing")]


def test_evaluate_folders_matching_nan_and_unmatched(tmp_path):
    from pdmcli.eval.evaluate import evaluate_folders
    from pdmcli.geometry.pointcloud import write_ply
    from pdmcli.errors import UserError

    rng = np.random.default_rng(3)
    pred, gt = tmp_path / "pred", tmp_path / "gt"
    pred.mkdir(), gt.mkdir()
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(60, 3))
    write_ply(pred / "a.ply", a)
    np.save(gt / "a.npy", a + 1.0)  # translated: 0 after centring
    np.save(pred / "b.npy", b)
    np.savetxt(gt / "b.xyz", b * 1.5)
    c = rng.normal(size=(20, 3))
    c[0, 0] = np.nan
    np.save(pred / "c.npy", c)
    np.save(gt / "c.npy", rng.normal(size=(20, 3)))
    np.save(pred / "only_pred.npy", a)
    np.save(gt / "only_gt.npy", a)
    (pred / "notes.txt").write_text("ignored")
    res = evaluate_folders(pred, gt, EvalConfig())
    assert res.only_pred == ["only_pred"] and res.only_gt == ["only_gt"]
    rows = {r.uid: r for r in res.rows}
    assert set(rows) == {"a", "b", "c"}
    assert rows["a"].cd == pytest.approx(0.0, abs=1e-9) and rows["a"].f1 == 1.0
    assert rows["b"].cd == pytest.approx(score_clouds_naive(b, b * 1.5).cd, rel=1e-5)
    assert not rows["c"].ok and rows["c"].status.startswith("prediction:") and "NaN" in rows["c"].status
    with pytest.raises(UserError, match="share no file names"):
        evaluate_folders(pred, tmp_path / "gt_empty" if (tmp_path / "gt_empty").mkdir() is None else gt, EvalConfig())


# ------------------------------------------------------------------------------------------ the stage
def test_eval_stage_writes_outputs_skips_and_redoes_after_resampling(tmp_path):
    from pdmcli.geometry.pointcloud import write_ply
    from pdmcli.rundir import RunDir

    run = make_run(tmp_path)
    invoke_eval(["--run", str(run), "--split", "10pct", "--set", "eval.baseline_max_shapes=3",
             "--set", "eval.baseline_points=64"])
    out = run / "10pct" / "eval"
    metrics = json.loads((out / "metrics.json").read_text())
    rows = list(csv.DictReader(open(out / "per_object.csv")))
    assert len(rows) == 6 and metrics["n_scored"] == 6
    assert metrics["per_category"]["car"]["cd"] == pytest.approx(
        np.mean([float(r["cd"]) for r in rows if r["category"] == "car"]), rel=1e-6)
    assert metrics["baseline"]["per_category"]["car"]["cd"] > metrics["per_category"]["car"]["cd"]
    eff = metrics["efficiency"]
    assert eff["seconds_per_sample"] == pytest.approx(np.mean([1.5, 2.5, 1.5, 2.5, 0.5]))  # first dropped
    assert eff["nfe_per_sample"] == 50 and eff["sampler"] == "ddim"
    table = (out / "table.md").read_text()
    assert "| method | car 10% CD↓ | car 10% F1↑ | chair 10% CD↓" in table and BASELINE_NAME in table
    assert RunDir(run).stage_entry("eval:10pct:default")["status"] == "done"  # the old layout: set "default"
    # Unchanged: skipped (the metrics file is not rewritten).
    mtime = (out / "metrics.json").stat().st_mtime_ns
    invoke_eval(["--run", str(run), "--split", "10pct", "--set", "eval.baseline_max_shapes=3",
             "--set", "eval.baseline_points=64"])
    assert (out / "metrics.json").stat().st_mtime_ns == mtime
    # Resampled: a new cloud and a new index -> redone without --force, the new score appears.
    write_ply(run / "10pct" / "samples" / "default" / "car_test_0.ply", np.zeros((8, 3), np.float32))
    index = json.loads((run / "10pct" / "samples" / "default" / "index.json").read_text())
    index["objects"][0]["seconds"] = 0.7
    (run / "10pct" / "samples" / "default" / "index.json").write_text(json.dumps(index))
    invoke_eval(["--run", str(run), "--split", "10pct", "--set", "eval.baseline_max_shapes=3",
             "--set", "eval.baseline_points=64"])
    rows2 = {r["uid"]: r for r in csv.DictReader(open(out / "per_object.csv"))}
    assert float(rows2["car_test_0"]["cd"]) > 10 * float(rows[0]["cd"])
    # Another metric setting is refused without --force.
    from pdmcli.errors import RunDirError

    with pytest.raises(RunDirError, match="eval.threshold"):
        invoke_eval(["--run", str(run), "--split", "10pct", "--set", "eval.threshold=0.02",
                 "--set", "eval.baseline_max_shapes=3", "--set", "eval.baseline_points=64"])


def test_eval_stage_folders_json_and_compare(tmp_path):
    rng = np.random.default_rng(5)
    pred, gt = tmp_path / "p", tmp_path / "g"
    pred.mkdir(), gt.mkdir()
    a = rng.normal(size=(40, 3))
    np.save(pred / "x.npy", a)
    np.save(gt / "x.npy", a * 1.2)
    np.save(gt / "lonely.npy", a)
    invoke_eval(["--pred", str(pred), "--gt", str(gt), "--json", str(tmp_path / "s.json")])
    rec = json.loads((tmp_path / "s.json").read_text())
    assert rec["only_gt"] == ["lonely"] and rec["only_pred"] == []
    assert rec["objects"][0]["uid"] == "x"
    assert rec["objects"][0]["cd"] == pytest.approx(score_clouds_naive(a, a * 1.2).cd, rel=1e-5)
    assert rec["mean"]["cd"] == pytest.approx(rec["objects"][0]["cd"])

    run_a = make_run(tmp_path / "a", noise=0.01)
    run_b = make_run(tmp_path / "b", noise=0.05)
    for r in (run_a, run_b):
        invoke_eval(["--run", str(r), "--set", "eval.baseline=false"])
    invoke_eval(["--compare", str(run_a), str(run_b), "--json", str(tmp_path / "cmp.json")])
    cmp = json.loads((tmp_path / "cmp.json").read_text())
    lines = cmp["table_md"].strip().splitlines()
    assert len(lines) == 4  # header, rule, one row per run (no baseline: disabled)
    cd_a, cd_b = (float(line.split(" | ")[1]) for line in lines[2:])
    assert cd_a < cd_b  # less noise, lower CD
    assert len(cmp["metrics"]) == 2  # two runs both named "run": the second is listed by its path
