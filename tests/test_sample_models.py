"""New data scored with models trained elsewhere (``pdm sample --models``): a flat mesh folder, all of it test
data, labelled on the command line, sampled with the shipped demo models and their own sampler settings, the
data's categories handed to the models by name, then scored by plain ``pdm eval``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pdmcli.cli import run_cli
from pdmcli.inference import demo_weights

REPO = Path(__file__).resolve().parent.parent
needs_card = pytest.mark.skipif(demo_weights.card() is None, reason="this checkout ships no demo weights")


@pytest.fixture(scope="module")
def flat_meshes(tmp_path_factory) -> Path:
    """Two boxes and a cylinder, directly in the folder (no category folders)."""
    import trimesh

    root = tmp_path_factory.mktemp("flat")
    trimesh.creation.box((0.4, 0.9, 0.4)).export(root / "tall.obj")
    trimesh.creation.box((0.9, 0.3, 0.5)).export(root / "flat.obj")
    trimesh.creation.cylinder(0.3, 0.8).export(root / "round.obj")
    return root


@pytest.fixture(scope="module")
def models_run(tmp_path_factory) -> Path:
    """A run holding the shipped demo models and the demo preset as its config."""
    run = tmp_path_factory.mktemp("models") / "run"
    demo_weights.install(run, ("10pct", "prior-10pct"))
    shutil.copy(REPO / "configs" / "demo.yaml", run / "config.yaml")
    return run


def _preprocess(run: Path, root: Path, category: str) -> int:
    return run_cli(["preprocess", "--run", str(run), "--dataset", "meshes", "--root", str(root), "--categories",
                    category, "--set", "data.train_fraction=0", "--set", "data.num_points=512", "--quiet"])


@pytest.mark.slow   # three preprocessed meshes and three prior-only clouds of the demo model (seconds)
@needs_card
def test_a_flat_mesh_folder_scored_with_the_demo_models(flat_meshes, models_run, tmp_path, capsys):
    from pdmcli.data.dataset import PointCloudDataset, batch_to, collate
    from pdmcli.diffusion.seeding import generator_for
    from pdmcli.geometry.pointcloud import read_cloud
    from pdmcli.inference.loading import load_for_sampling
    from pdmcli.inference.pipeline import SamplingPipeline
    from pdmcli.config import resolve_config
    from pdmcli.samplesets.index import read_sample_index

    mine = tmp_path / "mine"
    assert _preprocess(mine, flat_meshes, "chair") == 0
    card = json.loads((mine / "data" / "datacard.json").read_text())
    assert card["samples"] == {"chair": {"train": 0, "test": 3}}       # every mesh a test object, labelled chair
    capsys.readouterr()
    assert run_cli(["sample", "--run", str(mine), "--split", "10pct", "--models", str(models_run),
                    "--condition", "none", "--name", "prior"]) == 0
    assert f"models and their sampler settings from {models_run}" in capsys.readouterr().out
    index = read_sample_index(mine / "10pct" / "samples" / "prior" / "index.json", fix="resample")
    demo, own = resolve_config(["demo"]).sample, resolve_config([]).sample
    # the demo preset's sampler, not mine's
    assert (index.get("sampler"), index.get("steps")) == (demo.sampler, demo.steps) != (own.sampler, own.steps)
    assert [r.category for r in index.rows] == ["chair"] * 3
    # The prior drew chairs: the data's "chair" (its id 0) reached the prior as the models' chair (id 2).
    recon, prior = load_for_sampling(models_run / "10pct" / "recon", models_run / "10pct" / "prior")
    assert prior.categories.index("chair") == 2
    sc = resolve_config([str(REPO / "configs" / "demo.yaml")]).sample
    pipe = SamplingPipeline.from_models(recon, prior, sc, condition="none")
    test = PointCloudDataset(mine / "data", "test")
    batch = collate([test[0]])
    for cat, same in ((2, True), (0, False)):
        cond, _ = pipe.conditions(batch_to({**batch, "category": batch["category"] * 0 + cat}, "cpu"))
        want = pipe.sample(cond, [generator_for(42, test.uids[0])]).points[0].numpy()
        got = read_cloud(index.cloud_path(index.rows[0]))
        assert np.allclose(got, want, atol=1e-5) == same, cat
    # Plain pdm eval scores the set (the run's own config was never rewritten).
    assert run_cli(["eval", "--run", str(mine), "--split", "10pct", "--quiet"]) == 0
    assert (mine / "10pct" / "eval" / "prior" / "metrics.json").is_file()
    # The same models exported as a model folder sample the same clouds.
    assert run_cli(["export", "--run", str(models_run), "--split", "10pct", "--out", str(tmp_path / "m"),
                    "--quiet"]) == 0
    assert run_cli(["sample", "--run", str(mine), "--split", "10pct", "--models", str(tmp_path / "m"),
                    "--condition", "none", "--name", "prior-folder", "--quiet"]) == 0
    again = read_sample_index(mine / "10pct" / "samples" / "prior-folder" / "index.json", fix="resample")
    for a, b in zip(index.rows, again.rows):
        assert np.array_equal(read_cloud(index.cloud_path(a)), read_cloud(again.cloud_path(b)))


@needs_card
def test_a_category_the_models_do_not_know_is_refused_in_one_line(flat_meshes, models_run, tmp_path, capsys):
    mine = tmp_path / "mine"
    assert _preprocess(mine, flat_meshes, "sofa") == 0
    before = sorted(p.relative_to(mine).as_posix() for p in mine.rglob("*"))
    capsys.readouterr()
    assert run_cli(["sample", "--run", str(mine), "--split", "10pct", "--models", str(models_run),
                    "--condition", "none"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sofa" in err[0] and "airplane, car, chair" in err[0], err
    assert sorted(p.relative_to(mine).as_posix() for p in mine.rglob("*")) == before, "nothing written"
