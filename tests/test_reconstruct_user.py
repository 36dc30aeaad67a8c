"""A new user's ``pdm reconstruct`` (issue 25): what the model sees of a photo, what is asked and said.

* only the masked object reaches the model: the same render on two different backgrounds with the same mask
  gives the same crop and the same cloud, bit for bit (a Pix3D model, trained on photos, keeps them);
* a model trained with categories asks for ``--category`` before the photo is segmented; batch mode takes a
  category per image (``<stem>.json``, the folder's name) and refuses a batch where none has one;
* ``--run`` takes the demo's folder; the split defaults to the largest trained fraction, an unfinished one
  does not count; each choice is said in one line;
* ``--sampler ddpm`` without ``--steps`` runs DDPM's 1000 steps and says so;
* doubtful automatic masks get one warning line naming ``--bbox`` / ``--mask``;
* replaced files and a stale automatic mask are named; the batch bars advance within a sampler call.
"""

from __future__ import annotations

import glob
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from pdmcli.cli import run_cli
from pdmcli.errors import UserError

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def labelled_ckpt() -> Path:
    """A tiny model that embeds the category (airplane, car, chair): the rows about --category (the shipped
    demo weights let the photo decide and take none)."""
    from builders.trained_run import build_labelled_checkpoint

    return build_labelled_checkpoint()

FAST = ["--sampler", "ddim", "--steps", "3"]


def _render(run) -> Path:
    return Path(sorted(glob.glob(str(run.parent / "r2n2" / "**" / "rendering" / "00.png"), recursive=True))[0])


def _composite(rgba: np.ndarray, background: np.ndarray) -> np.ndarray:
    """The render's pixels where its alpha is > 0 (the mask), ``background`` elsewhere: the same object pixels
    on any background (a soft edge would blend the background into the object's own pixels)."""
    return np.where(rgba[..., 3:] > 0, rgba[..., :3], background).astype(np.uint8)


def _run(argv, capsys) -> tuple[int, list[str], list[str]]:
    capsys.readouterr()
    code = run_cli(argv)
    cap = capsys.readouterr()
    return code, cap.out.splitlines(), [ln for ln in cap.err.splitlines() if ln.strip()]


# ----------------------------------------------------------------------------------------- the background
def test_the_background_does_not_reach_the_model(trained_run_source):
    """Invariant: one object, one mask, two backgrounds (black as in the training renders, a textured one)
    -> the same 224 crop and the same cloud, bit for bit. The photo differs outside the mask by up to 255."""
    from pdmcli.inference.framing import frame_image
    from pdmcli.inference.reconstructor import Reconstructor

    rgba = np.asarray(Image.open(_render(trained_run_source)).convert("RGBA"))
    mask = rgba[..., 3] > 0
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, rgba.shape[:2] + (3,), dtype=np.uint8)
    on_black, on_texture = _composite(rgba, np.zeros_like(texture)), _composite(rgba, texture)
    assert np.abs(on_black.astype(int) - on_texture.astype(int))[~mask].max() > 200
    rec = Reconstructor.from_run(trained_run_source, "100pct", overrides=["sample.sampler=ddim", "sample.steps=3"])
    assert rec.fill == "black"                       # an R2N2-trained model: renders on black
    a = rec.reconstruct(on_black, mask=mask, seed=1)
    b = rec.reconstruct(on_texture, mask=mask, seed=1)
    assert np.array_equal(a.crop_rgb, b.crop_rgb)
    assert np.array_equal(a.points.numpy(), b.points.numpy())
    # What the fill does: outside the mask the crop is black (0), inside it is the photo.
    assert a.crop_rgb[~a.framed.crop_mask].max() <= a.crop_rgb[a.framed.crop_mask].max()
    # A model trained on photos (Pix3D) keeps the background: the crops then differ.
    kept = [frame_image(img, mask=mask, fill="photo").crop_rgb for img in (on_black, on_texture)]
    assert not np.array_equal(kept[0], kept[1])


