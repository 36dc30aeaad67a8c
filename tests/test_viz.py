"""pdmcli.viz: the numpy splatter (pixel positions, occlusion, shading), grids, GIFs, curves and the report."""

from __future__ import annotations

import html
import json
import re

import numpy as np
import pytest

from pdmcli.viz.splat import BACKGROUND, framing, project, shade_colors, splat, splat_naive

from builders.viz_run import make_run


# ------------------------------------------------------------------------------------------ splatter
def test_single_point_lands_at_expected_pixel():
    # azimuth 0, elevation 0: the viewer is on +x, "right" is -z and "up" is +y. With margin 1 and extent 1 a
    # 64 px image has 32 px per unit: (0, 0, -0.515625) -> u = 32 + 16.5 = 48.5 -> column 48, row 32.
    s = splat(np.array([[0.0, 0.0, -0.515625]]), azimuth=0, elevation=0, image_size=64, extent=1.0, margin=1.0,
              point_radius=0)
    assert s.mask.sum() == 1 and tuple(np.argwhere(s.mask)[0]) == (32, 48)
    # Up is up: y = +0.25 -> v = 32 - 8 = 24 (row 24); and the centre lands at the centre pixel.
    s = splat(np.array([[0.0, 0.25, 0.0]]), azimuth=0, elevation=0, image_size=64, margin=1.0, point_radius=0)
    assert tuple(np.argwhere(s.mask)[0]) == (24, 32)
    # Azimuth 90: the viewer is on +z, right is +x.
    s = splat(np.array([[0.265625, 0.0, 0.0]]), azimuth=90, elevation=0, image_size=64, margin=1.0, point_radius=0)
    assert tuple(np.argwhere(s.mask)[0]) == (32, 40)
    # A radius-2 disk covers the 13 pixels within distance 2 of its pixel.
    s = splat(np.zeros((1, 3)), image_size=64, point_radius=2)
    assert s.mask.sum() == 13 and (s.image[~s.mask] == BACKGROUND).all()


@pytest.mark.parametrize("projection", ["orthographic", "perspective"])
def test_nearer_point_occludes_farther(projection):
    # Viewer on +x: (0.5, 0, 0) is nearer than (-0.5, 0, 0); both project to the centre pixel.
    pts = np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0]])
    for order in ([0, 1], [1, 0]):
        s = splat(pts[order], azimuth=0, elevation=0, image_size=33, projection=projection, point_radius=1)
        near_index = order.index(1)
        assert (s.index[s.mask] == near_index).all()
        # The nearer point is drawn darker than the farther one would be.
        far_only = splat(pts[:1], azimuth=0, elevation=0, image_size=33, projection=projection, point_radius=1)
        assert s.image[16, 16].astype(int).sum() < far_only.image[16, 16].astype(int).sum()


def test_depth_shading_is_monotone():
    t = np.linspace(0, 1, 11)
    rgb = shade_colors(t).astype(int)
    lum = rgb.sum(axis=1)
    assert (np.diff(lum) >= 0).all() and lum[-1] - lum[0] > 200
    assert lum[-1] < sum(BACKGROUND)  # the farthest point is still visible on the background
    # In a render: points along the view axis, spread sideways so none hides another.
    xs = np.linspace(0.8, -0.8, 9)  # near (+x) to far
    pts = np.stack([xs, np.zeros(9), np.linspace(-0.8, 0.8, 9)], axis=1)
    s = splat(pts, azimuth=0, elevation=0, image_size=128, point_radius=1)
    proj = project(pts, azimuth=0, elevation=0, image_size=128)
    px = np.floor(proj.uv).astype(int)
    lum_render = [s.image[v, u].astype(int).sum() for u, v in px]
    assert (np.diff(lum_render) > 0).all()
    assert (np.diff(proj.depth) > 0).all()


@pytest.mark.parametrize("projection,radius", [("orthographic", 0), ("orthographic", 2), ("perspective", 1)])
def test_splat_matches_naive(projection, radius):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(300, 3)) * 0.4
    pts[::7] = pts[1::7][: len(pts[::7])]  # exact duplicates: ties go to the lower index in both
    kw = dict(azimuth=37.0, elevation=25.0, image_size=48, projection=projection, point_radius=radius, extent=1.2)
    fast, slow = splat(pts, **kw), splat_naive(pts, **kw)
    np.testing.assert_array_equal(fast.index, slow.index)
    np.testing.assert_array_equal(fast.image, slow.image)
    np.testing.assert_array_equal(fast.depth, slow.depth)


def test_splat_input_checks_and_nan_points():
    with pytest.raises(ValueError):
        splat(np.zeros((4, 2)))
    with pytest.raises(ValueError):
        splat(np.zeros((4, 3)), extent=0)
    pts = np.zeros((3, 3))
    pts[1] = np.nan
    assert splat(pts, image_size=32, point_radius=0).mask.sum() == 1  # NaN points are skipped, not fatal
    assert not splat(np.zeros((0, 3)), image_size=32).mask.any()


