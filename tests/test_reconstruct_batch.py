"""Many images at once: ``Reconstructor.reconstruct_many`` (batched sampling that gives each photo the cloud it
gets alone) and ``pdm reconstruct DIR | GLOB`` (one model load, per-image masks and cameras beside the images,
one line per failed image, a summary table, exit 2 when any failed or nothing matched)."""

from __future__ import annotations

import glob
import json
import shutil

import numpy as np
import pytest
from PIL import Image

from pdmcli.errors import UserError
from pdmcli.geometry.pointcloud import read_cloud

# Folders of photos through the CLI, each sampled batched and one by one: the full suite's, not the quick lane's.
pytestmark = pytest.mark.slow

# ``trained_run_source`` (conftest.py): the shared tiny trained run (read only: reconstruct writes only --out).
FAST = ["--split", "100pct", "--sampler", "ddim", "--steps", "3"]


def _renders(run, n=3):
    paths = sorted(glob.glob(str(run.parent / "r2n2" / "**" / "rendering" / "00.png"), recursive=True))
    assert len(paths) >= n
    return paths[:n]


@pytest.fixture()
def photos(trained_run_source, tmp_path):
    """tmp/in: chair_0..2.png (RGBA renders) and corrupt.png (a truncated PNG)."""
    d = tmp_path / "in"
    d.mkdir()
    for i, src in enumerate(_renders(trained_run_source)):
        shutil.copy(src, d / f"chair_{i}.png")
    (d / "corrupt.png").write_bytes((d / "chair_0.png").read_bytes()[:300])
    return d


def _rec(run, sampler="ddim", steps=3):
    from pdmcli.inference.reconstructor import Reconstructor

    return Reconstructor.from_run(run, "100pct", overrides=[f"sample.sampler={sampler}", f"sample.steps={steps}"])