# ----------------------------------------------------------------------------------------- categories
def test_the_category_is_asked_before_the_photo_is_segmented(trained_run_source, labelled_ckpt, capsys, monkeypatch,
                                                               tmp_path):
    import pdmcli.imaging.segmentation as segmentation

    calls = []
    monkeypatch.setattr(segmentation, "segment_object", lambda *a, **k: calls.append(1) or 1 / 0)
    photo = tmp_path / "opaque.png"
    Image.fromarray(np.asarray(Image.open(_render(trained_run_source)).convert("RGB"))).save(photo)
    code, out, err = _run(["reconstruct", str(photo), "--checkpoint", str(labelled_ckpt), "--out",
                           str(tmp_path / "o.ply")], capsys)
    assert code == 2 and len(err) == 1 and "--category NAME (one of airplane, car, chair)" in err[0], err
    assert calls == [] and not (tmp_path / "o.ply").exists()


def test_a_model_without_categories_takes_none(trained_run_source, capsys, tmp_path):
    out = tmp_path / "o.ply"
    code, lines, err = _run(["reconstruct", str(_render(trained_run_source)), "--run", str(trained_run_source),
                             *FAST, "--category", "chair", "--out", str(out)], capsys)
    assert code == 0 and err == [] and out.is_file()
    assert "--category chair is not used: this model has no category embedding (the image decides)" in lines


def test_batch_categories_per_image(labelled_ckpt, capsys, tmp_path):
    """With a model that embeds the category: a.png in photos/chair/ takes "chair" from its folder, b.png takes
    "car" from b.json, c.png has none and fails alone; a's cloud is the one `--category chair` gives it alone,
    b's differs from its cloud as a chair (the category reached the model)."""
    from pdmcli.inference.reconstructor import Reconstructor

    src = _synthetic_rgba()
    root = tmp_path / "photos"
    (root / "chair").mkdir(parents=True)
    for path in (root / "chair" / "a.png", root / "b.png", root / "c.png"):
        Image.fromarray(src).save(path)
    (root / "b.json").write_text(json.dumps({"category": "car"}))
    out = tmp_path / "clouds"
    code, lines, err = _run(["reconstruct", f"{root}/**/*.png", "--checkpoint", str(labelled_ckpt), *FAST,
                             "--seed", "2", "--out", str(out)], capsys)
    assert code == 2, err
    failed = [ln for ln in err if ln.startswith("failed ")]
    assert len(failed) == 1 and failed[0].startswith("failed c.png: no category (the model needs one)"), err
    rec = Reconstructor.from_checkpoint(labelled_ckpt, overrides=["sample.sampler=ddim", "sample.steps=3"])
    from pdmcli.geometry.pointcloud import read_cloud

    alone = rec.reconstruct(root / "chair" / "a.png", category="chair", seed=2).points.numpy()
    assert np.allclose(read_cloud(out / "chair" / "a.ply"), alone, atol=1e-5)
    as_chair = rec.reconstruct(root / "b.png", category="chair", seed=2).points.numpy()
    as_car = rec.reconstruct(root / "b.png", category="car", seed=2).points.numpy()
    got_b = read_cloud(out / "b.ply")
    # The tiny model barely moved from its initialisation: the label shifts its cloud by ~5e-4, 40x more than
    # batching does (float rounding, < 1e-5).
    assert np.abs(got_b - as_car).max() < 1e-5 and np.abs(got_b - as_chair).max() > 1e-4
    # No category anywhere: the whole batch is refused before any work, in one line.
    shutil.rmtree(out)
    (root / "b.json").unlink()
    shutil.move(root / "chair" / "a.png", root / "a.png")
    code, lines, err = _run(["reconstruct", str(root), "--checkpoint", str(labelled_ckpt), "--out", str(out)], capsys)
    assert code == 2 and len(err) == 1 and "none of the 3 images has one: pass --category NAME" in err[0], err
    assert not out.exists()