def test_framing_is_shared_and_scale_consistent():
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(500, 3)) * 0.3 + np.array([1.0, 0.0, 0.0])
    center, extent = framing(gt)
    np.testing.assert_allclose(center, gt.mean(axis=0))
    # The same cloud drawn twice as large with the framing of the original covers about 4x the pixels.
    s1 = splat(gt, image_size=128, extent=extent, center=center, point_radius=0)
    s2 = splat((gt - center) * 0.5 + center, image_size=128, extent=extent, center=center, point_radius=0)
    assert 0 < s2.mask.sum() < s1.mask.sum()


# --------------------------------------------------------------------------------------- fake run (builders/viz_run.py)
def _object_fraction(img: np.ndarray) -> float:
    return float((np.abs(img.astype(int) - np.array(BACKGROUND)).sum(-1) > 30).mean())


def test_visualize_run_writes_readable_outputs(tmp_path):
    from PIL import Image

    from pdmcli.eval.config import EvalConfig
    from pdmcli.viz.config import VizConfig
    from pdmcli.eval.evaluate import evaluate_samples
    from pdmcli.eval.tables import metrics_record, per_object_csv
    from pdmcli.viz.grid import CAPTION_PX, GAP_PX, HEADER_PX
    from pdmcli.viz.visualize import visualize_run

    run = make_run(tmp_path)
    res = evaluate_samples(run, "10pct", EvalConfig(baseline_max_shapes=3, baseline_points=128))
    (run / "10pct" / "eval" / "default" / "per_object.csv").write_text(per_object_csv(res.rows, res.baseline_rows))
    (run / "10pct" / "eval" / "default" / "metrics.json").write_text(json.dumps(metrics_record(
        res.rows, split="10pct", settings={}, baseline_rows=res.baseline_rows, medoids=res.medoids)))
    cfg = VizConfig(n_objects=4, image_size=96, gif_frames=6, turntables=2)
    out = visualize_run(run, ["10pct"], cfg)
    viz = run / "viz"

    grid = np.asarray(Image.open(viz / "10pct" / "grid.png").convert("RGB"))
    n_cols = 1 + 2 * len(cfg.azimuths)
    assert grid.shape == (HEADER_PX + 4 * (CAPTION_PX + 96 + GAP_PX) + GAP_PX, n_cols * 96 + (n_cols + 1) * GAP_PX, 3)
    for row in range(4):  # every cloud cell shows an object covering a sane share of the frame
        y = HEADER_PX + row * (CAPTION_PX + 96 + GAP_PX) + CAPTION_PX
        for col in range(1, n_cols):
            x = GAP_PX + col * (96 + GAP_PX)
            frac = _object_fraction(grid[y:y + 96, x:x + 96])
            assert 0.02 < frac < 0.6, (row, col, frac)

    gif = Image.open(viz / "10pct" / "turntable_car_test_0.gif")
    assert gif.n_frames == 6
    frames = []
    for k in range(gif.n_frames):
        gif.seek(k)
        frames.append(np.asarray(gif.convert("RGB")))
    assert frames[0].shape == (96, 192, 3)
    assert np.abs(frames[0].astype(int) - frames[1].astype(int)).sum() > 0  # it turns
    assert 0.02 < _object_fraction(frames[0][:, :96]) < 0.6

    for name in ("10pct/cd_hist.png", "10pct/curves_recon.png", "10pct/curves_prior.png"):
        img = np.asarray(Image.open(viz / name).convert("RGB"))
        assert img.shape[0] > 100 and (img < 200).any(axis=-1).mean() > 0.01, name  # not blank

    page = (viz / "index.html").read_text()
    links = re.findall(r'<img src="([^"]+)"', page)
    assert len(links) == len(set(links)) == 6  # grid, 2 GIFs, histogram, 2 curve plots
    from urllib.parse import unquote

    for link in links:
        assert (viz / unquote(html.unescape(link))).is_file(), link
    assert "mean shape CD" in page
    # The only scripts are the WebGL viewer's, copied next to the page (tests/test_viewer.py checks the view).
    assert re.findall(r'<script src="([^"]+)"', page) == ["viewer/three.min.js", "viewer/viewer.js"]
    assert all((viz / "viewer" / name).is_file() for name in ("three.min.js", "viewer.js"))
    assert "chair/&lt;test&gt; 0: reconstruction" in page  # an awkward uid, escaped
    assert (viz / "10pct" / "turntable_chair_test_0.gif").is_file()  # and made file-name safe
    assert set(out["files"]) >= {"index.html", "10pct/grid.png", "10pct/curves_prior.png"}


