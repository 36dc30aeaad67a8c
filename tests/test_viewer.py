"""The interactive WebGL viewer (pdmcli/viz/viewer.py, pdmcli/assets/viewer/) and ``pdm view``.

Plain tests decode what the page embeds and compare it with the clouds it was made from; the browser tests open
the report in headless Chromium from a file:// URL (tests/builders/browser.py: the DevTools protocol over a
pipe), check that the canvas shows the reconstruction in blue next to the ground truth in orange, and that a
mouse drag changes the picture. They are skipped, with the reason, when no chromium binary is found (`.ci/run`
installs Debian's `chromium`).
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pdmcli.viz.viewer import ASSETS, MAX_POINTS, Panel, Viewer, ViewerItem, thin

ASSET_DIR = Path(__file__).resolve().parents[1] / "pdmcli" / "assets" / "viewer"


def payloads(page: str) -> list[dict]:
    """Every viewer's JSON block of a page, parsed."""
    blocks = re.findall(r'<script type="application/json" class="pdm-viewer-data">(.*?)</script>', page, re.S)
    return [json.loads(b) for b in blocks]


def decoded(panel: dict) -> np.ndarray:
    """A cloud panel's points, (n, 3) float32, decoded independently of the viewer's code."""
    return np.frombuffer(base64.b64decode(panel["points"]), dtype="<f4").reshape(-1, 3)


def _cloud(n: int, seed: int, scale=(1.2, 0.5, 0.7)) -> np.ndarray:
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True) * np.array(scale)).astype(np.float32)


# ---------------------------------------------------------------------------------------------- the assets
def test_three_js_is_the_pinned_build_with_its_licence():
    readme = (ASSET_DIR / "README.md").read_text()
    pinned = re.search(r"sha256 of the file `([0-9a-f]{64})`", readme).group(1)
    three = (ASSET_DIR / "three.min.js").read_bytes()
    assert hashlib.sha256(three).hexdigest() == pinned, "three.min.js is not the pinned 0.149.0 build"
    assert b'const e="149"' in three[:2000]  # REVISION, the first constant of the build
    licence = (ASSET_DIR / "three-LICENSE.txt").read_text()
    assert "MIT License" in licence and "three.js authors" in licence
    assert "</script" not in (ASSET_DIR / "viewer.js").read_text()  # inlinable as is


def test_thin_keeps_every_point_up_to_the_cap_and_an_even_subset_beyond():
    small = _cloud(100, 0)
    small[7] = np.nan
    kept = thin(small)
    assert len(kept) == 99 and np.array_equal(kept, np.delete(small, 7, axis=0))
    big = np.arange(3 * (MAX_POINTS * 2 + 1), dtype=np.float32).reshape(-1, 3)
    cut = thin(big)
    assert len(cut) == MAX_POINTS and np.array_equal(cut[0], big[0]) and np.array_equal(cut[-1], big[-1])
    rows = cut[:, 0] / 3  # row indices of the kept points: increasing, about 2 apart
    assert np.all(np.diff(rows) > 0) and abs(np.diff(rows).mean() - 2.0) < 0.01


# ---------------------------------------------------------------------------------------------- the report
def _report(tmp_path: Path, label: str = "chair_0") -> tuple[Path, dict]:
    from PIL import Image

    from pdmcli.viz.report import Figure, Section, write_report
    from pdmcli.viz.splat import BLUE, ORANGE

    clouds = {"pred": _cloud(512, 1), "gt": _cloud(3000, 2), "pred2": _cloud(2048, 3, (0.6, 1.0, 0.6))}
    Image.new("RGB", (8, 8), (200, 0, 0)).save(tmp_path / "grid.png")
    viewer = Viewer([ViewerItem(label, [Panel("reconstruction", clouds["pred"], BLUE),
                                        Panel("ground truth", clouds["gt"], ORANGE)]),
                     ViewerItem("car_1", [Panel("reconstruction", clouds["pred2"], BLUE),
                                          Panel("ground truth", None, ORANGE, missing="ground truth missing")])],
                    azimuth=40, elevation=25)
    page = write_report(tmp_path / "index.html", "run", [Section("split 10pct", [Figure("grid.png", "grid")],
                                                                 viewer=viewer)])
    return page, clouds