def _synthetic_rgba() -> np.ndarray:
    """A chair-like RGBA silhouette (seat, back, legs) when no demo render is at hand."""
    img = np.zeros((96, 96, 4), np.uint8)
    img[40:50, 25:70] = (180, 140, 90, 255)     # seat
    img[10:40, 25:32] = (170, 130, 80, 255)     # back
    for x in (26, 66):
        img[50:85, x:x + 3] = (120, 90, 60, 255)  # legs
    return img


# ----------------------------------------------------------------------------------------- run and split
def _demo_folder(tmp_path, trained_run_source) -> Path:
    """A pdm demo --out folder: demo.json, the trained run as run/, a second split 10pct (the same checkpoint)."""
    demo = tmp_path / "demo"
    shutil.copytree(trained_run_source, demo / "run", ignore=shutil.ignore_patterns(".lock"))
    (demo / "demo.json").write_text('{"plan": {}}')
    shutil.copytree(demo / "run" / "100pct" / "recon", demo / "run" / "10pct" / "recon")
    return demo


def test_the_demo_folder_and_the_largest_trained_split(trained_run_source, tmp_path, capsys):
    from pdmcli.rundir import RunDir

    demo = _demo_folder(tmp_path, trained_run_source)
    assert RunDir(demo / "run").trained_splits() == ["10pct", "100pct"]
    out = tmp_path / "o.ply"
    code, lines, err = _run(["reconstruct", str(_render(trained_run_source)), "--run", str(demo), *FAST,
                             "--out", str(out)], capsys)
    assert code == 0 and err == [], err
    assert f"{demo} is the folder of pdm demo: using its run {demo / 'run'}" in lines
    assert any(ln.startswith("using split 100pct, the largest trained fraction") and "10pct" in ln for ln in lines)
    explicit = tmp_path / "e.ply"
    assert run_cli(["reconstruct", str(_render(trained_run_source)), "--run", str(demo / "run"), "--split",
                    "100pct", *FAST, "--out", str(explicit)]) == 0
    from pdmcli.geometry.pointcloud import read_cloud

    assert np.array_equal(read_cloud(out), read_cloud(explicit))
    # An unfinished training of the larger split does not count: the finished 10pct is the best.
    man = json.loads((demo / "run" / "manifest.json").read_text())
    man["stages"]["train:100pct:recon"]["status"] = "interrupted"
    (demo / "run" / "manifest.json").write_text(json.dumps(man))
    assert RunDir(demo / "run").trained_splits() == ["10pct"]


def test_ddpm_without_steps_runs_its_own_1000(trained_run_source):
    from pdmcli.errors import cli_wording
    from pdmcli.inference.reconstructor import Reconstructor

    base = Reconstructor.from_run(trained_run_source, "100pct")          # the run's config: ddim, 10 steps
    assert base.steps == 10 and not any("sampler" in n for n in base.notes)
    ddpm = Reconstructor.from_run(trained_run_source, "100pct", sampler="ddpm")
    assert ddpm.sample_cfg.sampler == "ddpm" and ddpm.steps == 1000
    assert any(n.startswith("sampler ddpm without steps: 1000 steps, DDPM's default") for n in ddpm.notes)
    assert any(cli_wording(n).startswith("--sampler ddpm without --steps: 1000 steps") for n in ddpm.notes)
    assert Reconstructor.from_run(trained_run_source, "100pct", sampler="ddpm", steps=7).steps == 7
    assert Reconstructor.from_run(trained_run_source, "100pct", sampler="ddim").steps == 10   # its own config
    sde = Reconstructor.from_run(trained_run_source, "100pct", sampler="dpm-sde")
    assert sde.sample_cfg.sampler == "dpm-sde" and sde.steps == 25
    assert any(n.startswith("sampler dpm-sde without steps: 25 steps, DPM-SDE's default") for n in sde.notes)


