"""ShapeNet-R2N2 loader on hand-made fixtures in the real on-disk format.

The fixture's silhouettes are made by splatting the ground-truth cloud with the camera of each metadata row,
independently of the loader, so a wrong axis map, camera or resize moves the projected points off the mask.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from pdmcli.data import r2n2
from pdmcli.data.config import DataConfig
from pdmcli.data.records import EntryRef, ObjectRef
from pdmcli.errors import DataError
from pdmcli.geometry.cameras import camera_from_r2n2

from builders.r2n2_files import CHAIR, PLANE, v1_to_v2, write_r2n2


@pytest.fixture
def r2n2_root(tmp_path):
    root = tmp_path / "r2n2"
    clouds = write_r2n2(root, {CHAIR: 5, PLANE: 3})
    return root, clouds


def test_index_split_rule_sorted_80_20(r2n2_root):
    root, clouds = r2n2_root
    idx = r2n2.build_index(root, DataConfig())
    assert idx.categories == ["airplane", "chair"]  # all synsets found, sorted by synset
    chairs = sorted(clouds[CHAIR])
    train = [e.object_key for e in idx.entries if e.category == "chair" and e.split == "train"]
    test = [e.object_key for e in idx.entries if e.category == "chair" and e.split == "test"]
    assert train == [f"{CHAIR}_{i}" for i in chairs[:4]] and test == [f"{CHAIR}_{chairs[4]}"]
    planes = [e for e in idx.entries if e.category == "airplane"]
    assert [e.split for e in planes] == ["train", "train", "test"]  # floor(0.8 * 3) = 2
    assert all(e.view == 0 for e in idx.entries)  # view 00 by default
    assert [e.rank for e in idx.entries if e.category == "chair" and e.split == "train"] == [0, 1, 2, 3]


def test_index_views_all_and_categories_by_name_or_synset(r2n2_root):
    root, _ = r2n2_root
    idx = r2n2.build_index(root, DataConfig(views="all", categories=["chair"]))
    assert idx.categories == ["chair"] and len(idx.entries) == 5 * 2
    assert sorted({e.view for e in idx.entries}) == [0, 1]
    idx2 = r2n2.build_index(root, DataConfig(categories=[PLANE, "chair"]))
    assert idx2.categories == ["airplane", "chair"]
    with pytest.raises(DataError, match="category 'sofa' not found"):
        r2n2.build_index(root, DataConfig(categories=["sofa"]))


def test_index_views_train_all_keeps_one_photo_per_test_object(r2n2_root):
    root, _ = r2n2_root
    every = r2n2.build_index(root, DataConfig(views="all", categories=["chair"]))
    first = r2n2.build_index(root, DataConfig(categories=["chair"]))
    mixed = r2n2.build_index(root, DataConfig(views="train-all", categories=["chair"]))
    # training entries as with "all", test entries as with "first", in the same order
    assert [e for e in mixed.entries if e.split == "train"] == [e for e in every.entries if e.split == "train"]
    assert [e for e in mixed.entries if e.split == "test"] == [e for e in first.entries if e.split == "test"]
    assert len([e for e in mixed.entries if e.split == "train"]) == 4 * 2
    assert mixed.objects == first.objects


@pytest.mark.parametrize("fmt", ["reference", "synset_major"])
def test_split_file_order_and_missing_ids(r2n2_root, fmt):
    root, clouds = r2n2_root
    ids = sorted(clouds[CHAIR])
    train, test = [ids[3], ids[0], "ghost"], [ids[4], ids[1]]
    if fmt == "reference":
        split = {"train": {CHAIR: {i: [0] for i in train}}, "test": {CHAIR: {i: [0] for i in test}}}
        (root / "R2N2_split.json").write_text(json.dumps(split))
    else:
        (root / "splits").mkdir()
        (root / "splits" / "r2n2_split.json").write_text(json.dumps({CHAIR: {"train": train, "test": test}}))
    idx = r2n2.build_index(root, DataConfig(categories=["chair"]))
    got_train = [e.object_key.split("_", 1)[1] for e in idx.entries if e.split == "train"]
    got_test = [e.object_key.split("_", 1)[1] for e in idx.entries if e.split == "test"]
    assert got_train == [ids[3], ids[0]] and got_test == [ids[4], ids[1]]  # file order; ids[2] in neither
    assert [s.reason for s in idx.skipped] == ["listed in the split file but has no rendering folder"]


def test_missing_layout_fails_at_once(tmp_path):
    with pytest.raises(DataError, match=r"ShapeNetRendering/ not found under .*expects ROOT/ShapeNetRendering/"):
        r2n2.build_index(tmp_path, DataConfig())
    (tmp_path / "ShapeNetRendering").mkdir()
    with pytest.raises(DataError, match="ShapeNetCore.v2.PC15k/ not found"):
        r2n2.build_index(tmp_path, DataConfig())


def test_geometry_maps_v2_to_v1_and_keeps_full_cloud_stats(r2n2_root):
    root, clouds = r2n2_root
    oid = sorted(clouds[CHAIR])[1]  # stored under PC15k .../val/
    obj = ObjectRef(f"{CHAIR}_{oid}", "chair", "x", {"synset": CHAIR, "id": oid})
    geo = r2n2.load_geometry(obj, root, DataConfig(num_points=500))
    full = v1_to_v2(clouds[CHAIR][oid]).astype(np.float32).astype(np.float64)
    full_v1 = np.stack([-full[:, 2], full[:, 1], -full[:, 0]], axis=1)  # the reference's transform, by hand
    assert geo.stat_count == 3000
    np.testing.assert_allclose(geo.stat_sum, full_v1.sum(0), rtol=1e-12)
    np.testing.assert_allclose(geo.stat_sumsq, np.square(full_v1).sum(), rtol=1e-12)
    assert geo.points.shape == (500, 3)
    # every chosen point is a point of the mapped cloud, and no point is chosen twice
    d = np.abs(geo.points[:, None, :] - full_v1[None]).sum(-1).min(1)
    assert d.max() < 1e-12 and len(np.unique(geo.points, axis=0)) == 500
    np.testing.assert_array_equal(geo.canonical, np.eye(3))


def test_view_image_mask_and_camera(r2n2_root):
    root, clouds = r2n2_root
    oid = sorted(clouds[CHAIR])[0]
    rdir = f"ShapeNetRendering/{CHAIR}/{oid}/rendering"
    entry = EntryRef("u", "chair", "train", 0, f"{CHAIR}_{oid}", f"ShapeNetRendering/{CHAIR}/{oid}/01", 1,
                     {"rendering": rdir})
    view = r2n2.load_view(entry, root, DataConfig())
    rgba = np.asarray(Image.open(root / rdir / "01.png"))
    assert view.image.shape == (224, 224, 3) and view.mask.shape == (224, 224)
    # RGB resized per channel without premultiplying alpha (the reference splits the channels)
    ref = np.asarray(Image.fromarray(np.ascontiguousarray(rgba[..., 0])).resize((224, 224), Image.BILINEAR))
    np.testing.assert_array_equal(view.image[..., 0], ref)
    alpha = np.asarray(Image.fromarray(np.ascontiguousarray(rgba[..., 3])).resize((224, 224), Image.BILINEAR))
    np.testing.assert_array_equal(view.mask, (alpha > 0).astype(np.uint8))
    row = [float(v) for v in (root / rdir / "rendering_metadata.txt").read_text().splitlines()[1].split()]
    cam = camera_from_r2n2(row[0], row[1], row[3], image_size=224)
    np.testing.assert_allclose(view.R, cam.R[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(view.K, cam.K[0].numpy(), atol=1e-4)


def test_projected_ground_truth_on_mask(r2n2_root):
    """The raw loader output (before normalisation): mapped cloud + camera land on the silhouette."""
    import torch

    from pdmcli.geometry.cameras import Camera

    root, clouds = r2n2_root
    cfg = DataConfig(views="all")
    idx = r2n2.build_index(root, cfg)
    objs = {o.key: o for o in idx.objects}
    for e in idx.entries:
        geo = r2n2.load_geometry(objs[e.object_key], root, cfg)
        v = r2n2.load_view(e, root, cfg)
        uv = Camera.from_numpy(v.R, v.T, v.K, (224, 224)).project(torch.as_tensor(geo.points[None])).uv[0].numpy()
        j, i = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (i >= 0) & (i < 224) & (j >= 0) & (j < 224)
        inside = np.zeros(len(uv), bool)
        inside[ok] = v.mask[i[ok], j[ok]] > 0
        assert inside.mean() >= 0.95, e.uid
        # and a wrong axis map would not: the raw v2 cloud misses the mask
        wrong = v1_to_v2(geo.points)
        uv2 = Camera.from_numpy(v.R, v.T, v.K, (224, 224)).project(torch.as_tensor(wrong[None])).uv[0].numpy()
        j2, i2 = np.floor(uv2[:, 0]).astype(int), np.floor(uv2[:, 1]).astype(int)
        ok2 = (i2 >= 0) & (i2 < 224) & (j2 >= 0) & (j2 < 224)
        assert (v.mask[i2[ok2], j2[ok2]] > 0).sum() / len(uv2) < 0.95


@pytest.mark.parametrize("damage, match", [
    ("metadata_garbage", "is not 'azimuth elevation"),
    ("metadata_short", "has 1 rows, view 1 has none"),
    ("opaque", "no transparent background"),
    ("empty_alpha", "empty silhouette"),
])
def test_bad_views(r2n2_root, damage, match):
    root, clouds = r2n2_root
    oid = sorted(clouds[CHAIR])[0]
    rdir = root / "ShapeNetRendering" / CHAIR / oid / "rendering"
    meta = rdir / "rendering_metadata.txt"
    if damage == "metadata_garbage":
        meta.write_text("a b c d e\n" * 2)
    elif damage == "metadata_short":
        meta.write_text(meta.read_text().splitlines()[0] + "\n")
    elif damage == "opaque":
        Image.new("RGB", (137, 137), (9, 9, 9)).save(rdir / "01.png")
    elif damage == "empty_alpha":
        Image.new("RGBA", (137, 137), (9, 9, 9, 0)).save(rdir / "01.png")
    entry = EntryRef("u", "chair", "train", 0, f"{CHAIR}_{oid}", f"ShapeNetRendering/{CHAIR}/{oid}/01", 1,
                     {"rendering": f"ShapeNetRendering/{CHAIR}/{oid}/rendering"})
    with pytest.raises(DataError, match=match):
        r2n2.load_view(entry, root, DataConfig())


@pytest.mark.parametrize("cloud, match", [
    (np.zeros((0, 3), np.float32), r"shape \(0, 3\)"),
    (np.full((10, 3), np.nan, np.float32), "NaN or inf"),
    (np.zeros((10, 3), np.float32), "zero extent"),
    (np.zeros((10, 2), np.float32), "expected"),
])
def test_bad_clouds(r2n2_root, cloud, match):
    root, clouds = r2n2_root
    oid = sorted(clouds[CHAIR])[0]
    np.save(root / "ShapeNetCore.v2.PC15k" / CHAIR / "train" / f"{oid}.npy", cloud)
    obj = ObjectRef(f"{CHAIR}_{oid}", "chair", "x", {"synset": CHAIR, "id": oid})
    with pytest.raises(DataError, match=match):
        r2n2.load_geometry(obj, root, DataConfig())


def test_missing_and_corrupt_cloud(r2n2_root):
    root, clouds = r2n2_root
    oid = sorted(clouds[CHAIR])[0]
    path = root / "ShapeNetCore.v2.PC15k" / CHAIR / "train" / f"{oid}.npy"
    obj = ObjectRef(f"{CHAIR}_{oid}", "chair", "x", {"synset": CHAIR, "id": oid})
    path.write_bytes(b"not a numpy file")
    with pytest.raises(DataError, match="cannot be read as a .npy"):
        r2n2.load_geometry(obj, root, DataConfig())
    path.unlink()
    with pytest.raises(DataError, match="no ground-truth cloud"):
        r2n2.load_geometry(obj, root, DataConfig())
