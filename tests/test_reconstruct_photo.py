"""``pdm reconstruct`` on photos without alpha (the automatic GrabCut mask, saved beside the cloud) and with
``--mesh`` (a mesh beside the cloud): issue #16's "a demo render and a photo-like image without alpha both
reconstruct to a cloud and a mesh".

The photo-like image is the tiny run's first chair render composited (by its alpha) on a wood-grain texture
with pixel noise, saved as an RGB JPEG: the true silhouette is the render's alpha. Measured here (GrabCut's
border model, OpenCV 5.1, seed 0): IoU 0.835 for the JPEG, 0.842 PNG, 0.794 grey and 16-bit grey, 0.846 CMYK
JPEG, 0.838 for the JPEG stored rotated with EXIF orientation 6; the bounds below leave about 0.05 of margin.
(A busier, multicoloured background does worse: 0.39-0.85 on the three first renders.)
"""

from __future__ import annotations

import glob
import shutil

import numpy as np
import pytest
from PIL import Image

from pdmcli.geometry.pointcloud import read_cloud

# Whole photo -> GrabCut -> cloud -> mesh pipelines through the CLI: the full suite's, not the quick lane's.
pytestmark = pytest.mark.slow

# ``trained_run`` (conftest.py): this test's own copy of the shared tiny trained run, renders beside it.
FAST = ["--split", "100pct", "--sampler", "ddim", "--steps", "5"]
#: IoU of the automatic mask with the true silhouette (measured 0.835 for the JPEG; module docstring).
IOU_JPEG = 0.78
#: Grey / 16-bit grey lose the hue GrabCut's colour models use (measured 0.794).
IOU_GREY = 0.74


