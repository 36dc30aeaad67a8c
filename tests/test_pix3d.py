"""Pix3D loader on hand-made fixtures in the real pix3d.json format (masks splatted from the model with the
entry's own camera, independently of the loader)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from pdmcli.data import pix3d
from pdmcli.data.config import DataConfig
from pdmcli.data.meshes import sample_surface
from pdmcli.data.records import combine_stats, point_stats
from pdmcli.errors import DataError
from pdmcli.geometry.cameras import Camera, SquareCrop

from builders.pix3d_files import photo_area_in_crop, points_in_mask, write_pix3d


@pytest.fixture
def pix3d_root(tmp_path):
    root = tmp_path / "pix3d"
    entries = write_pix3d(root, {"chair": 6, "sofa": 3}, truncate_every=3)
    return root, entries


def test_split_json_order_floor_80(pix3d_root):
    root, entries = pix3d_root
    idx = pix3d.build_index(root, DataConfig())
    assert idx.categories == ["chair", "sofa"]
    chairs = [e for e in idx.entries if e.category == "chair"]
    assert [e.source_id for e in chairs] == [e["img"] for e in entries if e["category"] == "chair"]
    assert [e.split for e in chairs] == ["train"] * 4 + ["test"] * 2  # int(0.8 * 6) = 4
    assert [e.split for e in idx.entries if e.category == "sofa"] == ["train", "train", "test"]
    assert chairs[0].uid == "chair_0001"
    assert len(idx.objects) == 2  # photos share their model


def test_exclude_occluded_after_split(pix3d_root):
    root, _ = pix3d_root
    base = pix3d.build_index(root, DataConfig())
    idx = pix3d.build_index(root, DataConfig(exclude_occluded=True))
    kept = {e.uid: e.split for e in idx.entries}
    assert all(base_e.split == kept[base_e.uid] for base_e in base.entries if base_e.uid in kept)  # no side change
    assert len(idx.entries) == len(base.entries) - 3  # k % 3 == 1: chairs 1, 4 and sofa 1
    assert all(s.reason.startswith("excluded: occluded") for s in idx.skipped)


def test_path_leaving_root_is_skipped(pix3d_root, tmp_path):
    root, entries = pix3d_root
    outside = tmp_path / "secret.png"
    Image.new("RGB", (20, 20)).save(outside)
    entries[0]["img"] = "../secret.png"
    entries[1]["mask"] = "/etc/passwd"
    (root / "img" / "link.png").symlink_to(outside)
    entries[2]["img"] = "img/link.png"
    (root / "pix3d.json").write_text(json.dumps(entries))
    idx = pix3d.build_index(root, DataConfig())
    reasons = {s.source: s.reason for s in idx.skipped}
    assert len(reasons) == 3 and all("path leaves the dataset root" in r for r in reasons.values())
    assert len(idx.entries) == len(entries) - 3


def test_malformed_entries_skipped(pix3d_root):
    root, entries = pix3d_root
    del entries[0]["rot_mat"]
    entries[1]["bbox"] = [1, 2, "x", 4]
    entries[2]["focal_length"] = -3
    entries.append("not an object")
    (root / "pix3d.json").write_text(json.dumps(entries))
    idx = pix3d.build_index(root, DataConfig())
    reasons = [s.reason for s in idx.skipped]
    assert any("lacks rot_mat" in r for r in reasons)
    assert any("not finite numbers" in r for r in reasons)
    assert any("not positive" in r for r in reasons)
    assert any("no category" in r for r in reasons)


def test_missing_json_fails_at_once(tmp_path):
    with pytest.raises(DataError, match="pix3d.json not found under .*expects ROOT/pix3d.json"):
        pix3d.build_index(tmp_path, DataConfig())
    (tmp_path / "pix3d.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        pix3d.build_index(tmp_path, DataConfig())


def test_crop_square_matches_camera_crop():
    """A single bright pixel lands where Camera.crop_resize says, also when the crop leaves the image."""
    img = np.zeros((50, 60), np.uint8)
    img[20, 30] = 255  # centre (30.5, 20.5)
    crop = SquareCrop(x0=10.0, y0=-15.0, side=70.0, out_size=35)  # s = 0.5, leaves the top of the image
    out = pix3d.crop_square(img, crop)
    i, j = np.unravel_index(np.argmax(out), out.shape)
    K = torch.eye(3, dtype=torch.float64)[None]
    cam = Camera(torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, dtype=torch.float64), K, (50, 60))
    cam2 = cam.crop_resize(crop.x0, crop.y0, crop.side, crop.out_size)
    u, v = (cam2.K[0] @ torch.tensor([30.5, 20.5, 1.0], dtype=torch.float64))[:2].tolist()
    assert (j, i) == (int(np.floor(u)), int(np.floor(v)))
    # the padded band (rows from y < 0) is black, the rest keeps the image's mean brightness (area-preserving)
    assert out[: int(15 * 0.5) - 1].max() == 0
    np.testing.assert_allclose(out.astype(float).sum() / 0.25, 255.0, rtol=0.1)


def test_crop_square_identity():
    img = np.random.default_rng(0).integers(0, 256, (40, 40, 3), dtype=np.uint8)
    out = pix3d.crop_square(img, SquareCrop(5.0, 7.0, 20.0, 20))
    np.testing.assert_array_equal(out, img[7:27, 5:25])


def test_view_camera_mask_invariant_and_truncation(pix3d_root):
    root, entries = pix3d_root
    cfg = DataConfig()
    idx = pix3d.build_index(root, cfg)
    objs = {o.key: o for o in idx.objects}
    by_img = {e["img"]: e for e in entries}
    assert any(e["truncated"] for e in entries)
    for en in idx.entries:
        v = pix3d.load_view(en, root, cfg)
        geo = pix3d.load_geometry(objs[en.object_key], root, cfg)
        assert v.image.shape == (224, 224, 3) and v.mask.shape == (224, 224)
        e = by_img[en.source_id]
        valid = photo_area_in_crop(e)
        assert points_in_mask(geo.points, v.R, v.T, v.K, v.mask, valid) >= 0.95, en.uid
        if not e["truncated"]:
            assert points_in_mask(geo.points, v.R, v.T, v.K, v.mask) >= 0.95, en.uid
        # the padding outside the photo is black in the image and 0 in the mask (beyond the 1-2 px the
        # antialiasing filter blurs across the photo's edge)
        far = ~photo_area_in_crop(e, margin_px=2.0)
        assert v.mask[far].sum() == 0 and v.image[far].sum() == 0
        if e["truncated"]:
            assert far.any()


def test_per_shape_normalisation_by_hand(pix3d_root):
    root, _ = pix3d_root
    cfg = DataConfig(num_points=1000)
    idx = pix3d.build_index(root, cfg)
    obj = idx.objects[0]
    geo = pix3d.load_geometry(obj, root, cfg)
    import trimesh

    mesh = trimesh.load(root / obj.info["model"], force="mesh", process=False)
    from pdmcli.data.records import seed_for

    pts = sample_surface(mesh, 1000, seed_for(0, "points", obj.key))
    np.testing.assert_array_equal(geo.points, pts)
    stats = combine_stats([point_stats(geo.points)], ddof=0)
    np.testing.assert_allclose(stats.mean, pts.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats.scale, pts.reshape(-1).std(), rtol=1e-10)  # numpy's flattened std
    np.testing.assert_array_equal(geo.canonical, [[0, 0, -1], [0, 1, 0], [1, 0, 0]])


@pytest.mark.parametrize("damage, match", [
    ("missing_image", "file not found"),
    ("text_image", "not an image"),
    ("wrong_size", "but pix3d.json says img_size"),
    ("missing_mask", "mask .*file not found"),
    ("empty_mask", "empty"),
    ("bbox_outside", "lies entirely outside"),
])
def test_bad_views(pix3d_root, damage, match):
    root, entries = pix3d_root
    e = entries[0]
    if damage == "missing_image":
        (root / e["img"]).unlink()
    elif damage == "text_image":
        (root / e["img"]).write_text("hello")
    elif damage == "wrong_size":
        Image.new("RGB", (30, 30)).save(root / e["img"])
    elif damage == "missing_mask":
        (root / e["mask"]).unlink()
    elif damage == "empty_mask":
        w, h = e["img_size"]
        Image.new("L", (w, h), 0).save(root / e["mask"])
    elif damage == "bbox_outside":
        w, h = e["img_size"]
        e["bbox"] = [w + 5, 2, w + 40, 30]
    (root / "pix3d.json").write_text(json.dumps(entries))
    idx = pix3d.build_index(root, DataConfig())
    en = next(x for x in idx.entries if x.source_id == e["img"])
    with pytest.raises(DataError, match=match):
        pix3d.load_view(en, root, DataConfig())


def test_mask_of_another_photo_falls_back_to_the_model_silhouette(pix3d_root, tmp_path):
    """Pix3D's img/table/1749.jpg and img/table/0045.png have masks of other photos (another size;
    xingyuansun/pix3d#18): the reference keeps them (it reads no mask), so pdm keeps them with the model's
    silhouette in the entry's pose, and lists them in the datacard."""
    from pdmcli.data.preprocess import preprocess

    root, entries = pix3d_root
    e = entries[0]
    good = pix3d.load_view(next(x for x in pix3d.build_index(root, DataConfig()).entries
                                if x.source_id == e["img"]), root, DataConfig())
    Image.new("L", (30, 30), 255).save(root / e["mask"])          # another photo's mask: another size
    idx = pix3d.build_index(root, DataConfig())
    en = next(x for x in idx.entries if x.source_id == e["img"])
    assert en.info["mask_fallback"] and e["img"] in idx.notes["mask_fallback"]
    v = pix3d.load_view(en, root, DataConfig())
    # the rendered silhouette lies inside the mask the builder splatted (3x3-dilated) from the same model and
    # pose, and fills most of it
    inter = (v.mask & good.mask).sum()
    assert inter / v.mask.sum() > 0.99 and inter / good.mask.sum() > 0.8, (inter, v.mask.sum(), good.mask.sum())
    np.testing.assert_array_equal(v.image, good.image)
    report = preprocess("pix3d", root, tmp_path / "data", cfg=DataConfig(num_points=256, image_size=64))
    assert report.total == len(entries) and not report.skipped       # every entry kept, as the reference
    card = json.loads((tmp_path / "data" / "datacard.json").read_text())
    assert e["img"] in card["notes"]["mask_fallback"]
    assert e["img"] in (tmp_path / "data" / "datacard.md").read_text()