def test_report_escapes_text(tmp_path):
    from pdmcli.viz.report import Figure, Section, render_report, write_report

    (tmp_path / "a b.png").write_bytes(b"x")
    text = render_report("<run>", [Section("<b>&", [Figure("a b.png", 'say "hi" <script>')],
                                           metrics={"per_category": {"<cat>": {"n": 1, "cd": 1.0, "f1": 0.5}}})])
    assert "<script>" not in text and "&lt;script&gt;" in text and "&lt;cat&gt;" in text
    assert 'src="a%20b.png"' in text
    with pytest.raises(ValueError, match="does not exist"):
        write_report(tmp_path / "index.html", "t", [Section("s", [Figure("missing.png")])])


def test_metrics_table_shows_model_mean_shape_and_chance_columns():
    from pdmcli.viz.report import metrics_table_html

    m = {"per_category": {"car": {"n": 2, "cd": 90.0, "f1": 0.25}}, "class_mean": {"n": 2, "cd": 90.0, "f1": 0.25},
         "baseline": {"per_category": {"car": {"cd": 80.0, "f1": 0.3}}, "class_mean": {"cd": 80.0, "f1": 0.3}},
         "chance": {"per_category": {"car": {"cd": 700.0, "f1": 0.1}}, "class_mean": {"cd": 700.0, "f1": 0.1}}}
    text = metrics_table_html(m)
    assert "mean shape CD↓" in text and "chance CD↓" in text
    car = text.split("<td>car</td>")[1].split("</tr>")[0]
    assert [c for c in car.replace("</td>", "").split("<td>") if c] == ["2", "0", "90.00", "0.250", "80.00",
                                                                       "0.300", "700.00", "0.100"]
    assert "chance" not in metrics_table_html({k: v for k, v in m.items() if k != "chance"})


def test_training_curves_need_values():
    from pdmcli.viz.plots import training_curves_png

    with pytest.raises(ValueError):
        training_curves_png([{"step": 1}])
    png = training_curves_png([{"step": s, "loss": 1.0 / (s + 1)} for s in range(10)])
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    # With validation CD/F1 records a third panel is drawn: the figure is wider at the same height.
    import io

    from PIL import Image

    recs = [{"step": s, "loss": 1.0 / (s + 1)} for s in range(10)]
    recs[4].update(val_cd=120.0, val_f1=0.2)
    recs[9].update(val_cd=80.0, val_f1=0.3)
    plain, with_cd = (Image.open(io.BytesIO(training_curves_png(r))) for r in (recs[:4], recs))
    assert with_cd.size[1] == plain.size[1] and with_cd.size[0] > 1.2 * plain.size[0]
    assert training_curves_png([{"step": 5, "val_cd": 90.0}])[:4] == b"\x89PNG"     # CD alone is enough


def test_pick_objects_round_robin():
    from pdmcli.viz.visualize import pick_objects

    entries = [{"uid": f"a{i}", "category": "a"} for i in range(5)] + [{"uid": "b0", "category": "b"}]
    assert [e["uid"] for e in pick_objects(entries, 4)] == ["a0", "b0", "a1", "a2"]


def test_visualize_stage_redraws_when_inputs_change(tmp_path):
    import typer

    from pdmcli.console import UI
    from pdmcli.stages.visualize import STAGE

    app = typer.Typer()
    app.command(STAGE.name)(STAGE.cli)
    app.command("_unused")(lambda: None)

    def invoke(*args: str) -> None:
        typer.main.get_command(app).main(args=[STAGE.name, *args], prog_name="pdm", obj=UI(quiet=True),
                                         standalone_mode=False)

    run = make_run(tmp_path, n_test=2)
    invoke("--run", str(run), "--split", "10pct", "--n", "2", "--set", "viz.gif_frames=4",
           "--set", "viz.image_size=64", "--set", "viz.turntables=1")
    page = run / "viz" / "index.html"
    first = page.read_text()
    assert "not evaluated yet" in first and (run / "viz" / "10pct" / "grid.png").is_file()
    # An eval appears: the next visualize redraws (the page now has the table) instead of skipping.
    from pdmcli.eval.config import EvalConfig
    from pdmcli.eval.evaluate import evaluate_samples
    from pdmcli.eval.tables import metrics_record, per_object_csv

    res = evaluate_samples(run, "10pct", EvalConfig(baseline=False))
    (run / "10pct" / "eval" / "default" / "per_object.csv").write_text(per_object_csv(res.rows))
    (run / "10pct" / "eval" / "default" / "metrics.json").write_text(json.dumps(metrics_record(res.rows, split="10pct",
                                                                                   settings={})))
    invoke("--run", str(run), "--split", "10pct", "--n", "2", "--set", "viz.gif_frames=4",
           "--set", "viz.image_size=64", "--set", "viz.turntables=1")
    second = page.read_text()
    assert "not evaluated yet" not in second and "<td>car</td>" in second