def _cd(a, b) -> float:
    """Two-sided Chamfer distance: mean nearest-neighbour distance a->b plus b->a (not squared)."""
    from scipy.spatial import cKDTree

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def _composite(rgba: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: the render over a wood-grain texture with noise (seeded), blended by its alpha."""
    H, W = rgba.shape[:2]
    yy, xx = np.mgrid[0:H, 0:W]
    grain = 150 + 40 * np.sin(xx / 3.0 + 2 * np.sin(yy / 17.0))
    bg = np.stack([grain + 40, grain, grain * 0.6], -1) + np.random.default_rng(0).normal(0, 8, (H, W, 3))
    al = rgba[..., 3:4] / 255.0
    return np.round(rgba[..., :3] * al + np.clip(bg, 0, 255) * (1 - al)).astype(np.uint8)


def _iou(a, b) -> float:
    a, b = np.asarray(a) != 0, np.asarray(b) != 0
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture()
def photos(trained_run, tmp_path):
    """tmp/render.png (the RGBA render), tmp/photo.jpg (it composited, RGB, no alpha) and the silhouette."""
    src = sorted(glob.glob(str(trained_run.parent / "r2n2" / "**" / "rendering" / "00.png"), recursive=True))[0]
    rgba = np.asarray(Image.open(src).convert("RGBA"))
    Image.fromarray(rgba).save(tmp_path / "render.png")
    Image.fromarray(_composite(rgba)).save(tmp_path / "photo.jpg", quality=90)
    return tmp_path / "render.png", tmp_path / "photo.jpg", rgba[..., 3] > 0


def _run(argv, capsys):
    from pdmcli.cli import run_cli

    capsys.readouterr()
    code = run_cli(argv)
    cap = capsys.readouterr()
    return code, cap.out, [ln for ln in cap.err.splitlines() if ln.strip()]


def test_render_with_alpha_gives_a_cloud_and_a_mesh(trained_run, photos, tmp_path, capsys, needs_open3d):
    """(1) Alpha render -> cloud + mesh; the mesh is the library's mesh (default method) of that very cloud, its
    surface lies on the cloud (CD of 2048 surface samples to the cloud: 6.19 measured, bound 6.9; to the cloud of
    another seed: 7.58; the 6-step model's cloud is a blob, so the alpha shape falls back to its closed hull),
    and no automatic mask is written (the alpha is the mask)."""
    import trimesh

    from pdmcli.geometry.meshing import mesh_from_cloud, sample_mesh_surface

    render, _, _ = photos
    out = tmp_path / "o" / "chair.ply"
    code, stdout, err = _run(["reconstruct", str(render), "--run", str(trained_run), *FAST, "--seed", "3",
                              "--mesh", "--out", str(out)], capsys)
    assert code == 0 and err == [], err
    assert sorted(p.name for p in out.parent.iterdir()) == ["chair.mesh.ply", "chair.ply", "chair.preview.png"]
    assert "segmented" not in stdout and "mesh " in stdout
    cloud = read_cloud(out)
    mesh = trimesh.load(out.with_suffix(".mesh.ply"), process=False)
    assert len(mesh.faces) > 0 and np.isfinite(mesh.vertices).all()
    again = mesh_from_cloud(cloud)                                    # the default method, deterministic
    assert np.allclose(mesh.vertices, again.vertices, atol=1e-5) and np.array_equal(mesh.faces, again.faces)
    surface = sample_mesh_surface(mesh, 2048, 0)
    other = _cloud_of_seed(trained_run, render, 4)
    assert _cd(surface, cloud) < 6.9 < _cd(surface, other), (_cd(surface, cloud), _cd(surface, other))


def _cloud_of_seed(run, image, seed):
    from pdmcli.inference.reconstructor import Reconstructor

    rec = Reconstructor.from_run(run, "100pct", overrides=["sample.sampler=ddim", "sample.steps=5"])
    return rec.reconstruct(image, seed=seed).points.numpy()


def test_photo_without_alpha_is_segmented_and_meshed(trained_run, photos, tmp_path, capsys, needs_open3d):
    """(2) The composite JPEG: one line says it was segmented, the mask it used is saved (IoU with the true
    silhouette >= IOU_JPEG), the crop is the alpha render's (the whole-image fallback's is not), and the cloud
    is close to the alpha render's with the same seed: CD 0.65 measured, bound 1.5, against 5.24 for the
    alpha render with another seed. (With the 6-step tiny model the cloud barely depends on the image, so the
    crop and the mask carry the check; the seed is what moves the cloud.)"""
    from pdmcli.inference.framing import square_crop
    from pdmcli.imaging.segmentation import segment_object

    render, photo, truth = photos
    out = tmp_path / "o" / "photo.ply"
    code, stdout, err = _run(["reconstruct", str(photo), "--run", str(trained_run), *FAST, "--seed", "3",
                              "--mesh", "--mesh-format", "obj", "--out", str(out)], capsys)
    assert code == 0 and err == [], err
    automask = out.with_suffix(".automask.png")
    assert sorted(p.name for p in out.parent.iterdir()) == [
        "photo.automask.png", "photo.mesh.obj", "photo.ply", "photo.preview.png"]
    said = [ln for ln in stdout.splitlines() if "segmented the object with GrabCut" in ln]
    assert len(said) == 1 and f"mask saved to {automask}" in " ".join(stdout.split()), stdout
    mask = np.asarray(Image.open(automask))
    assert mask.dtype == np.uint8 and set(np.unique(mask)) == {0, 255} and mask.shape == truth.shape
    assert _iou(mask, truth) >= IOU_JPEG, _iou(mask, truth)
    # The saved mask is exactly what was used: passing it back as --mask gives the very same cloud.
    again = tmp_path / "again" / "photo.ply"
    assert _run(["reconstruct", str(photo), "--run", str(trained_run), *FAST, "--seed", "3", "--mask",
                 str(automask), "--out", str(again)], capsys)[0] == 0
    assert np.array_equal(read_cloud(again), read_cloud(out)) and not again.with_suffix(".automask.png").exists()
    # What the model saw: the crop around the object, as for the alpha render; the whole image is another.
    want = square_crop(truth)
    got = square_crop(mask)
    assert abs(got.side - want.side) < 0.05 * want.side
    assert abs(got.x0 - want.x0) < 0.05 * want.side and abs(got.y0 - want.y0) < 0.05 * want.side
    whole = square_crop(np.ones_like(truth))
    assert abs(whole.side - want.side) > 0.3 * want.side
    alpha_cloud = _cloud_of_seed(trained_run, render, 3)
    assert _cd(read_cloud(out), alpha_cloud) < 1.5 < _cd(read_cloud(out), _cloud_of_seed(trained_run, render, 4))
    mesh_text = out.with_suffix(".mesh.obj").read_text()
    assert mesh_text.count("\nf ") > 0 and mesh_text.count("\nv ") > 0
    # Deterministic segmentation (OpenCV's RNG seeded): the library on the decoded photo gives the same mask.
    from pdmcli.imaging.images import load_photo

    assert np.array_equal(segment_object(load_photo(photo).rgb).mask, mask == 255)


@pytest.mark.parametrize("kind", ["png", "grey", "grey16", "cmyk", "exif"])
def test_formats_and_exif_orientation_are_segmented(photos, tmp_path, kind):
    """Every photo kind frames with an automatic mask close to the silhouette; a JPEG stored rotated with EXIF
    orientation 6 is segmented upright (the naive reading, without the orientation, is the rotated photo and
    its mask misses the silhouette)."""
    from pdmcli.imaging.images import load_image
    from pdmcli.inference.framing import frame_image

    _, photo, truth = photos
    comp = np.asarray(Image.open(photo).convert("RGB"))
    path = tmp_path / f"p-{kind}.{'jpg' if kind in ('cmyk', 'exif') else 'png'}"
    if kind == "png":
        Image.fromarray(comp).save(path)
    elif kind == "grey":
        Image.fromarray(comp).convert("L").save(path)
    elif kind == "grey16":
        Image.fromarray(np.asarray(Image.fromarray(comp).convert("L")).astype(np.uint16) * 257).save(path)
        assert Image.open(path).mode == "I;16"
    elif kind == "cmyk":
        Image.fromarray(comp).convert("CMYK").save(path, quality=90)
    else:
        exif = Image.Exif()
        exif[0x0112] = 6                                  # shown turned 90 degrees clockwise
        Image.fromarray(np.ascontiguousarray(np.rot90(comp, 1))).save(path, quality=90, exif=exif.tobytes())
        stored = load_image(path)
        assert np.abs(stored.astype(int) - np.rot90(comp, 1)).mean() < 3     # the file holds the rotated pixels
    framed = frame_image(path)
    assert framed.segmentation is not None and framed.rgba.shape[:2] == truth.shape
    bound = IOU_GREY if kind.startswith("grey") else IOU_JPEG
    assert _iou(framed.mask, truth) >= bound, (kind, _iou(framed.mask, truth))
    if kind == "exif":
        assert _iou(np.rot90(framed.mask, 1), truth) < 0.5       # the mask is of the upright photo


def test_alpha_and_explicit_masks_are_not_segmented(photos, tmp_path):
    """The order of the mask rules: an explicit mask wins, a real alpha is kept (an all-opaque one is not
    real), ``segment=False`` keeps the old rectangle / whole image."""
    from pdmcli.inference.framing import frame_image

    render, photo, truth = photos
    assert frame_image(render).segmentation is None and (frame_image(render).mask == truth).all()
    opaque = tmp_path / "opaque.png"
    Image.open(photo).convert("RGBA").save(opaque)                         # alpha 255 everywhere
    assert frame_image(opaque).segmentation is not None
    box = np.zeros(truth.shape, np.uint8)
    box[10:50, 20:70] = 1
    given = frame_image(photo, mask=box)
    assert given.segmentation is None and (given.mask == box).all()
    plain = frame_image(photo, bbox="20,10,70,50", segment=False)
    assert plain.segmentation is None and (plain.mask == box).all()
    whole = frame_image(photo, segment=False, warn=lambda m: None)
    assert whole.segmentation is None and whole.mask.all()
    from_box = frame_image(photo, bbox="30,20,110,125")
    assert from_box.segmentation.method == "grabcut-bbox" and not from_box.mask[:, :30].any()


@pytest.mark.parametrize("kind", ["blank", "bad-mesh-method", "mesh-format-alone"])
def test_refused_in_one_line_nothing_written(trained_run, tmp_path, capsys, kind):
    """(3) A blank photo (nothing to segment) and bad mesh options: exit 2, one line, nothing written."""
    blank = tmp_path / "blank.jpg"
    Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(blank)
    out = tmp_path / "o"
    extra, want = {"blank": ([], "automatic segmentation"),
                   "bad-mesh-method": (["--mesh", "--mesh-method", "marching"], "--mesh-method 'marching'"),
                   "mesh-format-alone": (["--mesh-format", "glb"], "--mesh-format glb needs --mesh")}[kind]
    code, _, err = _run(["reconstruct", str(blank), "--run", str(trained_run), *FAST, *extra, "--out",
                         str(out / "b.ply")], capsys)
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and want in err[0], err
    assert kind != "blank" or ("--mask" in err[0] and "--no-segment to frame the whole image" in err[0])
    assert not out.exists()


def test_batch_writes_automasks_and_the_rerun_skips_them(trained_run, photos, tmp_path, capsys, needs_open3d):
    """(4) A folder with the render and the alpha-less photo, outputs beside the images: the photo's automask
    is written (one line naming it, with the batch-mode override hint) and is the single-image mode's; the
    rerun into the same folder reconstructs the same two images, not the saved mask or the previews."""
    from pdmcli.inference.batch_plan import find_images

    render, photo, _ = photos
    d = tmp_path / "in"
    d.mkdir()
    shutil.copy(render, d / "chair.png")
    shutil.copy(photo, d / "photo.jpg")
    argv = ["reconstruct", str(d), "--run", str(trained_run), *FAST, "--seed", "3", "--mesh"]
    code, stdout, err = _run(argv, capsys)
    assert code == 0 and err == [], err
    assert sorted(p.name for p in d.iterdir()) == sorted([
        "chair.png", "chair.ply", "chair.preview.png", "chair.mesh.ply",
        "photo.jpg", "photo.ply", "photo.preview.png", "photo.mesh.ply", "photo.automask.png"])
    flat = " ".join(stdout.split())
    assert flat.count("segmented the object with GrabCut") == 1 and "photo.jpg: no mask given" in flat
    assert "rename it to photo_mask.png beside the photo" in flat
    single = tmp_path / "single" / "photo.ply"
    assert _run(["reconstruct", str(photo), "--run", str(trained_run), *FAST, "--seed", "3", "--out",
                 str(single)], capsys)[0] == 0
    assert (d / "photo.automask.png").read_bytes() == single.with_suffix(".automask.png").read_bytes()
    assert np.abs(read_cloud(d / "photo.ply") - read_cloud(single)).max() <= 1e-6 * np.abs(read_cloud(single)).max()
    # The rerun: the same two inputs (the naive listing, every image-like name, would take five).
    assert [p.name for p in find_images([d])] == ["chair.png", "photo.jpg"]
    assert len([p for p in d.iterdir() if p.suffix in (".png", ".jpg")]) == 5
    code, stdout, err = _run(argv, capsys)
    assert code == 0 and err == [] and "2 of 2 images reconstructed" in stdout, (stdout, err)


def _collinear(monkeypatch):
    """Every reconstruction's cloud replaced by points on a line (the mesher's one-line refusal)."""
    import torch

    from pdmcli.inference.reconstructor import Reconstructor

    real = Reconstructor.reconstruct_many

    def on_a_line(self, framed, **kw):
        t = torch.linspace(0, 1, 256)[:, None]
        return [r._replace(points=t * torch.tensor([1.0, 2.0, 3.0])) for r in real(self, framed, **kw)]

    monkeypatch.setattr(Reconstructor, "reconstruct_many", on_a_line)


def test_unmeshable_cloud_keeps_the_cloud_and_exits_2(trained_run, photos, tmp_path, capsys, monkeypatch,
                                                      needs_open3d):
    """(5) A cloud the mesher refuses: single image: the .ply and preview are written, one warning line names
    the reason, exit 2, no mesh; batch mode: that image counts as failed, with the reason; the one with a
    meshable cloud (without --mesh nothing fails) still passes."""
    render, _, _ = photos
    _collinear(monkeypatch)
    out = tmp_path / "o" / "line.ply"
    code, _, err = _run(["reconstruct", str(render), "--run", str(trained_run), *FAST, "--mesh", "--out",
                         str(out)], capsys)
    assert code == 2 and len(err) == 1 and err[0].startswith("warning: ") and "lie on a line" in err[0], err
    assert sorted(p.name for p in out.parent.iterdir()) == ["line.ply", "line.preview.png"]
    assert np.allclose(read_cloud(out)[:, 1], 2 * read_cloud(out)[:, 0])            # the patched cloud
    d = tmp_path / "in"
    d.mkdir()
    shutil.copy(render, d / "chair.png")
    code, stdout, err = _run(["reconstruct", str(d), "--run", str(trained_run), *FAST, "--mesh", "--out",
                              str(tmp_path / "b")], capsys)
    failed = [ln for ln in err if ln.startswith("failed chair.png:")]
    assert code == 2 and len(failed) == 1 and "no mesh" in failed[0] and "lie on a line" in failed[0], err
    assert (tmp_path / "b" / "chair.ply").is_file() and not (tmp_path / "b" / "chair.mesh.ply").exists()
    assert _run(["reconstruct", str(d), "--run", str(trained_run), *FAST, "--out", str(tmp_path / "c")],
                capsys)[0] == 0
