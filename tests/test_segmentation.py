"""GrabCut segmentation of photos without a mask (pdmcli/imaging/segmentation.py): the silhouette of a rendered object on a
photo-like background, the one-line refusals, determinism, the clean-up of the mask. OpenCV is a core dependency:
no skip when it is missing (a broken install should fail here)."""

from __future__ import annotations

import numpy as np
import pytest

from pdmcli.errors import UserError
from pdmcli.imaging.images import load_mask
from pdmcli.imaging.segmentation import _largest_component_filled, mask_png_bytes, segment_object

# Five synthetic objects (category, seed): one of each category, on the room-like photo background of the
# synthetic Pix3D writer (gradient wall with wallpaper stripes, panels, a tiled or boarded floor, sensor noise).
CASES = [("chair", 0), ("table", 1), ("sofa", 2), ("airplane", 5), ("car", 4)]
# A known failure of border mode (pinned below): a small light airplane (4 % of the photo) beside a wall panel
# that does not touch the border; GrabCut's border model takes the panel for the object, a box fixes it.
PANEL_CASE = ("airplane", 3)
# Measured (OpenCV 5.1, 128 px): IoU with the border model 1.000 / 0.825 / 0.763 / 0.804 / 0.997 (mean 0.878),
# with a box 4 px around the silhouette 1.000 / 0.825 / 0.996 / 0.804 / 0.998 (mean 0.925); the box itself as
# the mask scores 0.40 / 0.31 / 0.46 / 0.26 / 0.62. Over 30 such photos (6 seeds x 5 categories) the border
# model's mean is 0.88 and the box's 0.92, with medians 0.95 / 0.97. The thresholds leave a margin for other
# OpenCV versions.
MIN_IOU = {"border": 0.7, "bbox": 0.75}
MEAN_IOU = {"border": 0.83, "bbox": 0.87}


def _photo(category: str, seed: int, size: int = 128):
    """(rgb (size, size, 3) uint8, true silhouette (size, size) bool): a rendered object composited on a photo."""
    import torch

    from pdmcli.data.synth.pix3d_writer import photo_background
    from pdmcli.data.synth.render import render_mesh
    from pdmcli.data.synth.shapes import make_object, surface_texture
    from pdmcli.geometry.cameras import camera_from_r2n2

    rng = np.random.default_rng(seed)
    mesh = make_object(category, rng)
    cam = camera_from_r2n2(30.0 + 40 * seed, 25.0, 0.8, image_size=size, dtype=torch.float64)
    r = render_mesh(mesh, cam, background=photo_background(rng, size, size), supersample=1,
                    texture=surface_texture(mesh))
    return r.rgba[..., :3], r.mask


def _iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


def _box(gt, pad=4):
    ys, xs = np.nonzero(gt)
    return (int(xs.min()) - pad, int(ys.min()) - pad, int(xs.max()) + 1 + pad, int(ys.max()) + 1 + pad)


def _one_line(err: pytest.ExceptionInfo) -> str:
    msg = str(err.value)                           # the library's wording; the CLI's names the options
    assert "\n" not in msg and "pass mask FILE or bbox" in msg
    assert "--mask FILE or --bbox" in err.value.cli_message
    return msg


@pytest.fixture(scope="module")
def photos():
    return [_photo(c, s) for c, s in CASES]


def test_border_mode_takes_an_inner_wall_panel_for_the_object_and_a_box_fixes_it():
    img, gt = _photo(*PANEL_CASE)
    border = segment_object(img, None).mask
    boxed = segment_object(img, _box(gt)).mask
    panel = border & ~gt                                  # what border mode adds: the panel, not the object
    assert _iou(border, gt) < 0.6 and panel.sum() > gt.sum() * 0.5
    assert _iou(boxed, gt) >= 0.9


@pytest.mark.parametrize("mode", ["border", "bbox"])
def test_mask_matches_the_true_silhouette_and_beats_the_box(photos, mode):
    ious = []
    for (cat, seed), (img, gt) in zip(CASES, photos):
        box = _box(gt)
        seg = segment_object(img, None if mode == "border" else box)
        assert seg.mask.shape == gt.shape and seg.mask.dtype == bool
        assert seg.method == f"grabcut-{mode}"
        assert seg.foreground_fraction == pytest.approx(seg.mask.mean())
        ys, xs = np.nonzero(seg.mask)
        assert seg.bbox == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        iou = _iou(seg.mask, gt)
        # The naive twin: the (padded) box itself as the mask; GrabCut must do clearly better on every photo.
        rect = np.zeros_like(gt)
        rect[box[1]:box[3], box[0]:box[2]] = True
        assert iou >= MIN_IOU[mode] and iou > _iou(rect, gt) + 0.2, (cat, seed, iou)
        ious.append(iou)
    assert np.mean(ious) >= MEAN_IOU[mode], ious