def test_exclude_slightly_occluded_after_split(pix3d_root):
    root, entries = pix3d_root
    for k, e in enumerate(entries):
        e["slightly_occluded"] = k % 2 == 0
    (root / "pix3d.json").write_text(json.dumps(entries))
    base = pix3d.build_index(root, DataConfig())
    idx = pix3d.build_index(root, DataConfig(exclude_slightly_occluded=True))
    assert [x.uid for x in idx.entries] == [x.uid for x, e in zip(base.entries, entries)
                                            if not e["slightly_occluded"]]
    assert {x.uid: (x.split, x.rank) for x in idx.entries}.items() <= {x.uid: (x.split, x.rank)
                                                                      for x in base.entries}.items()
    assert all(s.reason.startswith("excluded: slightly occluded") for s in idx.skipped)
    assert pix3d.build_index(root, DataConfig()).skipped == []     # off by default


@pytest.mark.parametrize("content, match", [
    ("garbage \x00\x01 not a mesh", "cannot be read|has no faces"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "has no faces"),
])
def test_bad_meshes(pix3d_root, content, match):
    root, _ = pix3d_root
    (root / "model" / "chair" / "m0" / "model.obj").write_text(content)
    idx = pix3d.build_index(root, DataConfig())
    obj = next(o for o in idx.objects if o.category == "chair")
    with pytest.raises(DataError, match=match):
        pix3d.load_geometry(obj, root, DataConfig())