# ----------------------------------------------------------------------------------------- doubtful masks
def _scene(draw) -> np.ndarray:
    img = np.full((200, 240, 3), (200, 205, 210), np.uint8)
    img += np.random.default_rng(0).integers(0, 6, img.shape, dtype=np.uint8)
    draw(img)
    return img


@pytest.mark.parametrize("name,draw,reason", [
    ("centred", lambda im: im.__setitem__((slice(60, 140), slice(80, 160)), (160, 40, 30)), None),
    ("close-up", lambda im: im.__setitem__((slice(20, 185), slice(20, 220)), (160, 40, 30)), "% of the frame"),
    ("two objects", lambda im: (im.__setitem__((slice(60, 140), slice(20, 90)), (160, 40, 30)),
                                im.__setitem__((slice(60, 140), slice(150, 210)), (160, 40, 30))),
     "1 other large region left out"),
    ("edge to edge", lambda im: im.__setitem__((slice(70, 130), slice(7, 233)), (160, 40, 30)),
     "it reaches 2 edges of the frame"),
], ids=["centred", "close-up", "two-objects", "edge-to-edge"])
def test_doubtful_automatic_masks_are_flagged(name, draw, reason):
    from pdmcli.imaging.segmentation import segment_object

    seg = segment_object(_scene(draw))
    if reason is None:
        assert seg.warnings == () and seg.doubt() is None
    else:
        assert any(reason in w for w in seg.warnings), seg.warnings


def test_a_doubtful_mask_prints_one_warning_naming_bbox_and_mask(trained_run_source, tmp_path, capsys):
    photo = tmp_path / "close.png"
    Image.fromarray(_scene(lambda im: im.__setitem__((slice(20, 185), slice(20, 220)), (160, 40, 30)))).save(photo)
    code, lines, err = _run(["reconstruct", str(photo), "--run", str(trained_run_source), "--split", "100pct",
                             *FAST, "--out", str(tmp_path / "o.ply")], capsys)
    assert code == 0 and len(err) == 1, err
    assert err[0].startswith("warning: the automatic mask looks wrong (") and "--bbox" in err[0] and \
        "--mask FILE" in err[0] and str(tmp_path / "o.automask.png") in err[0]


# ----------------------------------------------------------------------------------------- outputs said
def test_replaced_outputs_and_a_stale_automask_are_named(trained_run_source, tmp_path, capsys):
    render = _render(trained_run_source)
    photo = tmp_path / "p.png"
    Image.fromarray(np.asarray(Image.open(render).convert("RGB"))).save(photo)   # opaque: segmented
    argv = ["reconstruct", str(photo), "--run", str(trained_run_source), "--split", "100pct", *FAST]
    code, first, _ = _run(argv, capsys)
    assert code == 0 and not any(ln.startswith("replaced") for ln in first)
    code, second, _ = _run(argv, capsys)
    assert code == 0 and f"replaced the earlier {tmp_path / 'p.ply'}, {tmp_path / 'p.preview.png'}, " \
        f"{tmp_path / 'p.automask.png'}" in second
    mask = tmp_path / "m.png"
    Image.fromarray(((np.asarray(Image.open(render))[..., 3] > 0) * 255).astype(np.uint8)).save(mask)
    code, third, _ = _run(argv + ["--mask", str(mask)], capsys)
    assert code == 0 and any(f"{tmp_path / 'p.automask.png'} is from an earlier run and was not used" in ln
                             for ln in third)
    # ...unless that file is the --mask itself (the README's "edit it and pass it as --mask").
    code, fourth, _ = _run(argv + ["--mask", str(tmp_path / "p.automask.png")], capsys)
    assert code == 0 and not any("is from an earlier run" in ln for ln in fourth)


