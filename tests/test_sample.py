"""``pdm sample`` on a tiny trained run: valid clouds, NFE, batch-independent determinism, resume."""

from __future__ import annotations

import json

import numpy as np

from pdmcli.geometry.pointcloud import read_cloud
from pdmcli.rundir import RunDir
from pdmcli.runner import execute

from builders.trained_run import TINY

# ``trained_run`` (conftest.py) is each test's own copy of the shared run: these tests sample into it, and a
# test that met another's samples (or its stored sample config) would depend on the order they ran in.


def _sample(run, *extra, force=False):
    from pdmcli.stages.sample import STAGE as SAMPLE

    return execute(SAMPLE, run=run, overrides=TINY + list(extra), key="sample:100pct:t",
                   params={"split": "100pct", "name": "t"}, force=force, clean=["100pct/samples/t"])


def _clouds(run) -> dict[str, np.ndarray]:
    d = run / "100pct" / "samples" / "t"
    idx = json.loads((d / "index.json").read_text())
    return {e["uid"]: read_cloud(d / e["file"]) for e in idx["objects"]}


def test_sample_writes_valid_clouds_with_dws(trained_run):
    res = _sample(trained_run)
    idx = json.loads((trained_run / "100pct" / "samples" / "t" / "index.json").read_text())
    test_uids = [o["uid"] for o in json.loads((trained_run / "data" / "index.json").read_text())["objects"]
                 if o["split"] == "test"]
    assert sorted(e["uid"] for e in idx["objects"]) == sorted(test_uids)
    assert idx["dws"] is True and res.outputs["dws"] is True
    # efficiency-report inputs: the batch the timings belong to, the device and a real peak-memory figure
    assert idx["batch_size"] >= 1 and idx["device"] and idx["memory_kind"]
    assert 10 * 2**20 < idx["peak_memory_bytes"] < 64 * 2**30
    # ddim-10 on the trailing grid 999, 899, ..., 99: reference milestones 936 / 872 / 128 start windows of
    # max(1, round(16 * 10 / 1000)) = 1 step at grid indices 1, 2, 9; 64 and 32 lie below the grid.
    for e in idx["objects"]:
        assert e["nfe"] == 13 and e["steps"] == 10 and e["sampler"] == "ddim" and e["category"] == "chair"
        assert set(e) >= {"uid", "category", "seed", "sampler", "steps", "nfe", "seconds"}
    for pts in _clouds(trained_run).values():
        assert pts.shape == (256, 3) and np.isfinite(pts).all()


def test_sampling_is_deterministic_and_batch_independent(trained_run):
    _sample(trained_run, force=True)
    a = _clouds(trained_run)
    _sample(trained_run, "sample.batch_size=1", force=True)
    b = _clouds(trained_run)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-4)
    # Another seed gives other clouds.
    _sample(trained_run, "sample.seed=5", force=True)
    c = _clouds(trained_run)
    assert any(np.abs(a[k] - c[k]).max() > 1e-2 for k in a)


def test_sample_resumes_and_skips_finished_objects(trained_run):
    _sample(trained_run, force=True)
    d = trained_run / "100pct" / "samples" / "t"
    idx = json.loads((d / "index.json").read_text())
    keep, lost = idx["objects"][0], idx["objects"][1]
    before = (d / keep["file"]).stat().st_mtime_ns
    (d / lost["file"]).unlink()
    RunDir(trained_run).update_stage("sample:100pct:t", status="interrupted")
    res = _sample(trained_run)
    assert res.outputs["new"] == 1 and (d / lost["file"]).is_file()
    assert (d / keep["file"]).stat().st_mtime_ns == before


def test_a_deleted_sample_set_is_drawn_again_without_force(trained_run):
    import shutil

    _sample(trained_run, force=True)
    first = _clouds(trained_run)
    shutil.rmtree(trained_run / "100pct" / "samples" / "t")     # done in the manifest, gone on disk
    res = _sample(trained_run)
    assert not res.skipped and res.outputs["new"] == len(first)
    again = _clouds(trained_run)
    assert again.keys() == first.keys()
    for k in first:                                             # the same seed draws the same clouds
        np.testing.assert_allclose(again[k], first[k], rtol=0, atol=1e-5)


def test_no_dws_and_ddpm_nfe(trained_run):
    res = _sample(trained_run, "sample.fusion=none", force=True)
    assert res.outputs["nfe"] == 10 and res.outputs["dws"] is False
    res = _sample(trained_run, "sample.sampler=ddpm", "sample.steps=20", "sample.limit=1", "sample.fusion=dws",
                  force=True)
    # ddpm on a 20-step grid (stride 50): windows of round(16 * 20 / 1000) = 0 -> 1 step at 936, 872, 128, 64
    # (grid 949..49: 899, 849, 99, 49), and 32 lies below the grid: 20 + 4 prior steps.
    assert res.outputs["nfe"] == 24 and res.outputs["objects"] == 1


def test_draws_make_denser_clouds_whose_first_draw_is_the_one_draw_cloud(trained_run):
    """sample.draws=2 through the stage: every cloud has twice the model's points, its first half the cloud
    of the one-draw set at the same seed, the set's header records the draws, and the NFE doubles."""
    res = _sample(trained_run, force=True)
    one = _clouds(trained_run)
    two = _sample(trained_run, "sample.draws=2", force=True)
    joined = _clouds(trained_run)
    assert two.outputs["nfe"] == 2 * res.outputs["nfe"]
    idx = json.loads((trained_run / "100pct" / "samples" / "t" / "index.json").read_text())
    assert idx["draws"] == 2 and idx["settings"]["draws"] == 2
    assert joined.keys() == one.keys()
    for k in one:
        assert joined[k].shape == (2 * one[k].shape[0], 3)
        np.testing.assert_allclose(joined[k][:len(one[k])], one[k], rtol=0, atol=1e-5)
        assert np.abs(joined[k][len(one[k]):] - one[k]).max() > 1e-2