def test_counts_and_subsets_equal_the_references(tmp_path):
    """The reference (experiments/dataset/pix3d.py of NWUzhouwei/PDM) keeps every entry: per category in json
    order, ``cat[:int(0.8 n)]`` train, its first ``int(len * ratio)`` the subset, the rest test. A photo with
    another photo's mask is kept (pdm's fallback)."""
    from pdmcli.data.dataset import load_index
    from pdmcli.data.preprocess import preprocess

    root = tmp_path / "pix3d"
    entries = write_pix3d(root, {"chair": 21, "sofa": 25})
    Image.new("L", (30, 30), 255).save(root / entries[0]["mask"])
    report = preprocess("pix3d", root, tmp_path / "data", cfg=DataConfig(num_points=128, image_size=32))
    assert not report.skipped
    index = load_index(tmp_path / "data")
    for cat in ("chair", "sofa"):
        cat_json = [e["img"] for e in entries if e["category"] == cat]
        train, test = cat_json[: int(len(cat_json) * 0.8)], cat_json[int(len(cat_json) * 0.8):]
        for ratio in (0.1, 0.5, 1.0):
            got = [r["source_id"] for r in select_rows_of(index, "train", ratio, cat)]
            assert got == train[: int(len(train) * ratio)], (cat, ratio)
        assert [r["source_id"] for r in select_rows_of(index, "test", 1.0, cat)] == test


def select_rows_of(index, split, ratio, cat):
    from pdmcli.data.dataset import select_rows

    return select_rows(index, split, ratio, [cat])