def test_the_batch_bars_advance_within_one_sampler_call(trained_run_source, tmp_path):
    from pdmcli.inference.batch_plan import find_images, plan_jobs
    from pdmcli.inference.batch_run import reconstruct_jobs
    from pdmcli.inference.reconstructor import Reconstructor

    d = tmp_path / "in"
    d.mkdir()
    for i in range(3):
        shutil.copy(_render(trained_run_source), d / f"c{i}.png")
    rec = Reconstructor.from_run(trained_run_source, "100pct", overrides=["sample.sampler=ddim", "sample.steps=4"])
    framed, sampled = [], []
    jobs = plan_jobs(find_images([d]), tmp_path / "out")
    results = list(reconstruct_jobs(rec, jobs, lambda res, job: {}, batch_size=2, on_framed=framed.append,
                                    on_sampled=sampled.append))
    assert all(r.ok for r in results) and framed == [1, 2, 3]
    assert sampled == sorted(sampled) and sampled[-1] == 3
    assert any(0 < v < 2 and v != 1 for v in sampled)          # fractions while the first batch of 2 samples
    assert 2 in sampled and any(2 < v < 3 for v in sampled)


def test_library_refuses_a_missing_category_without_touching_the_photo(labelled_ckpt):
    from pdmcli.inference.reconstructor import Reconstructor

    rec = Reconstructor.from_checkpoint(labelled_ckpt)
    assert rec.needs_category and rec.categories == ["airplane", "car", "chair"]
    with pytest.raises(UserError, match="pass the photo's category with category NAME"):
        rec.reconstruct(Path("/no/such/photo.png"))          # refused before the (missing) file is read


# ----------------------------------------------------------------------------------------- an R2N2 row's camera
def test_a_render_with_its_r2n2_row_is_shown_whole_with_the_training_camera(trained_run_source):
    """Invariant: a render framed with its own metadata row (``--camera`` azimuth/elevation/distance_ratio) is
    shown whole (not reframed, FILL), with the row's camera at 224 (the intrinsics the model was trained
    with), and the object's ground-truth points project onto the object in the crop. The twin: the reframed
    crop with the row taken as its camera (the old framing) misses."""
    from pdmcli.data.dataset import PointCloudDataset
    from pdmcli.data.r2n2 import read_metadata_row
    from pdmcli.geometry.cameras import camera_from_r2n2
    from pdmcli.inference.framing import frame_image
    from builders.pix3d_files import points_in_mask

    ds = PointCloudDataset(trained_run_source / "data", "test")
    row = ds.rows[0]
    _, synset, obj, view = row["source_id"].split("/")
    rdir = trained_run_source.parent / "r2n2" / "ShapeNetRendering" / synset / obj / "rendering"
    az, el, ratio = read_metadata_row(rdir, int(view), row["source_id"])
    framed = frame_image(rdir / f"{view}.png", camera={"azimuth": az, "elevation": el, "distance_ratio": ratio})
    assert tuple(framed.crop) == (0.0, 0.0, 137.0, 224)              # the whole render
    trained = camera_from_r2n2(az, el, ratio, image_size=224, dtype=torch.float64)   # as the R2N2 loader
    assert torch.equal(framed.camera.K, trained.K) and torch.equal(framed.camera.R, trained.R)
    z = np.load(trained_run_source / "data" / row["file"])       # normalised points: back to the object's frame
    points = z["points"].astype(np.float64) * z["norm_scale"] + z["norm_mean"]

    def share(cam, mask):
        return points_in_mask(points, cam.R[0].numpy(), cam.T[0].numpy(), cam.K[0].numpy(), mask)

    got = share(framed.camera, framed.crop_mask)
    assert got >= 0.95
    pixels = np.asarray(Image.open(rdir / f"{view}.png").convert("RGBA"))   # an array: no row found beside it
    reframed = frame_image(pixels)                                  # FILL crop (no camera: the canonical one)
    assert abs(reframed.crop.side - 137) > 5
    assert share(trained, reframed.crop_mask) < 0.9 * got


