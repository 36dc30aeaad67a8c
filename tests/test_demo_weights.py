"""The weights ``pdm demo`` ships (pdmcli/assets/demo): they load with today's code, reproduce the scores their
card states on the demo's test objects, and reconstruct a demo render as an object of the right category;
plus the export/install machinery on a freshly trained tiny model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pdmcli.inference import demo_weights
from pdmcli.cli import run_cli
from pdmcli.inference.loading import load_trained

CARD = demo_weights.card()
needs_card = pytest.mark.skipif(CARD is None, reason="this checkout ships no demo weights")


def test_current_arch_drops_only_retired_switches_that_were_off():
    retired = {"old_switch": ("old_width",)}
    assert demo_weights.current_arch({"dim": 64, "old_switch": 0, "old_width": 16}, retired) == {"dim": 64}
    with pytest.raises(ValueError, match="old_switch"):
        demo_weights.current_arch({"dim": 64, "old_switch": 8, "old_width": 16}, retired)
    with pytest.raises(ValueError, match="never_known"):
        demo_weights.current_arch({"dim": 64, "never_known": 0}, retired)


@pytest.mark.slow  # synth, preprocess and two trainings through the CLI
def test_export_then_install_gives_the_trained_model(tmp_path):
    data, run = tmp_path / "synth", tmp_path / "run"
    assert run_cli(["synth", str(data), "--format", "r2n2", "--categories", "chair,car", "--per-category", "4",
                    "--views", "1", "--seed", "0", "--quiet"]) == 0
    assert run_cli(["preprocess", "--run", str(run), "--config", "tiny", "--dataset", "r2n2", "--root", str(data),
                    "--quiet"]) == 0
    assert run_cli(["train", "--run", str(run), "--split", "100pct", "--set", "train.steps=4", "--quiet"]) == 0
    ckpt = sorted((run / "100pct" / "recon" / "checkpoints").glob("step-*.pt"))[-1]
    dest = demo_weights.export(ckpt, tmp_path / "assets" / "100pct.pt", {"trained_by": "test"})
    raw = torch.load(dest, weights_only=True)
    assert "optimizer" not in raw and "rng" not in raw and raw["origin"] == {"trained_by": "test"}
    assert set(raw["config"]) == {"train", "data"}                 # only what loading reads of the config
    a, b = load_trained(ckpt), load_trained(dest)
    assert a.step == b.step == 4 and a.categories == b.categories
    assert (b.image_drop, b.dataset) == (a.image_drop, a.dataset) == (0.0, "r2n2")
    for (k, v), (k2, v2) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    # Installed where pdm train keeps its checkpoints, so pdm sample finds it.
    prior = run / "10pct" / "prior" / "checkpoints" / "step-00000007.pt"
    assert demo_weights.destination(run, "prior-10pct", 7) == prior
    names = [demo_weights.model_name(*demo_weights.model_split(n)) for n in demo_weights.MODELS]
    assert names == list(demo_weights.MODELS)
    assert demo_weights.destination(run, "10pct", 7) == run / "10pct" / "recon" / "checkpoints" / "step-00000007.pt"


@needs_card
def test_available_only_for_the_data_it_was_trained_on():
    plan = dict(CARD["data"])
    assert demo_weights.available(plan)
    assert not demo_weights.available({**plan, "per_category": plan["per_category"] + 1})
    assert not demo_weights.available({**plan, "seed": plan["seed"] + 1})


@pytest.fixture(scope="module")
def shipped_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo-shipped")
    assert run_cli(["demo", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.mark.slow  # the whole shipped demo, ~1 min (quick lane: pytest -m "not slow")
@needs_card
def test_demo_with_shipped_weights_scores_what_the_card_says(shipped_demo):
    plan = json.loads((shipped_demo / "demo.json").read_text())["plan"]
    assert plan["weights"] == "shipped" and "steps" not in plan
    stages = json.loads((shipped_demo / "run" / "manifest.json").read_text())["stages"]
    assert not any(k.startswith("train:") for k in stages)          # nothing was trained
    summary = json.loads((shipped_demo / "run" / "eval" / "summary.json").read_text())
    for split, want in CARD["scores"].items():
        got = summary["metrics"][split]["class_mean"]
        assert got["cd"] == pytest.approx(want["class_mean"]["cd"], rel=0.05), split
        assert got["f1"] == pytest.approx(want["class_mean"]["f1"], rel=0.05), split
        # Does each reconstruction follow its photo: the card's identification rate and own/other ratio.
        inst = summary["metrics"][split]["instance"]["class_mean"]
        assert inst["chance"] == pytest.approx(1 / 20)                  # 20 test objects per category
        assert inst["identification"] == pytest.approx(want["instance"]["identification"], abs=0.05), split
        assert inst["ratio"] == pytest.approx(want["instance"]["ratio"], rel=0.05), split
        # The reference rows (image swapped, prior only) score what the card says, and worse than the photo.
        sets = summary["sets"][split]
        assert {r["condition"] for r in want["sets"].values()} >= {"image", "swapped", "none"}, split
        for name, ref in want["sets"].items():
            assert sets[name]["class_mean"]["cd"] == pytest.approx(ref["class_mean"]["cd"], rel=0.05), name
            if ref["condition"] != "image":
                assert sets[name]["class_mean"]["cd"] > got["cd"], (split, name)
    assert "| PDM (shipped demo weights" in (shipped_demo / "run" / "eval" / "summary.md").read_text()


@pytest.mark.slow
@needs_card
def test_reconstruct_of_the_demo_renders_gives_the_demo_sample_sets_clouds(shipped_demo, tmp_path):
    """The user's path gives what the table promises: ``pdm reconstruct RENDER --run OUT`` with no other option,
    for the first three test renders of every category on both splits, is the cloud the sample loop draws for
    that object from its preprocessed record, bit for bit (a batch of one each: the same crop, mask, camera,
    normalisation, category prior and seed), and per category it scores within 1.15x of the demo's own sample
    set (drawn 16 objects per call: float rounding differs, and a diffusion trajectory can amplify it). Before,
    every photo took the first category's normalisation and no prior: chairs came out about 25 % too tall, CD
    1.8x the set's."""
    from pdmcli.data.dataset import PointCloudDataset, batch_to, collate
    from pdmcli.diffusion.seeding import generator_for
    from pdmcli.eval.metrics import score_clouds
    from pdmcli.geometry.pointcloud import read_cloud
    from pdmcli.inference.reconstructor import Reconstructor, cpu_threads
    from pdmcli.samplesets.index import read_sample_index
    from pdmcli.stages.reconstruct import STAGE

    run = shipped_demo / "run"
    test = PointCloudDataset(run / "data", "test")
    for split in ("10pct", "100pct"):
        sets = [read_sample_index(p, fix="rerun pdm demo")
                for p in sorted((run / split / "samples").glob("*/index.json"))]
        own = next(s for s in sets if s.get("condition") == "image")
        cloud = {r.uid: own.cloud_path(r) for r in own.rows}
        rec = Reconstructor.from_run(shipped_demo, split)
        for category in ("airplane", "car", "chair"):
            cds = {"reconstruct": [], "set": []}
            for i in [i for i, r in enumerate(test.rows) if r["category"] == category][:3]:
                r = test.rows[i]
                _, synset, obj, view = r["source_id"].split("/")
                render = shipped_demo / "data" / "ShapeNetRendering" / synset / obj / "rendering" / f"{view}.png"
                got = read_cloud(STAGE.reconstruct(render, run=shipped_demo, split=split,
                                                   out=tmp_path / split / f"{r['uid']}.ply")["ply"])
                batch = batch_to(collate([test[i]]), rec.device)
                cond, pcond = rec.pipeline.conditions(batch)
                with cpu_threads(rec.threads):        # as pdm reconstruct samples (threads change the rounding)
                    want = rec.pipeline.sample(cond, [generator_for(rec.sample_cfg.seed, r["uid"])],
                                               prior_cond=pcond)
                assert np.array_equal(got, want.points[0].float().numpy()), (split, r["uid"])
                gt = test[i]["points"].numpy()
                cds["reconstruct"].append(score_clouds(got, gt).cd)
                cds["set"].append(score_clouds(read_cloud(cloud[r["uid"]]), gt).cd)
            assert np.mean(cds["reconstruct"]) <= 1.15 * np.mean(cds["set"]), (split, category, cds)