def test_report_embeds_every_point_links_the_scripts_and_keeps_the_pictures(tmp_path):
    page_path, clouds = _report(tmp_path, label='chair</script><img src=x onerror="alert(1)">')
    page = page_path.read_text()
    (data,) = payloads(page)
    assert data["view"] == {"azimuth": 40.0, "elevation": 25.0}
    first, second = data["items"]
    for panel, key in zip(first["panels"], ("pred", "gt")):
        assert panel["n"] == len(clouds[key]) and np.array_equal(decoded(panel), clouds[key])
    assert np.array_equal(decoded(second["panels"][0]), clouds["pred2"])
    assert second["panels"][1] == {"title": "ground truth", "color": [214, 96, 20], "missing": "ground truth missing"}
    assert first["label"] == 'chair</script><img src=x onerror="alert(1)">'  # intact after JSON decoding ...
    assert page.count("</script>") == 3 and "<img src=x" not in page  # ... and inert in the HTML
    # The scripts are linked in load order, copied next to the page byte for byte; the static picture stays.
    assert re.findall(r'<script src="([^"]+)"', page) == [f"viewer/{n}" for n in ASSETS]
    for name in ASSETS:
        assert (tmp_path / "viewer" / name).read_bytes() == (ASSET_DIR / name).read_bytes()
    assert '<img src="grid.png"' in page


def test_a_report_without_a_viewer_has_no_scripts(tmp_path):
    from pdmcli.viz.report import Section, write_report

    page = write_report(tmp_path / "index.html", "t", [Section("s", [])]).read_text()
    assert "<script" not in page and not (tmp_path / "viewer").exists()


def test_visualize_run_embeds_the_grid_objects_clouds(tmp_path):
    from builders.viz_run import make_run

    from pdmcli.data.records import read_record
    from pdmcli.viz.config import VizConfig
    from pdmcli.geometry.pointcloud import read_cloud
    from pdmcli.viz.visualize import visualize_run

    run = make_run(tmp_path)
    visualize_run(run, ["10pct"], VizConfig(n_objects=3, image_size=64, turntables=0, azimuths=[75.0], elevation=10))
    (data,) = payloads((run / "viz" / "index.html").read_text())
    assert data["view"] == {"azimuth": 75.0, "elevation": 10.0}
    samples = json.loads((run / "10pct" / "samples" / "default" / "index.json").read_text())["objects"]
    objects = {o["uid"]: o for o in json.loads((run / "data" / "index.json").read_text())["objects"]}
    # The grid's pick: one per category in turn, in sample order (car_0, chair_0, car_1).
    picked = [samples[0], samples[3], samples[1]]
    assert [it["label"].split("  ·  ")[0] for it in data["items"]] == [s["uid"] for s in picked]
    for item, s in zip(data["items"], picked):
        pred, gt = item["panels"]
        assert (pred["title"], gt["title"]) == ("reconstruction", "ground truth")
        assert np.array_equal(decoded(pred), read_cloud(run / "10pct" / "samples" / "default" / s["file"]))
        truth = read_record(run / "data" / objects[s["uid"]]["file"], ("points",))["points"]
        assert gt["n"] == len(truth) and np.array_equal(decoded(gt), truth)


# ---------------------------------------------------------------------------------------------- pdm view
def _write_box(path: Path) -> np.ndarray:
    import trimesh

    mesh = trimesh.creation.box(extents=(1.0, 2.0, 0.5))
    mesh.export(path)
    return np.asarray(mesh.vertices, dtype=np.float32)


@pytest.fixture
def opened(monkeypatch) -> list[str]:
    calls: list[str] = []
    import webbrowser

    monkeypatch.setattr(webbrowser, "open", lambda url, *a, **k: calls.append(url) or True)
    return calls


def test_pdm_view_writes_a_standalone_page_for_a_cloud_and_opens_it(tmp_path, opened):
    from pdmcli.cli import run_cli

    cloud = _cloud(700, 4)
    np.save(tmp_path / "c.npy", cloud)
    assert run_cli(["view", str(tmp_path / "c.npy"), "--quiet"]) == 0
    page_path = tmp_path / "c.npy.html"
    page = page_path.read_text()
    (data,) = payloads(page)
    (panel,) = data["items"][0]["panels"]
    assert panel["n"] == 700 and np.array_equal(decoded(panel), cloud)
    # Self-contained: both scripts inlined (no src), so the one file opens anywhere.
    assert "<script src" not in page and all(f"/* {n} */" in page for n in ASSETS)
    assert (ASSET_DIR / "three.min.js").read_text() in page
    assert opened == [page_path.resolve().as_uri()]


