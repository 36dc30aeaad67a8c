"""``pdm sample`` on a tiny trained run: valid clouds, NFE, batch-independent determinism, resume."""

from __future__ import annotations

import atexit
import functools
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from pdmcli.geometry.pointcloud import read_cloud
from pdmcli.rundir import RunDir
from pdmcli.runner import execute

TINY = ["device=cpu", "model.preset=custom", "model.dim=32", "model.depth=2", "model.num_points=256",
        "model.num_groups=16", "model.group_size=16", "model.encoder_channels=8", "model.lga_k=4",
        "train.steps=6", "train.batch_size=2", "train.warmup_steps=2", "train.checkpoint_every=3",
        "train.log_every=1", "train.val_every=3", "sample.batch_size=2", "sample.sampler=ddim", "sample.steps=10",
        # the small network these tests were written for, not the reference's (CNN encoder, narrow HFINet)
        "model.encoder=cnn", "model.hfinet_fp_channels=[512,256]", "model.hfinet_head_channels=[256,128]",
        "model.hfinet_point_input=all", "model.hfinet_dropout=0", "model.drop_path=0", "train.val_fraction=0.05"]


@functools.lru_cache(maxsize=None)
def build_trained_run() -> Path:
    """Once per test process (shared by test_sample / test_reconstruct / test_train): a preprocessed tiny
    synthetic R2N2 set (6 chairs: 4 train, 2 test; 512 points) and a run with a 6-step reconstruction model on
    100pct and a 6-step prior. Removed at exit."""
    from pdmcli.data.config import DataConfig
    from pdmcli.data.preprocess import preprocess
    from pdmcli.data.synth import synthesize
    from pdmcli.stages.train import STAGE as TRAIN

    root = Path(tempfile.mkdtemp(prefix="pdm-test-run-"))
    atexit.register(shutil.rmtree, root, True)
    synthesize(root / "r2n2", "r2n2", categories=("chair",), per_category=6, seed=0, views=1)
    preprocess("r2n2", root / "r2n2", root / "data", cfg=DataConfig(num_points=512))
    run = root / "run"
    shutil.copytree(root / "data", run / "data")
    execute(TRAIN, run=run, overrides=TINY, key="train:100pct:recon", params={"split": "100pct", "prior": False})
    execute(TRAIN, run=run, overrides=TINY, key="train:prior:100pct", params={"split": "100pct", "prior": True})
    return run


@pytest.fixture()
def trained_run() -> Path:
    return build_trained_run()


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


def test_no_dws_and_ddpm_nfe(trained_run):
    res = _sample(trained_run, "sample.dws=false", force=True)
    assert res.outputs["nfe"] == 10 and res.outputs["dws"] is False
    res = _sample(trained_run, "sample.sampler=ddpm", "sample.steps=20", "sample.limit=1", "sample.dws=true",
                  force=True)
    # ddpm on a 20-step grid (stride 50): windows of round(16 * 20 / 1000) = 0 -> 1 step at 936, 872, 128, 64
    # (grid 949..49: 899, 849, 99, 49), and 32 lies below the grid: 20 + 4 prior steps.
    assert res.outputs["nfe"] == 24 and res.outputs["objects"] == 1