@pytest.mark.slow
@needs_card
@pytest.mark.parametrize("category", ["airplane", "car", "chair"])
def test_reconstruct_a_demo_render_gives_an_object_of_its_category(shipped_demo, tmp_path, category):
    """The first test object's render of ``category``, reconstructed by the shipped weights with its own camera
    (the R2N2 row beside it, so the cloud is in the object's frame, as the ground truth) and neither a category nor a
    split (the largest trained split, no label: the photo decides), is closer (CD) to its own ground truth
    than to any test object of another category. (Reframed as a photo with the row, the first airplane
    scored 495 against 89 to a car: the model knows only the R2N2 intrinsics, so a render is shown whole.)"""
    from pdmcli.data.dataset import PointCloudDataset
    from pdmcli.eval.metrics import score_clouds
    from pdmcli.geometry.pointcloud import read_cloud
    from pdmcli.stages.reconstruct import STAGE

    run = shipped_demo / "run"
    test = PointCloudDataset(run / "data", "test")
    gts = {r["uid"]: (r["category"], test[i]["points"].numpy()) for i, r in enumerate(test.rows)}
    r = next(r for r in test.rows if r["category"] == category)
    _, synset, obj, view = r["source_id"].split("/")
    path = shipped_demo / "data" / "ShapeNetRendering" / synset / obj / "rendering" / f"{view}.png"
    assert path.is_file()
    res = STAGE.reconstruct(path, run=shipped_demo, out=tmp_path / f"{r['uid']}.ply")   # its row found beside it
    pred = read_cloud(res["ply"])
    assert np.isfinite(pred).all()
    own = score_clouds(pred, gts[r["uid"]][1]).cd
    others = [score_clouds(pred, g).cd for u, (c, g) in gts.items() if c != category]
    assert own < min(others), (category, own, min(others))