def test_bbox_confines_the_mask(photos):
    img, gt = photos[0]
    x0, y0, x1, y1 = _box(gt)
    half = (x0, y0, (x0 + x1) // 2, y1)  # a box over the object's left half only
    seg = segment_object(img, half)
    assert not seg.mask[:, half[2]:].any() and not seg.mask[:, :x0].any()
    assert seg.mask.sum() <= (gt[:, :half[2]]).sum() * 1.05


def test_deterministic_whatever_ran_before(photos):
    img, gt = photos[1]
    a = segment_object(img, seed=3)
    segment_object(photos[2][0], seed=11)  # moves OpenCV's RNG on
    b = segment_object(img, seed=3)
    np.testing.assert_array_equal(a.mask, b.mask)
    assert a.bbox == b.bbox and a.foreground_fraction == b.foreground_fraction


@pytest.mark.parametrize("kind", ["grey", "black", "noise"])
def test_blank_image_is_refused(kind):
    rng = np.random.default_rng(0)
    img = {"grey": np.full((72, 96, 3), 128, np.uint8), "black": np.zeros((72, 96, 3), np.uint8),
           "noise": rng.integers(0, 256, (72, 96, 3)).astype(np.uint8)}[kind]
    with pytest.raises(UserError) as err:
        segment_object(img)
    assert "found no object" in _one_line(err)


def _frame_filling(margin: int, H: int = 96, W: int = 96):
    """A striped, noisy object covering the frame but a ``margin`` of plain blue background."""
    rng = np.random.default_rng(0)
    xx = np.mgrid[0:H, 0:W][1]
    obj = (np.sin(xx * 0.7)[..., None] * 60 + np.array([150, 60, 40]) + rng.normal(0, 8, (H, W, 3)))
    img = np.full((H, W, 3), (40, 120, 200), np.uint8)
    img[margin:H - margin, margin:W - margin] = obj.clip(0, 255).astype(np.uint8)[margin:H - margin,
                                                                                  margin:W - margin]
    return img


@pytest.mark.parametrize("bbox", [None, (0, 0, 96, 96)])
def test_frame_filling_object_is_refused(bbox):
    # 4 px of background on a 96 px frame: the object fills all the border band (3 px) leaves.
    with pytest.raises(UserError) as err:
        segment_object(_frame_filling(4), bbox)
    assert "covers the whole frame" in _one_line(err)
    # Running off the edges: the border band is the object, so the background model is too; also refused.
    with pytest.raises(UserError) as err:
        segment_object(_frame_filling(0), bbox)
    _one_line(err)
    # The same object with a clear margin is found, exactly.
    seg = segment_object(_frame_filling(10), bbox)
    assert seg.bbox == (10, 10, 86, 86) and seg.mask.sum() == 76 * 76


def test_working_resolution_scales_back(photos):
    img, gt = photos[0]
    full = segment_object(img)
    small = segment_object(img, max_side=64)  # GrabCut at half size, the mask scaled back to 128 x 128
    assert small.mask.shape == gt.shape
    assert _iou(small.mask, full.mask) >= 0.8 and _iou(small.mask, gt) >= 0.8


def test_bad_bbox_and_bad_arrays():
    img = _frame_filling(10)
    with pytest.raises(UserError) as err:
        segment_object(img, (50, 10, 40, 60))
    assert "\n" not in str(err.value) and "x0 < x1" in str(err.value)
    with pytest.raises(ValueError):
        segment_object(img[..., 0])
    with pytest.raises(ValueError):
        segment_object(img.astype(np.float32))
    with pytest.raises(ValueError):
        segment_object(img, iterations=0)


def test_largest_component_kept_and_only_small_holes_filled():
    m = np.zeros((40, 40), bool)
    m[5:35, 5:25] = True          # the object: 30 x 20 = 600 px
    m[10, 10:12] = False          # a 2 px speckle hole: filled (< 1 % of the ~490 px object)
    m[20:30, 10:20] = False       # a 100 px hole: a real gap, kept
    m[5:8, 5:8] = False           # a notch open to the outside: not a hole, kept
    m[2:5, 30:33] = True          # a 9 px stray blob: dropped
    out = _largest_component_filled(m)
    expect = np.zeros((40, 40), bool)
    expect[5:35, 5:25] = True
    expect[20:30, 10:20] = False
    expect[5:8, 5:8] = False
    np.testing.assert_array_equal(out, expect)
    assert not _largest_component_filled(np.zeros((8, 8), bool)).any()


def test_mask_png_reads_back_as_the_same_mask(tmp_path, photos):
    seg = segment_object(photos[4][0])
    path = tmp_path / "photo.mask.png"
    path.write_bytes(mask_png_bytes(seg.mask))
    np.testing.assert_array_equal(load_mask(path, size=seg.mask.shape), seg.mask.astype(np.uint8))
    line = seg.describe()
    assert "\n" not in line and "GrabCut" in line and f"{100 * seg.foreground_fraction:.1f} %" in line
