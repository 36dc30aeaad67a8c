"""Single-image reconstruction: the library (:mod:`pdmcli.inference`) on an RGBA render, an RGB photo + mask, a
bbox, arrays; ``pdm reconstruct`` writing exactly the library's result; and the one-line errors (nothing
written)."""

from __future__ import annotations

import glob

import numpy as np
import pytest
from PIL import Image

from pdmcli.errors import UserError
from pdmcli.geometry.pointcloud import read_cloud

# ``trained_run`` (conftest.py): this test's own copy of the shared tiny trained run, renders beside it.


@pytest.fixture()
def rgba_path(trained_run, tmp_path):
    src = sorted(glob.glob(str(trained_run.parent / "r2n2" / "**" / "rendering" / "00.png"), recursive=True))
    im = Image.open(src[0]).convert("RGBA")
    path = tmp_path / "render.png"
    im.save(path)
    return path


def _rec(run, image, **kw):
    from pdmcli.inference.reconstructor import Reconstructor

    rec = Reconstructor.from_run(run, "100pct", overrides=["sample.sampler=ddim", "sample.steps=5"])
    return rec.reconstruct(image, **kw)


def test_rgba_image(trained_run, rgba_path):
    res = _rec(trained_run, rgba_path)
    pts = res.points.numpy()
    assert pts.shape == (256, 3) and np.isfinite(pts).all()
    # The mask is the alpha channel and the crop is centred on the object's box.
    alpha = np.asarray(Image.open(rgba_path))[..., 3]
    assert (res.mask == (alpha > 0)).all()
    ys, xs = np.nonzero(alpha)
    assert res.crop.x0 + res.crop.side / 2 == pytest.approx((xs.min() + xs.max() + 1) / 2)
    assert res.crop.y0 + res.crop.side / 2 == pytest.approx((ys.min() + ys.max() + 1) / 2)
    assert res.crop_rgb.shape == (224, 224, 3) and res.crop_rgb.dtype == np.uint8
    assert res.dws is True and res.nfe > 5


def test_cli_writes_exactly_the_library_result(trained_run, rgba_path, tmp_path, capsys):
    """``pdm reconstruct`` is a thin shell: its .ply is the library's cloud and its preview the library's
    preview image, bit for bit (same seed, same device)."""
    from pdmcli.cli import run_cli
    from pdmcli.viz.preview import preview_image

    out = tmp_path / "o" / "chair.ply"
    assert run_cli(["reconstruct", str(rgba_path), "--run", str(trained_run), "--split", "100pct", "--sampler",
                    "ddim", "--steps", "5", "--seed", "3", "--out", str(out)]) == 0
    res = _rec(trained_run, rgba_path, seed=3)
    assert np.array_equal(read_cloud(out), res.points.numpy())
    prev = np.asarray(Image.open(out.with_suffix(".preview.png")))
    assert prev.shape == (224, 3 * 224, 3) and np.array_equal(prev[:, :224], res.crop_rgb)
    assert np.array_equal(prev, preview_image(res.crop_rgb, res.points))
    assert not np.array_equal(read_cloud(out), _rec(trained_run, rgba_path, seed=4).points.numpy())


def test_cli_draws_join_clouds_whose_first_draw_is_the_one_draw_cloud(trained_run, rgba_path, tmp_path):
    """``pdm reconstruct --draws 2``: twice the model's points, the first half the one-draw cloud at the seed,
    the second another draw; ``--draws 0`` is one line, nothing written."""
    from pdmcli.cli import run_cli

    args = ["reconstruct", str(rgba_path), "--run", str(trained_run), "--split", "100pct", "--sampler", "ddim",
            "--steps", "5", "--seed", "3"]
    one, two = tmp_path / "one.ply", tmp_path / "two.ply"
    assert run_cli([*args, "--out", str(one)]) == 0 and run_cli([*args, "--draws", "2", "--out", str(two)]) == 0
    a, b = read_cloud(one), read_cloud(two)
    assert a.shape == (256, 3) and b.shape == (512, 3)
    np.testing.assert_array_equal(b[:256], a)
    assert np.abs(b[256:] - a).max() > 1e-2
    assert run_cli([*args, "--draws", "0", "--out", str(tmp_path / "zero.ply")]) == 2
    assert not (tmp_path / "zero.ply").exists()


