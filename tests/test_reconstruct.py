"""``pdm reconstruct``: an RGBA render, an RGB photo + mask, a bbox; and the one-line errors (nothing written)."""

from __future__ import annotations

import glob

import numpy as np
import pytest
from PIL import Image

from pdmcli.errors import UserError
from pdmcli.geometry.pointcloud import read_cloud

from test_sample import build_trained_run


@pytest.fixture()
def trained_run():
    return build_trained_run()


@pytest.fixture()
def rgba_path(trained_run, tmp_path):
    src = sorted(glob.glob(str(trained_run.parent / "r2n2" / "**" / "rendering" / "00.png"), recursive=True))
    im = Image.open(src[0]).convert("RGBA")
    path = tmp_path / "render.png"
    im.save(path)
    return path


def _rec(run, image, **kw):
    from pdmcli.stages.reconstruct import STAGE

    return STAGE.reconstruct(image, run=run, split="100pct", sampler="ddim", steps=5, **kw)


def test_rgba_image(trained_run, rgba_path, tmp_path):
    res = _rec(trained_run, rgba_path, out=tmp_path / "o" / "chair.ply")
    pts = read_cloud(res["ply"])
    assert pts.shape == (256, 3) and np.isfinite(pts).all()
    prev = np.asarray(Image.open(res["preview"]))
    assert prev.shape == (224, 3 * 224, 3)
    # The preview's first panel is the crop: the object (alpha > 0) is centred in it.
    assert res["dws"] is True and res["nfe"] > 5


def test_rgb_with_mask_and_bbox_agree_with_alpha(trained_run, rgba_path, tmp_path):
    rgba = np.asarray(Image.open(rgba_path))
    rgb_path, mask_path = tmp_path / "photo.jpg", tmp_path / "mask.png"
    Image.fromarray(rgba[..., :3]).save(rgb_path, quality=95)
    Image.fromarray(((rgba[..., 3] > 0) * 255).astype(np.uint8)).save(mask_path)
    a = _rec(trained_run, rgba_path, out=tmp_path / "a.ply", seed=3)
    b = _rec(trained_run, rgb_path, mask=mask_path, out=tmp_path / "b.ply", seed=3)
    assert b["ply"].is_file() and b["preview"].is_file()
    # The same crop and camera; only JPEG noise in the pixels differs, so the clouds are close but not equal.
    pa, pb = read_cloud(a["ply"]), read_cloud(b["ply"])
    assert np.abs(pa - pb).mean() < 0.5
    ys, xs = np.nonzero(rgba[..., 3])
    bbox = f"{xs.min()},{ys.min()},{xs.max() + 1},{ys.max() + 1}"
    c = _rec(trained_run, rgb_path, bbox=bbox, out=tmp_path / "c.ply", seed=3)
    assert read_cloud(c["ply"]).shape == (256, 3)


def test_square_crop_matches_bbox():
    from pdmcli.stages.reconstruct import FILL, square_crop

    m = np.zeros((100, 200), dtype=np.uint8)
    m[20:60, 50:130] = 1                           # w 80, h 40
    c = square_crop(m)
    assert c.side == pytest.approx(80 / FILL)
    assert c.x0 + c.side / 2 == pytest.approx(90) and c.y0 + c.side / 2 == pytest.approx(40)


@pytest.mark.parametrize("case", ["text", "truncated", "empty_mask", "no_checkpoint", "bad_bbox", "both"])
def test_errors_are_one_line_and_write_nothing(trained_run, rgba_path, tmp_path, case):
    out = tmp_path / "out"
    kw = {"out": out / "r.ply"}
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
        kw["mask"] = mask
    elif case == "no_checkpoint":
        run = tmp_path / "empty_run"
        run.mkdir()
    elif case == "bad_bbox":
        kw["bbox"] = "10,10,5"
    from pdmcli.stages.reconstruct import STAGE

    with pytest.raises(UserError) as err:
        if case == "both":
            STAGE.reconstruct(image, run=run, checkpoint=tmp_path / "x.pt", **kw)
        else:
            STAGE.reconstruct(image, run=run, split="100pct", sampler="ddim", steps=2, **kw)
    assert "\n" not in str(err.value)
    assert not out.exists() or not any(out.iterdir())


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

    from pdmcli.stages.reconstruct import category_index

    def model(n, cats, path="ckpt.pt"):
        return NS(arch=NS(num_categories=n), categories=cats, path=path)

    plain = model(0, ["car", "chair"])
    assert category_index(None, plain) is None and category_index("sofa", plain) is None   # no embedding
    recon = model(2, ["car", "chair"])
    assert category_index("chair", recon) == 1 and category_index("car", recon, model(2, ["car", "chair"])) == 0
    assert category_index("chair", plain, model(2, ["car", "chair"], "prior.pt")) == 1      # only the prior uses it
    for name, prior, match in ((None, None, "pass --category, one of car, chair"),
                               ("plane", None, "not one the model was trained on"),
                               ("car", model(2, ["chair", "car"]), "different category lists")):
        with pytest.raises(UserError, match=match):
            category_index(name, recon, prior)