def test_a_shapenet_render_given_without_a_camera_takes_its_own_row(trained_run_source, tmp_path):
    """``.../rendering/00.png`` with rendering_metadata.txt beside it: its row 0 is the camera (said in one
    line), exactly as if given with --camera; the same pixels elsewhere get the canonical camera."""
    from pdmcli.data.r2n2 import read_metadata_row
    from pdmcli.inference.framing import frame_image

    render = _render(trained_run_source)
    az, el, ratio = read_metadata_row(render.parent, 0, "render")
    found = frame_image(render)
    given = frame_image(render, camera={"azimuth": az, "elevation": el, "distance_ratio": ratio})
    assert torch.equal(found.camera.K, given.camera.K) and torch.equal(found.camera.T, given.camera.T)
    assert found.crop == given.crop and found.camera_note.startswith("camera: the render's own R2N2 row (")
    assert f"row 0: azimuth {az:g}" in found.camera_note and given.camera_note is None
    elsewhere = tmp_path / "00.png"
    shutil.copy(render, elsewhere)
    canonical = frame_image(elsewhere)
    assert canonical.camera_note is None and canonical.crop != found.crop
    assert not torch.equal(canonical.camera.T, found.camera.T)


def test_a_render_of_the_run_is_sampled_as_pdm_sample_samples_it(trained_run_source, tmp_path, capsys):
    """The photo path is the evaluation path: each test render of the run, given to ``pdm reconstruct`` with
    neither a camera nor a category, is recognised as its record (one line says so) and gives, bit for bit,
    the cloud the sample loop draws for that object from its preprocessed record (a batch of one each: the
    same image, mask, camera, normalisation, prior and seed). The same render copied elsewhere is a photo like
    any other: another seed, so another cloud."""
    from pdmcli.data.dataset import PointCloudDataset, batch_to, collate
    from pdmcli.diffusion.seeding import generator_for
    from pdmcli.geometry.pointcloud import read_cloud
    from pdmcli.inference.reconstructor import Reconstructor, cpu_threads
    from pdmcli.stages.reconstruct import STAGE

    run = trained_run_source
    test = PointCloudDataset(run / "data", "test")
    rec = Reconstructor.from_run(run, "100pct")
    assert rec.pipeline.fused                        # the split's prior is fused, as pdm sample does
    for i, row in enumerate(test.rows):
        _, synset, obj, view = row["source_id"].split("/")
        render = run.parent / "r2n2" / "ShapeNetRendering" / synset / obj / "rendering" / f"{view}.png"
        res = STAGE.reconstruct(render, run=run, out=tmp_path / f"{row['uid']}.ply")
        assert f"this is the render of test object {row['uid']}" in capsys.readouterr().out
        batch = batch_to(collate([test[i]]), rec.device)
        cond, pcond = rec.pipeline.conditions(batch)
        with cpu_threads(rec.threads):               # as pdm reconstruct samples (threads change the rounding)
            want = rec.pipeline.sample(cond, [generator_for(rec.sample_cfg.seed, row["uid"])], prior_cond=pcond)
        assert np.array_equal(read_cloud(res["ply"]), want.points[0].float().numpy())
    elsewhere = tmp_path / "copy" / "rendering" / f"{view}.png"
    elsewhere.parent.mkdir(parents=True)
    shutil.copy(render, elsewhere)
    shutil.copy(render.parent / "rendering_metadata.txt", elsewhere.parent)
    photo = rec.reconstruct(elsewhere)
    assert photo.framed.known is None and not np.array_equal(photo.points.numpy(), want.points[0].numpy())