def test_rgb_with_mask_and_bbox_agree_with_alpha(trained_run, rgba_path, tmp_path):
    rgba = np.asarray(Image.open(rgba_path))
    rgb_path, mask_path = tmp_path / "photo.jpg", tmp_path / "mask.png"
    Image.fromarray(rgba[..., :3]).save(rgb_path, quality=95)
    Image.fromarray(((rgba[..., 3] > 0) * 255).astype(np.uint8)).save(mask_path)
    a = _rec(trained_run, rgba_path, seed=3)
    b = _rec(trained_run, rgb_path, mask=mask_path, seed=3)
    # The same crop and camera; only JPEG noise in the pixels differs, so the clouds are close but not equal.
    assert b.crop == a.crop and (b.mask == a.mask).all()
    pa, pb = a.points.numpy(), b.points.numpy()
    assert np.abs(pa - pb).mean() < 0.5
    ys, xs = np.nonzero(rgba[..., 3])
    bbox = f"{xs.min()},{ys.min()},{xs.max() + 1},{ys.max() + 1}"
    c = _rec(trained_run, rgb_path, bbox=bbox, seed=3)
    assert c.points.shape == (256, 3)
    # Arrays in place of files (the library's other input form) give the very same cloud.
    rgb = np.asarray(Image.open(rgb_path))
    d = _rec(trained_run, rgb, mask=rgba[..., 3] > 0, seed=3)
    assert np.array_equal(d.points.numpy(), pb)
    e = _rec(trained_run, rgb, bbox=(xs.min(), ys.min(), xs.max() + 1, ys.max() + 1), seed=3)
    assert np.array_equal(e.points.numpy(), c.points.numpy())


def test_square_crop_matches_bbox():
    from pdmcli.inference.framing import FILL, square_crop

    m = np.zeros((100, 200), dtype=np.uint8)
    m[20:60, 50:130] = 1                           # w 80, h 40
    c = square_crop(m)
    assert c.side == pytest.approx(80 / FILL)
    assert c.x0 + c.side / 2 == pytest.approx(90) and c.y0 + c.side / 2 == pytest.approx(40)


@pytest.mark.parametrize("case", ["text", "truncated", "empty_mask", "no_checkpoint", "bad_bbox", "both"])
def test_errors_are_one_line_and_write_nothing(trained_run, rgba_path, tmp_path, case, capsys):
    from pdmcli.cli import run_cli

    out = tmp_path / "out"
    kw = {}
    image = rgba_path
    run = trained_run
    if case == "text":
        image = tmp_path / "notes.png"
        image.write_text("not an image")
    elif case == "truncated":
        image = tmp_path / "cut.png"
        image.write_bytes(rgba_path.read_bytes()[:300])
    elif case == "empty_mask":
        mask = tmp_path / "m.png"
        Image.fromarray(np.zeros(np.asarray(Image.open(rgba_path)).shape[:2], np.uint8)).save(mask)
        kw["--mask"] = str(mask)
    elif case == "no_checkpoint":
        run = tmp_path / "empty_run"
        run.mkdir()
    elif case == "bad_bbox":
        kw["--bbox"] = "10,10,5"
    argv = ["reconstruct", str(image), "--run", str(run), "--out", str(out / "r.ply")]
    if case == "both":
        argv += ["--checkpoint", str(tmp_path / "x.pt")]
    else:
        argv += ["--split", "100pct", "--sampler", "ddim", "--steps", "2"]
    capsys.readouterr()
    code = run_cli([*argv, *(a for kv in kw.items() for a in kv)])
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), lines
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.slow  # the installed console script in a subprocess
def test_cli_exit_code_2(trained_run, tmp_path, pdm_exe):
    """Through the real CLI when the stage is registered (entry point), else through the stage's Typer command."""
    import subprocess
    import sys
    from importlib.metadata import entry_points

    bad = tmp_path / "bad.png"
    bad.write_text("nope")
    if any(e.name == "reconstruct" for e in entry_points(group="pdmcli.stages")):
        cmd = pdm_exe + ["reconstruct", str(bad), "--run", str(trained_run)]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "bad.ply").exists()
    else:
        code = ("import sys, typer; from pdmcli.stages.reconstruct import STAGE\n"
                "from pdmcli.errors import UserError\n"
                "app = typer.Typer(); app.command('reconstruct')(STAGE.cli); app.command('x')(lambda: None)\n"
                "try:\n    app(sys.argv[1:], standalone_mode=False)\n"
                "except UserError as e:\n    print(e, file=sys.stderr); sys.exit(2)\n")
        r = subprocess.run([sys.executable, "-c", code, "reconstruct", str(bad), "--run", str(trained_run)],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_category_comes_from_the_user_not_a_constant():
    from types import SimpleNamespace as NS

    from pdmcli.inference.reconstructor import category_index

    def model(n, cats, path="ckpt.pt"):
        return NS(arch=NS(num_categories=n), categories=cats, path=path)

    plain = model(0, ["car", "chair"])
    assert category_index(None, plain) is None and category_index("sofa", plain) is None   # no embedding
    recon = model(2, ["car", "chair"])
    assert category_index("chair", recon) == 1 and category_index("car", recon, model(2, ["car", "chair"])) == 0
    assert category_index("chair", plain, model(2, ["car", "chair"], "prior.pt")) == 1      # only the prior uses it
    # (that recon and prior share one list is checked when they are loaded: tests/test_sampling_models.py)
    for name, prior, match in ((None, None, r"pass the photo's category with category NAME \(one of car, chair\)"),
                               ("plane", None, "not one the model was trained on")):
        with pytest.raises(UserError, match=match):
            category_index(name, recon, prior)