def test_pdm_view_reads_meshes_and_tells_a_ply_mesh_from_a_ply_cloud(tmp_path, opened):
    from pdmcli.cli import run_cli
    from pdmcli.geometry.pointcloud import write_ply

    verts = _write_box(tmp_path / "box.obj")
    _write_box(tmp_path / "box.ply")
    write_ply(tmp_path / "cloud.ply", _cloud(300, 5))
    for name in ("box.obj", "box.ply", "cloud.ply"):
        assert run_cli(["view", str(tmp_path / name), "--out", str(tmp_path / f"{name}.page.html"), "--no-open",
                        "--quiet"]) == 0
    for name in ("box.obj", "box.ply"):
        (panel,) = payloads((tmp_path / f"{name}.page.html").read_text())[0]["items"][0]["panels"]
        mesh = panel["mesh"]
        positions = np.frombuffer(base64.b64decode(mesh["positions"]), "<f4").reshape(-1, 3)
        faces = np.frombuffer(base64.b64decode(mesh["faces"]), "<u4").reshape(-1, 3)
        assert mesh["n_faces"] == len(faces) == 12 and faces.max() == len(positions) - 1
        # Same box corners whatever the format did to the vertex order.
        assert sorted(map(tuple, positions.round(4))) == sorted(map(tuple, verts.round(4)))
    (panel,) = payloads((tmp_path / "cloud.ply.page.html").read_text())[0]["items"][0]["panels"]
    assert "mesh" not in panel and panel["n"] == 300
    assert opened == []  # --no-open


