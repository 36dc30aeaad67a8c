"""``pdm eval --mesh``: a sample set's clouds meshed, their surfaces sampled and scored like the clouds, beside the
cloud scores (pdmcli/eval/mesh_scores.py, stages/eval.py)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from builders.eval_run import invoke_eval, make_run

pytest.importorskip("open3d", exc_type=ImportError)  # installed but unloadable (no libusb): skipped too

SPLIT, SET = "10pct", "default"  # make_run writes one set in the layout before named sets: "default"
FAST = ["--set", "eval.baseline=false"]


def _scores(path) -> dict[str, dict]:
    """The last cached record per uid of a scores.jsonl (full-precision scores)."""
    out = {}
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        out[rec["uid"]] = rec
    return out


@pytest.mark.slow  # Poisson meshes of every cloud of a run, twice
def test_eval_mesh_scores_by_hand_degenerate_cloud_tables_and_skip(tmp_path):
    from pdmcli.data.records import seed_for
    from pdmcli.eval.metrics import score_clouds
    from pdmcli.eval.tables import DELTA_NAME, mesh_vs_cloud_table
    from pdmcli.geometry.meshing import mesh_from_cloud, sample_mesh_surface
    from pdmcli.geometry.pointcloud import read_cloud, write_ply
    from pdmcli.rundir import RunDir

    run = make_run(tmp_path)
    rd = RunDir(run)
    samples = rd.samples_dir(SPLIT, SET)
    # One degenerate prediction: 64 collinear points (a cloud that scores, but bounds no surface).
    write_ply(samples / "chair_test_1.ply", (np.linspace(-1, 1, 64)[:, None] * [1.0, 0.5, 0.25]).astype(np.float32))
    invoke_eval(["--run", str(run), "--split", SPLIT, "--mesh", *FAST])

    mesh_files = rd.mesh_eval_files(SPLIT, SET, "poisson")
    assert mesh_files.path.name == "default+mesh-poisson"
    mesh = json.loads(mesh_files.metrics.read_text())
    cloud = json.loads(rd.eval_files(SPLIT, SET).metrics.read_text())
    # The degenerate cloud: a failed mesh object with the reason; the cloud itself was scored; the rest meshed.
    assert cloud["n_scored"] == 6 and cloud["n_failed"] == 0
    assert mesh["n_scored"] == 5 and mesh["n_failed"] == 1
    (failed,) = mesh["failed"]
    assert failed["uid"] == "chair_test_1" and failed["status"].startswith("mesh: ") and "line" in failed["status"]
    assert mesh["mesh"]["method"] == "poisson" and mesh["mesh"]["n_meshed"] == 5
    assert mesh["settings"] == cloud["settings"]

    # One object by hand: mesh the sample, draw as many surface points as the ground truth with the object's
    # seed, score them with the clouds' function and convention. Exactly the stored score.
    uid = "car_test_0"
    pred = read_cloud(samples / f"{uid}.ply")
    gt = np.load(run / "data" / "objects" / f"{uid}.npz")["points"]
    pts = sample_mesh_surface(mesh_from_cloud(pred, method="poisson"), len(gt), seed_for("eval-mesh", uid))
    want = score_clouds(pts, gt, threshold=0.01, center=True, cd_scale=1000.0)
    rec = _scores(mesh_files.scores)[uid]
    assert (rec["cd"], rec["f1"], rec["precision"], rec["recall"]) == tuple(want)
    assert rec["n_pred"] == len(gt) == rec["n_gt"]
    # Not the cloud's score: the mesh's samples are other points.
    assert rec["cd"] != _scores(rd.eval_files(SPLIT, SET).scores)[uid]["cd"]
    # The category means are over the meshed objects only (the failed one is left out).
    rows = list(csv.DictReader(open(mesh_files.per_object)))
    chairs = [float(r["cd"]) for r in rows if r["category"] == "chair" and r["status"] == "ok"]
    assert len(chairs) == 2 and mesh["per_category"]["chair"]["cd"] == pytest.approx(np.mean(chairs), rel=1e-6)

    # The tables: cloud row, mesh row and their difference side by side.
    table = mesh_vs_cloud_table(cloud, mesh, split=SPLIT, cloud_name=SET, mesh_name="default+mesh-poisson")
    assert [n for n, _ in table.rows] == [SET, "default+mesh-poisson", DELTA_NAME]
    delta = dict(table.rows)[DELTA_NAME][("mean", SPLIT)]
    assert delta[0] == pytest.approx(mesh["class_mean"]["cd"] - cloud["class_mean"]["cd"])
    assert delta[1] == pytest.approx(mesh["class_mean"]["f1"] - cloud["class_mean"]["f1"])
    md = mesh_files.table.read_text()
    mean_cells = f"{mesh['class_mean']['cd']:.2f} | {mesh['class_mean']['f1']:.3f} |"
    assert f"| {SET} | " in md and "| default+mesh-poisson | " in md and mean_cells in md and DELTA_NAME in md
    assert "chair_test_1" in md and "line" in md
    summary = rd.eval_files(SPLIT)
    assert list(json.loads(summary.metrics.read_text())["sets"]) == [SET, "default+mesh-poisson"]
    assert "| default+mesh-poisson | " in summary.table.read_text() and mean_cells in summary.table.read_text()
    manifest = json.loads(rd.manifest_path.read_text())["stages"]
    assert manifest["eval:10pct:default+mesh-poisson"]["params"] == {"split": SPLIT, "name": SET, "mesh": "poisson"}

    # Unchanged: both skipped, nothing rewritten; and without --mesh the mesh scores stay (no --force needed).
    stamps = {p: p.stat().st_mtime_ns for p in (mesh_files.metrics, mesh_files.scores, summary.metrics)}
    invoke_eval(["--run", str(run), "--split", SPLIT, "--mesh", *FAST])
    invoke_eval(["--run", str(run), "--split", SPLIT, *FAST])
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    # Another method is another evaluation beside the first.
    invoke_eval(["--run", str(run), "--split", SPLIT, "--mesh-method", "alpha", *FAST])
    assert rd.mesh_evals(SPLIT, SET) == ["alpha", "poisson"]
    sets = list(json.loads(summary.metrics.read_text())["sets"])
    assert sets == [SET, "default+mesh-alpha", "default+mesh-poisson"]

    # Resampled: the cloud eval alone redoes, and the summary drops the now stale mesh rows ...
    write_ply(samples / f"{uid}.ply", pred * 1.1)  # as pdm sample does: a new cloud and a new index
    index = json.loads(rd.sample_index_path(SPLIT, SET).read_text())
    index["objects"][0]["seconds"] = 0.7
    rd.sample_index_path(SPLIT, SET).write_text(json.dumps(index))
    invoke_eval(["--run", str(run), "--split", SPLIT, *FAST])
    assert list(json.loads(summary.metrics.read_text())["sets"]) == [SET]
    # ... until --mesh re-meshes what changed (the other objects come from the cache).
    invoke_eval(["--run", str(run), "--split", SPLIT, "--mesh", *FAST])
    lines = [json.loads(line)["uid"] for line in mesh_files.scores.read_text().splitlines()]
    assert lines.count(uid) == 2 and lines.count("car_test_1") == 1
    assert list(json.loads(summary.metrics.read_text())["sets"]) == [SET, "default+mesh-poisson"]
    assert _scores(mesh_files.scores)[uid]["cd"] != rec["cd"]


def test_eval_mesh_option_errors(tmp_path):
    from pdmcli.errors import UserError

    run = make_run(tmp_path)
    with pytest.raises(UserError) as caught:          # the command's line (the library's says mesh_method)
        invoke_eval(["--run", str(run), "--split", SPLIT, "--mesh-method", "cubes"])
    assert "--mesh-method 'cubes' is not one of poisson, ball-pivoting, alpha" in caught.value.cli_message
    with pytest.raises(UserError, match="with --run RUN"):
        invoke_eval(["--mesh", "--pred", str(tmp_path), "--gt", str(tmp_path)])
    assert not (run / "manifest.json").exists()  # refused before anything ran


def test_evaluate_meshes_direct_missing_sample_and_cache(tmp_path):
    from pdmcli.eval.config import EvalConfig
    from pdmcli.eval.mesh_scores import evaluate_meshes

    run = make_run(tmp_path, n_test=1)
    (run / "10pct" / "samples" / "default" / "car_test_0.ply").unlink()
    res = evaluate_meshes(run, SPLIT, EvalConfig(baseline=False), name=SET, method="ball-pivoting")
    by_uid = {r.uid: r for r in res.rows}
    assert by_uid["car_test_0"].status == "sample car_test_0.ply missing"
    assert by_uid["chair_test_0"].ok and math.isfinite(by_uid["chair_test_0"].cd)
    assert set(res.meshes) == {"chair_test_0"} and res.meshes["chair_test_0"]["faces"] > 0 and res.n_cached == 0
    again = evaluate_meshes(run, SPLIT, EvalConfig(baseline=False), name=SET, method="ball-pivoting")
    assert again.n_cached == 2 and [r.cd for r in again.rows if r.ok] == [by_uid["chair_test_0"].cd]
    assert again.meshes == res.meshes  # the mesh facts come back from the cache too
    # Another metric setting is not served from the cache.
    assert evaluate_meshes(run, SPLIT, EvalConfig(baseline=False, threshold=0.02), name=SET,
                           method="ball-pivoting").n_cached == 0