def test_a_photo_is_normalised_as_the_data_normalises_its_category(tmp_path):
    """R2N2 normalises each category by its own statistics: a photo of a category gets exactly the (mean,
    scale) its test objects got (float64, from the datacard), an unknown one the mean of the categories' (not
    the first category's, which made every other category's cloud 25 % too tall), and a checkpoint trained
    there stores the same table."""
    from pdmcli.data.config import DataConfig
    from pdmcli.data.photo_normalization import check_normalization, photo_normalization, pick
    from pdmcli.data.preprocess import preprocess
    from pdmcli.data.synth import synthesize

    synthesize(tmp_path / "r2n2", "r2n2", categories=("chair", "airplane"), per_category=5, seed=0, views=1)
    preprocess("r2n2", tmp_path / "r2n2", tmp_path / "data", cfg=DataConfig(num_points=256))
    card = json.loads((tmp_path / "data" / "datacard.json").read_text())["normalization"]["per_split"]
    norm = photo_normalization(tmp_path / "data")
    assert check_normalization(norm)
    for cat in ("airplane", "chair"):
        assert pick(norm, cat) == {"mean": card[cat]["test"]["mean"], "scale": card[cat]["test"]["scale"]}
        assert pick(norm, cat, "train") == {"mean": card[cat]["train"]["mean"], "scale": card[cat]["train"]["scale"]}
    assert pick(norm, "airplane")["scale"] != pick(norm, "chair")["scale"]
    typical = pick(norm, None)
    assert typical["scale"] == pytest.approx((card["airplane"]["test"]["scale"] + card["chair"]["test"]["scale"]) / 2)
    assert typical["mean"] == pytest.approx([(a + c) / 2 for a, c in zip(card["airplane"]["test"]["mean"],
                                                                          card["chair"]["test"]["mean"])])
    assert pick(norm, "sofa") == typical                      # a category the data does not know: typical
    assert not check_normalization({**norm, "categories": {"chair": {"mean": [0, 0], "scale": 1.0}}})


def test_the_library_samples_on_the_configs_threads_and_words_its_notes(trained_run_source, tmp_path,
                                                                        monkeypatch):
    """The Python API behaves as the CLI: sampling runs on ``sample.threads`` (else the run's ``threads``), set
    for the call and restored after it, and its notes name arguments as the library's (no raw option marks)."""
    from pdmcli.inference.reconstructor import Reconstructor

    run = _demo_folder(tmp_path, trained_run_source) / "run"         # two trained splits: a note with --split
    before = torch.get_num_threads()
    rec = Reconstructor.from_run(run, overrides=["sample.threads=1", "sample.steps=2"])
    assert rec.steps == 2 and rec.threads == 1
    assert rec.notes and all("\u27ea" not in n for n in rec.notes), rec.notes
    assert any("split to choose" in n for n in rec.notes), rec.notes
    seen = []
    sample = rec.pipeline.sample
    monkeypatch.setattr(rec.pipeline, "sample", lambda *a, **k: (seen.append(torch.get_num_threads()),
                                                                  sample(*a, **k))[1])
    rec.reconstruct(_render(trained_run_source), seed=1)
    assert seen == [1] and torch.get_num_threads() == before
    assert Reconstructor.from_run(run, overrides=["sample.threads=0", "threads=3"]).threads == 3


def test_importing_the_package_lets_openmp_threads_sleep():
    """``import pdmcli`` (before torch) sets OMP_WAIT_POLICY=PASSIVE as the CLI does, unless the user set it."""
    import os
    import subprocess
    import sys

    code = "import os, pdmcli; print(os.environ.get('OMP_WAIT_POLICY'))"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "PASSIVE"
    out = subprocess.run([sys.executable, "-c", code], env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ACTIVE"


def test_steps_given_as_an_override_hold_with_another_sampler(trained_run_source):
    """``Reconstructor.from_checkpoint(..., overrides=["sample.steps=5"], sampler="ddpm")``: 5 steps, as
    ``--steps 5 --sampler ddpm`` (the sampler's own default replaced the override's steps before)."""
    from pdmcli.inference.reconstructor import Reconstructor

    ckpt = trained_run_source / "100pct" / "recon"
    assert Reconstructor.from_checkpoint(ckpt, overrides=["sample.steps=5"], sampler="ddpm").steps == 5
    assert Reconstructor.from_checkpoint(ckpt, sampler="ddpm", steps=5).steps == 5
    assert Reconstructor.from_checkpoint(ckpt, sampler="ddpm").steps == 1000          # DDPM's own, with a note