@pytest.mark.slow
@needs_card
def test_the_readme_python_blocks_run_after_the_demo(shipped_demo, tmp_path):
    """Every ```python block of README.md runs as written in a clone where `make demo` ran (runs/demo is the
    demo folder), in a fresh interpreter, and the API example writes its cloud."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", readme, re.S)
    assert blocks
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "demo").symlink_to(shipped_demo, target_is_directory=True)
    for code in blocks:
        out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True,
                             env={**__import__("os").environ, "OMP_NUM_THREADS": "1"}, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
    assert "torch.Size([512, 3]) 25" in out.stdout
    assert (tmp_path / "chair.ply").is_file()


@pytest.mark.slow
@needs_card
def test_the_photo_path_bench_puts_the_reconstruction_beside_the_sample_set(shipped_demo):
    """bench/experiments/photo_path.py on the shipped demo (every 20th test object: one per category): the
    recognised render scores what the sample set scores (the same cloud but for the set's batch rounding), every
    arm is a CD."""
    from bench.experiments import photo_path

    out = photo_path.main(["--demo", str(shipped_demo), "--split", "100pct", "--every", "20"])
    assert len(out) == 4 and all(np.isfinite(list(v.values())).all() for v in out.values())
    ref, got = out["the demo's sample set"], out["pdm reconstruct RENDER (recognised)"]
    assert got["class_mean"] == pytest.approx(ref["class_mean"], rel=0.15)



@pytest.mark.slow
@needs_card
def test_the_photos_bench_gives_the_same_cloud_on_any_background_behind_a_perfect_mask(shipped_demo):
    """bench/experiments/photos.py --quick on the shipped demo: with a perfect mask only the object reaches the
    model, so the chair on black and on a brick wall saved losslessly (the object's pixels equal) give the same
    cloud, hence the same CD; the JPEG and the automatic mask are real CDs too."""
    from bench.experiments import photos

    out = photos.main(["--demo", str(shipped_demo), "--split", "100pct", "--quick"])
    [row] = out["rows"]
    assert set(photos.ARMS) <= set(row) and all(np.isfinite(row[a]) and row[a] > 0 for a in photos.ARMS), row
    assert row["brick png+mask"] == pytest.approx(row["black+mask"], rel=1e-6), row


@pytest.mark.slow
@needs_card
def test_the_meshing_bench_scores_the_cloud_as_pdm_eval_did(shipped_demo):
    """bench/experiments/meshing.py --quick on the shipped demo: the cloud's own row is each object's score in
    the demo's per_object.csv (the same metric, the same ground truth), and every setting meshed or failed
    each of the objects."""
    import csv

    pytest.importorskip("open3d")
    from bench.experiments import meshing

    from pdmcli.rundir import RunDir

    out = meshing.main(["--demo", str(shipped_demo), "--split", "100pct", "--categories", "all", "--quick"])
    assert len(out["objects"]) == 2 and set(out["settings"]) == {label for label, _, _ in meshing.SETTINGS}
    per_object = RunDir(shipped_demo / "run").eval_files("100pct", out["set"]).per_object
    rows = {r["uid"]: r for r in csv.DictReader(per_object.open())}
    for uid, (cd, f1) in out["objects"].items():
        assert cd == pytest.approx(float(rows[uid]["cd"]), rel=1e-3) and f1 == pytest.approx(float(rows[uid]["f1"]),
                                                                                             abs=1e-3), uid
    for label, row in out["settings"].items():
        assert row["failed"] == 2 or (row["cd"] > 0 and row["vertices"] > 0 and 0 <= row["watertight"] <= 1), label


@pytest.mark.slow
@needs_card
def test_the_fusion_bench_samples_each_fusion_rule_on_the_demo_s_data(shipped_demo, tmp_path):
    """bench/experiments/fusion.py --quick --demo on the shipped demo: one set per fusion rule, each of 2 objects;
    direct sampling evaluates the network once per grid step, BDM and DWS also run the prior in their windows,
    and each rule's clouds are its own."""
    from bench.experiments import fusion

    from pdmcli.rundir import RunDir

    scores = fusion.main(["--demo", str(shipped_demo), "--out", str(tmp_path), "--splits", "100pct", "--seeds", "0",
                          "--quick"])
    assert set(scores["100pct"]) == set(fusion.FUSIONS)
    rd = RunDir(tmp_path / "run")
    index = {f: json.loads(rd.sample_index_path("100pct", f"{f}-s0").read_text()) for f in fusion.FUSIONS}
    nfe = {f: {o["nfe"] for o in index[f]["objects"]} for f in fusion.FUSIONS}
    assert all(len(index[f]["objects"]) == 2 and index[f]["fusion"] == f for f in fusion.FUSIONS)
    [direct] = nfe["none"]
    assert min(nfe["bdm"]) > direct and min(nfe["dws"]) > direct, nfe
    cds = {f: scores["100pct"][f][0]["cd"] for f in fusion.FUSIONS}
    assert all(np.isfinite(v) and v > 0 for v in cds.values()) and len(set(cds.values())) == 3, cds
    assert "| Our Sampling (DWS) |" in fusion.report(scores)