def _close(a, b) -> bool:
    """Equal up to float32 rounding: within 1e-6 of the cloud's scale (batched matmuls may round the last bit
    differently from a batch of one; seeding or conditioning mistakes move points by the cloud's scale)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and float(np.abs(a - b).max()) <= 1e-6 * float(np.abs(b).max())


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_batched_equals_one_by_one_with_the_same_seeds(trained_run_source, sampler):
    """The invariant that proves batching right: each photo's cloud in a batch is the one it gets alone with
    its seed, whatever its batch-mates, batch size or position (DDPM draws fresh noise every step)."""
    from pdmcli.inference.framing import frame_image

    rec = _rec(trained_run_source, sampler)
    framed = [frame_image(p) for p in _renders(trained_run_source)]
    seeds = [5, 6, 7]
    alone = [rec.reconstruct_framed(f, seed=s) for f, s in zip(framed, seeds)]
    assert all(r.dws for r in alone)                                    # the prior is fused (DWS)
    together = rec.reconstruct_many(framed, seeds=seeds, batch_size=3)
    reordered = rec.reconstruct_many(framed[::-1], seeds=seeds[::-1], batch_size=2)[::-1]
    for a, b, c in zip(alone, together, reordered):
        assert _close(b.points, a.points) and _close(c.points, a.points)
        assert b.nfe == a.nfe and b.framed is not None
    # The naive twin that must fail: another seed (or a generator shared by the batch) moves the cloud by its
    # own scale, far beyond the tolerance.
    other = rec.reconstruct_framed(framed[1], seed=5)
    assert not _close(other.points, alone[1].points)
    # One seed for all is the CLI's rule: the same as each photo alone with that seed.
    same = rec.reconstruct_many(framed, seeds=9, batch_size=3)
    assert _close(same[2].points, rec.reconstruct_framed(framed[2], seed=9).points)


def test_folder_with_a_corrupt_file(trained_run_source, photos, tmp_path, capsys):
    from pdmcli.cli import run_cli

    out = tmp_path / "out"
    capsys.readouterr()
    code = run_cli(["reconstruct", str(photos), "--run", str(trained_run_source), *FAST, "--seed", "4",
                    "--batch-size", "2", "--out", str(out)])
    cap = capsys.readouterr()
    assert code == 2
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"chair_{i}.ply" for i in range(3)] + [f"chair_{i}.preview.png" for i in range(3)])
    # One line names the failed image and the reason; one error line counts the failures.
    err = [ln for ln in cap.err.splitlines() if ln.strip()]
    named = [ln for ln in err if "corrupt.png" in ln]
    assert len(named) == 1 and named[0].startswith("failed corrupt.png: image ") and "truncated" in named[0], err
    assert err[-1] == "error: 1 of 4 images failed (each named above); the other 3 were written", err
    assert len(err) == 2, err
    # The summary lists all four with their status and point count.
    rows = {ln.split("│")[1].strip(): [c.strip() for c in ln.split("│")[2:]] for ln in cap.out.splitlines()
            if ln.count("│") >= 5 and ln.split("│")[1].strip()}
    assert rows["corrupt.png"][:2] == ["failed", "-"]
    for i in range(3):
        assert rows[f"chair_{i}.png"][:2] == ["ok", "256"], rows
    assert "3 of 4 images reconstructed" in cap.out
    # Each cloud is the one `pdm reconstruct <that photo> --seed 4` gives, and its preview shows its own crop.
    rec = _rec(trained_run_source)
    for i in range(3):
        alone = rec.reconstruct(photos / f"chair_{i}.png", seed=4)
        assert _close(read_cloud(out / f"chair_{i}.ply"), alone.points)
        prev = np.asarray(Image.open(out / f"chair_{i}.preview.png"))
        assert np.array_equal(prev[:, :224], alone.crop_rgb)


def test_glob_uses_the_masks_and_cameras_beside_each_image(trained_run_source, photos, tmp_path, capsys):
    """A quoted glob picks its images (not the sibling mask it also matches); chair_0 takes chair_0_mask.png
    instead of its alpha, chair_1 takes chair_1.json instead of the canonical camera."""
    from pdmcli.cli import run_cli

    alpha = np.asarray(Image.open(photos / "chair_0.png"))[..., 3]
    ys, xs = np.nonzero(alpha)
    box = np.zeros_like(alpha)
    box[ys.min():ys.max() + 1, xs.min():xs.max() + 1 + 20] = 255      # wider than the object: another crop
    Image.fromarray(box).save(photos / "chair_0_mask.png")
    (photos / "chair_1.json").write_text(json.dumps({"azimuth": 90.0, "elevation": 10.0, "distance_ratio": 0.9}))
    out = tmp_path / "out"
    assert run_cli(["reconstruct", str(photos / "chair_*.png"), "--run", str(trained_run_source), *FAST,
                    "--out", str(out)]) == 0
    assert sorted(p.name for p in out.glob("*.ply")) == ["chair_0.ply", "chair_1.ply", "chair_2.ply"]
    rec = _rec(trained_run_source)
    got0, got1 = read_cloud(out / "chair_0.ply"), read_cloud(out / "chair_1.ply")
    assert _close(got0, rec.reconstruct(photos / "chair_0.png", mask=photos / "chair_0_mask.png").points)
    assert not _close(got0, rec.reconstruct(photos / "chair_0.png").points)
    assert _close(got1, rec.reconstruct(photos / "chair_1.png", camera=photos / "chair_1.json").points)
    assert not _close(got1, rec.reconstruct(photos / "chair_1.png").points)


@pytest.mark.parametrize("case", ["empty-glob", "empty-folder", "mask-option", "out-is-a-ply"])
def test_refused_before_the_model_loads(tmp_path, photos, case, capsys):
    """One error line, exit 2, nothing written; the run holds no model, so a check that ran after loading
    would report that instead."""
    from pdmcli.cli import run_cli

    empty_run = tmp_path / "no_model"
    empty_run.mkdir()
    out = tmp_path / "out"
    target, extra, want = str(photos / "*.jpg"), [], "no image matched"
    if case == "empty-folder":
        (tmp_path / "nothing").mkdir()
        target = str(tmp_path / "nothing")
    elif case == "mask-option":
        target, extra, want = str(photos), ["--mask", str(photos / "chair_0.png")], "--mask is for one image"
    elif case == "out-is-a-ply":
        target, want = str(photos), "--out is an output folder"
    dest = str(tmp_path / "x.ply") if case == "out-is-a-ply" else str(out)
    capsys.readouterr()
    code = run_cli(["reconstruct", target, "--run", str(empty_run), *FAST, *extra, "--out", dest])
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: ") and want in lines[0], lines
    assert not out.exists() and not (tmp_path / "x.ply").exists()


def test_find_images_and_output_names(tmp_path):
    """Pure file logic: sorted images of a folder without masks and previews; a recursive glob mirrors the
    sub-folders below the common folder; two images that would write one file are refused."""
    from pdmcli.inference.batch_plan import find_images, is_batch, plan_jobs

    d = tmp_path / "in"
    (d / "a").mkdir(parents=True)
    (d / "b").mkdir()
    for name in ("z.png", "y.JPG", "y_mask.png", "y.mask.png", "z.preview.png", "notes.txt", "a/x.webp",
                 "b/x.tif"):
        (d / name).write_bytes(b"")
    assert [p.name for p in find_images([d])] == ["y.JPG", "z.png"]
    assert is_batch([d]) and is_batch([str(d / "*.png")]) and is_batch([d / "z.png", d / "y.JPG"])
    assert not is_batch([d / "z.png"]) and not is_batch([d / "missing.png"])
    deep = find_images([str(d / "**" / "x.*")])
    jobs = plan_jobs(deep, tmp_path / "out")
    assert [j.out for j in jobs] == [tmp_path / "out" / "a" / "x.ply", tmp_path / "out" / "b" / "x.ply"]
    assert [j.name for j in jobs] == ["a/x.webp", "b/x.tif"]
    flat = plan_jobs(find_images([d]), None)
    assert [j.out for j in flat] == [d / "y.ply", d / "z.ply"] and flat[0].mask == d / "y_mask.png"
    (d / "z.jpg").write_bytes(b"")
    with pytest.raises(UserError, match="would both be written to"):
        plan_jobs(find_images([d]), tmp_path / "out")