@pytest.mark.parametrize("name, content, message", [
    ("missing.ply", None, "file not found"),
    ("notes.txt", b"hello", "unsupported extension '.txt'"),
    ("bad.npy", b"not numpy", "cannot parse it"),
    ("bad.ply", b"plx nonsense", "not a PLY file"),
    ("flat.npy", "2d", "expected an (N, 3) array"),
])
def test_pdm_view_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, opened, name, content, message):
    from pdmcli.cli import run_cli

    path = tmp_path / name
    if content == "2d":
        np.save(path, np.zeros((5, 2)))
    elif content is not None:
        path.write_bytes(content)
    before = set(tmp_path.iterdir())
    assert run_cli(["view", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and len(err.splitlines()) == 1 and message in err, err
    assert set(tmp_path.iterdir()) == before and opened == []


def test_pdm_view_refuses_an_out_that_is_a_folder(tmp_path, capsys, opened):
    from pdmcli.cli import run_cli

    np.save(tmp_path / "c.npy", _cloud(10, 0))
    (tmp_path / "dir").mkdir()
    assert run_cli(["view", str(tmp_path / "c.npy"), "--out", str(tmp_path / "dir")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "is a directory" in err, err
    assert list((tmp_path / "dir").iterdir()) == [] and opened == []


# ---------------------------------------------------------------------------------------------- the browser
@pytest.fixture(scope="module")
def browser():
    from builders.browser import Browser, find_chromium

    binary = find_chromium()
    if binary is None:
        pytest.skip("no chromium binary found (apt-get install chromium, or set PDM_CHROMIUM); .ci/run installs it")
    with Browser(binary, width=1100, height=800) as b:
        yield b


def _colour_share(img: np.ndarray, rgb) -> float:
    """Share of the pixels drawn in the hue of ``rgb``, blue (31, 94, 180) or orange (214, 96, 20): the viewer
    shades a colour from dark to pale, but blue keeps blue well above red and orange the other way round, while
    the grey background, gaps and captions have both equal."""
    img = img.astype(int)
    sign = 1 if rgb[2] > rgb[0] else -1
    return float((sign * (img[..., 2] - img[..., 0]) > 40).mean())


@pytest.mark.slow  # a real headless Chromium
def test_the_report_viewer_draws_both_clouds_and_turns_when_dragged(tmp_path, browser):
    from builders.browser import crop, viewer_rect, wait_rendered

    from pdmcli.viz.splat import BLUE, ORANGE

    page, _ = _report(tmp_path)
    browser.open(page.as_uri())
    rect = viewer_rect(browser)
    before = crop(browser.screenshot(), rect)
    h, w = before.shape[:2]
    assert (h, w) == (int(rect["height"]), int(rect["width"])) and w == 2 * h  # two square panels
    left, right = before[:, : w // 2], before[:, w // 2:]
    # The reconstruction (blue) on the left, the ground truth (orange) on the right, each a sane share of its
    # panel, and neither colour in the other's panel.
    assert 0.03 < _colour_share(left, BLUE) < 0.6 and 0.03 < _colour_share(right, ORANGE) < 0.6
    assert _colour_share(left, ORANGE) < 0.002 and _colour_share(right, BLUE) < 0.002
    assert before.reshape(-1, 3).std(axis=0).min() > 10  # not a flat canvas

    n = browser.eval("window.pdmViewers[0].renders")
    cx, cy = rect["x"] + rect["width"] / 4, rect["y"] + rect["height"] / 2
    browser.drag(cx, cy, cx + 120, cy + 40)
    wait_rendered(browser, 0, n)
    after = crop(browser.screenshot(), rect)
    # The drag reached the viewer: 0.5 degree per pixel, the object following the pointer (right: azimuth up,
    # down: elevation up, from the report's first view 40 / 25) ...
    assert browser.eval("[window.pdmViewers[0].azimuth, window.pdmViewers[0].elevation]") == pytest.approx([100, 45])
    changed = (np.abs(after.astype(int) - before.astype(int)).sum(-1) > 60).mean()
    assert changed > 0.02, changed  # ... and the picture turned
    assert 0.03 < _colour_share(after[:, : w // 2], BLUE) < 0.6  # still the cloud, from elsewhere
    # Turning is shared: the ground truth panel changed too.
    assert (np.abs(after[:, w // 2:].astype(int) - right.astype(int)).sum(-1) > 60).mean() > 0.02

    # The second object (its ground truth missing): the select switches, the empty panel says why.
    n = browser.eval("window.pdmViewers[0].renders")
    browser.eval("var s = document.querySelector('.pdm-viewer select'); s.value = '1'; "
                 "s.dispatchEvent(new Event('change'))")
    wait_rendered(browser, 0, n)
    titles = browser.eval("Array.from(document.querySelectorAll('.pdm-viewer-title')).map(e => e.textContent)")
    assert titles == ["reconstruction · 2048 points", "ground truth (ground truth missing)"]
    second = crop(browser.screenshot(), rect)
    assert _colour_share(second[:, w // 2:], ORANGE) < 0.002 and _colour_share(second[:, : w // 2], BLUE) > 0.03
    # The static picture loads from file:// too (the fallback).
    assert browser.eval("document.querySelector('img[src=\"grid.png\"]').naturalWidth") == 8


@pytest.mark.slow  # a real headless Chromium
def test_the_report_falls_back_to_the_pictures_without_three_js(tmp_path, browser):
    page, _ = _report(tmp_path)
    (tmp_path / "viewer" / "three.min.js").unlink()
    browser.open(page.as_uri())
    browser.wait_for("window.pdmViewers && window.pdmViewers.length === 1")
    assert browser.eval("window.pdmViewers[0].error") == "three.js did not load"
    text = browser.eval("document.querySelector('.pdm-viewer').innerText")
    assert "Interactive view unavailable" in text and "static pictures" in text
    assert browser.eval("document.querySelectorAll('canvas').length") == 0


@pytest.mark.slow  # a real headless Chromium
def test_pdm_view_page_shows_a_mesh_in_the_browser(tmp_path, browser, opened):
    from builders.browser import crop, viewer_rect

    from pdmcli.cli import run_cli

    _write_box(tmp_path / "box.obj")
    assert run_cli(["view", str(tmp_path / "box.obj"), "--no-open", "--quiet"]) == 0
    shutil.copy(tmp_path / "box.obj.html", tmp_path / "moved.html")  # self-contained: works from anywhere
    browser.open((tmp_path / "moved.html").as_uri())
    img = crop(browser.screenshot(), viewer_rect(browser))
    grey = np.abs(img.astype(int) - 246).sum(-1) > 40
    assert 0.03 < grey.mean() < 0.7, grey.mean()
    assert len(np.unique(img[grey].reshape(-1, 3) // 16, axis=0)) >= 2  # shaded faces, not one flat colour
    assert html.unescape(browser.eval("document.title")) == "pdm view box.obj"
