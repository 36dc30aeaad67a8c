"""`pdm preprocess` library: the projection invariant on the synthetic generator's output (both formats) and on
hand-made fixtures, the normalisation recomputed by hand, determinism across worker counts, resumability, and
every bad-input case (skipped with its reason, or one DataError line with on_error="fail")."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pdmcli.data.config import DataConfig
from pdmcli.data.preprocess import preprocess, read_npz
from pdmcli.errors import DataError

from builders.pix3d_files import photo_area_in_crop, points_in_mask, write_pix3d
from builders.r2n2_files import CHAIR, PLANE, write_r2n2

V2_TO_V1 = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def _npzs(data_dir: Path) -> dict[str, dict]:
    index = json.loads((data_dir / "index.json").read_text())
    return {r["uid"]: read_npz(data_dir / r["file"]) for r in index["objects"]}


def _bytes(data_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((data_dir / "objects").glob("*.npz"))}


# --------------------------------------------------------------------------------------------- synthetic data
@pytest.fixture(scope="module")
def synth_r2n2(tmp_path_factory):
    from pdmcli.data.synth import synthesize

    root = tmp_path_factory.mktemp("synth") / "r2n2"
    synthesize(root, fmt="r2n2", categories=["chair", "airplane"], per_category=4, seed=3, views=3)
    return root


@pytest.fixture(scope="module")
def synth_pix3d(tmp_path_factory):
    from pdmcli.data.synth import synthesize

    root = tmp_path_factory.mktemp("synth") / "pix3d"
    synthesize(root, fmt="pix3d", categories=["chair", "sofa"], per_category=5, seed=3)
    return root


def test_synth_r2n2_invariant_and_split_normalisation(synth_r2n2, tmp_path):
    rep = preprocess("r2n2", synth_r2n2, tmp_path / "data", cfg=DataConfig(views="all"))
    assert rep.counts == {"chair": {"train": 9, "test": 3}, "airplane": {"train": 9, "test": 3}}
    index = json.loads((tmp_path / "data" / "index.json").read_text())
    card = json.loads((tmp_path / "data" / "datacard.json").read_text())
    npz = _npzs(tmp_path / "data")
    for uid, z in npz.items():
        assert z["image"].shape == (224, 224, 3) and z["points"].shape == (4096, 3)
        assert points_in_mask(z["points"], z["R"], z["T"], z["K"], z["mask"]) >= 0.95, uid
    # split-wide statistics by hand: all full PC15k clouds of the split, mapped to v1, std of all coordinates
    for cat, syn in (("chair", CHAIR), ("airplane", PLANE)):
        for split in ("train", "test"):
            rows = [r for r in index["objects"] if r["category"] == cat and r["split"] == split]
            ids = sorted({r["object"].split("_", 1)[1] for r in rows})
            clouds = [np.load(next((synth_r2n2 / "ShapeNetCore.v2.PC15k" / syn).glob(f"*/{i}.npy"))).astype(
                np.float64) @ V2_TO_V1.T for i in ids]
            allp = np.concatenate(clouds)
            mean, std = allp.mean(0), allp.reshape(-1).std(ddof=1)
            got = card["normalization"]["per_split"][cat][split]
            np.testing.assert_allclose(got["mean"], mean, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(got["scale"], std, rtol=1e-9)
            for r in rows:
                z = npz[r["uid"]]
                np.testing.assert_allclose(z["norm_mean"], mean, rtol=1e-6, atol=1e-7)
                np.testing.assert_allclose(z["norm_scale"], std, rtol=1e-6)
                # un-normalised points are points of the object's own cloud
                raw = z["points"].astype(np.float64) * float(z["norm_scale"]) + z["norm_mean"]
                own = clouds[ids.index(r["object"].split("_", 1)[1])]
                assert np.abs(raw[:200, None] - own[None]).sum(-1).min(1).max() < 1e-4


def test_synth_r2n2_mesh_ground_truth_and_train_statistics(synth_r2n2, tmp_path):
    """gt_source="mesh" samples ShapeNetCore.v1 meshes; norm_stats="train" gives the test split the training
    split's statistics."""
    rep = preprocess("r2n2", synth_r2n2, tmp_path / "data", cfg=DataConfig(gt_source="mesh", norm_stats="train",
                                                                         num_points=1024))
    assert rep.total == 8
    card = json.loads((tmp_path / "data" / "datacard.json").read_text())
    index = json.loads((tmp_path / "data" / "index.json").read_text())
    for r in index["objects"]:
        z = read_npz(tmp_path / "data" / r["file"])
        assert points_in_mask(z["points"], z["R"], z["T"], z["K"], z["mask"]) >= 0.95, r["uid"]
        train = card["normalization"]["per_split"][r["category"]]["train"]
        np.testing.assert_allclose(z["norm_scale"], train["scale"], rtol=1e-6)
        np.testing.assert_allclose(z["norm_mean"], train["mean"], rtol=1e-5, atol=1e-7)
    # the training statistics are those of the sampled training clouds, by hand
    for cat in ("chair", "airplane"):
        raws = [read_npz(tmp_path / "data" / r["file"]) for r in index["objects"]
                if r["category"] == cat and r["split"] == "train"]
        allp = np.concatenate([z["points"].astype(np.float64) * float(z["norm_scale"]) + z["norm_mean"] for z in raws])
        np.testing.assert_allclose(allp.reshape(-1).std(ddof=1), card["normalization"]["per_split"][cat]["train"]["scale"],
                                   rtol=1e-5)


def test_synth_pix3d_invariant_and_per_shape_normalisation(synth_pix3d, tmp_path):
    preprocess("pix3d", synth_pix3d, tmp_path / "data", cfg=DataConfig())
    entries = {e["img"]: e for e in json.loads((synth_pix3d / "pix3d.json").read_text())}
    index = json.loads((tmp_path / "data" / "index.json").read_text())
    assert {r["category"] for r in index["objects"]} == {"chair", "sofa"}
    for r in index["objects"]:
        z = read_npz(tmp_path / "data" / r["file"])
        e = entries[r["source_id"]]
        valid = photo_area_in_crop(e)
        assert points_in_mask(z["points"], z["R"], z["T"], z["K"], z["mask"], valid) >= 0.95, r["uid"]
        # per shape, by hand: undo the v2->v1 rotation C and the normalisation; the raw cloud's mean and
        # flattened std (ddof 0, around the grand mean of all coordinates) are the stored statistics
        C = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
        mean = C.T @ z["norm_mean"].astype(np.float64)
        raw = (z["points"].astype(np.float64) @ C) * float(z["norm_scale"]) + mean
        np.testing.assert_allclose(raw.mean(0), mean, atol=1e-5)
        np.testing.assert_allclose(raw.reshape(-1).std(), float(z["norm_scale"]), rtol=1e-5)


# --------------------------------------------------------------------------------------------- fixtures
@pytest.fixture
def r2n2_root(tmp_path):
    root = tmp_path / "r2n2"
    write_r2n2(root, {CHAIR: 4, PLANE: 2}, views=2, cloud_points=1500)
    return root


@pytest.fixture
def pix3d_root(tmp_path):
    root = tmp_path / "pix3d"
    write_pix3d(root, {"chair": 5, "table": 2})
    return root


def test_fixture_invariant_all_views(r2n2_root, tmp_path):
    preprocess("r2n2", r2n2_root, tmp_path / "d", cfg=DataConfig(views="all", num_points=1024))
    z_all = _npzs(tmp_path / "d")
    assert len(z_all) == 12
    for uid, z in z_all.items():
        assert points_in_mask(z["points"], z["R"], z["T"], z["K"], z["mask"]) >= 0.95, uid


@pytest.mark.slow  # worker processes (quick lane: pytest -m "not slow")
def test_deterministic_across_workers(r2n2_root, tmp_path):
    cfg = DataConfig(views="all", num_points=512)
    preprocess("r2n2", r2n2_root, tmp_path / "w1", cfg=cfg)
    preprocess("r2n2", r2n2_root, tmp_path / "w2", cfg=DataConfig(views="all", num_points=512, workers=2))
    assert _bytes(tmp_path / "w1") == _bytes(tmp_path / "w2")
    assert (tmp_path / "w1" / "index.json").read_bytes() == (tmp_path / "w2" / "index.json").read_bytes()
    assert not (tmp_path / "w2" / ".work").exists()


class _Interrupt(Exception):
    pass


def test_resume_after_interrupt(r2n2_root, tmp_path):
    cfg = DataConfig(views="all", num_points=512)
    preprocess("r2n2", r2n2_root, tmp_path / "full", cfg=cfg)

    def stop_after(k):
        def progress(phase, done, total):
            if phase == "samples" and done == k:
                raise _Interrupt
        return progress

    with pytest.raises(_Interrupt):
        preprocess("r2n2", r2n2_root, tmp_path / "part", cfg=cfg, progress=stop_after(5))
    part = tmp_path / "part"
    assert not (part / "index.json").exists()  # the index is written last
    first = {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (part / "objects").glob("*.npz")}
    assert len(first) == 5
    rep = preprocess("r2n2", r2n2_root, part, cfg=cfg)
    assert rep.reused == 5 and rep.written == 7
    for name, (mtime, data) in first.items():  # finished files untouched
        p = part / "objects" / name
        assert p.stat().st_mtime_ns == mtime and p.read_bytes() == data
    assert _bytes(part) == _bytes(tmp_path / "full")
    assert (part / "index.json").read_bytes() == (tmp_path / "full" / "index.json").read_bytes()


@pytest.mark.slow
def test_interrupt_during_geometry_and_with_workers(r2n2_root, tmp_path):
    def progress(phase, done, total):
        if phase == "geometry" and done == 2:
            raise _Interrupt

    with pytest.raises(_Interrupt):
        preprocess("r2n2", r2n2_root, tmp_path / "p", cfg=DataConfig(num_points=256, workers=2), progress=progress)
    assert not (tmp_path / "p" / "index.json").exists()
    # resumed with another worker count: the settings fingerprint does not include it
    preprocess("r2n2", r2n2_root, tmp_path / "p", cfg=DataConfig(num_points=256))
    preprocess("r2n2", r2n2_root, tmp_path / "q", cfg=DataConfig(num_points=256))
    assert _bytes(tmp_path / "p") == _bytes(tmp_path / "q")


def test_changed_settings_rebuild(r2n2_root, tmp_path):
    preprocess("r2n2", r2n2_root, tmp_path / "d", cfg=DataConfig(num_points=256))
    rep = preprocess("r2n2", r2n2_root, tmp_path / "d", cfg=DataConfig(num_points=300))
    assert rep.reused == 0
    assert all(z["points"].shape == (300, 3) for z in _npzs(tmp_path / "d").values())


# --------------------------------------------------------------------------------------------- bad input
def _damage_r2n2(root: Path, what: str) -> str:
    """Damage the first chair; returns the expected reason fragment."""
    rdir = sorted((root / "ShapeNetRendering" / CHAIR).iterdir())[0] / "rendering"
    oid = rdir.parent.name
    npy = next((root / "ShapeNetCore.v2.PC15k" / CHAIR).glob(f"*/{oid}.npy"))
    if what == "missing_image":
        (rdir / "00.png").unlink()
        return "file not found"
    if what == "text_image":
        (rdir / "00.png").write_text("I am text")
        return "not an image"
    if what == "truncated_png":
        data = (rdir / "00.png").read_bytes()
        (rdir / "00.png").write_bytes(data[: len(data) // 2])
        return "truncated or corrupt"
    if what == "nan_cloud":
        c = np.load(npy)
        c[3, 1] = np.nan
        np.save(npy, c)
        return "NaN or inf"
    if what == "empty_cloud":
        np.save(npy, np.zeros((0, 3), np.float32))
        return "shape (0, 3)"
    if what == "missing_cloud":
        npy.unlink()
        return "no ground-truth cloud"
    raise AssertionError(what)


R2N2_DAMAGE = ["missing_image", "text_image", "truncated_png", "nan_cloud", "empty_cloud", "missing_cloud"]


@pytest.mark.parametrize("what", R2N2_DAMAGE)
def test_r2n2_bad_input_skipped_with_reason(r2n2_root, tmp_path, what):
    fragment = _damage_r2n2(r2n2_root, what)
    rep = preprocess("r2n2", r2n2_root, tmp_path / "d", cfg=DataConfig(num_points=256))
    card = json.loads((tmp_path / "d" / "datacard.json").read_text())
    assert len(card["skipped"]) == 1 and fragment in card["skipped"][0]["reason"]
    assert card["skipped"][0]["category"] == "chair"
    assert rep.total == 5 and card["total_samples"] == 5
    assert len(list((tmp_path / "d" / "objects").glob("*.npz"))) == 5
    assert fragment in (tmp_path / "d" / "datacard.md").read_text()


@pytest.mark.parametrize("what", R2N2_DAMAGE)
def test_r2n2_bad_input_fails_with_one_line(r2n2_root, tmp_path, what):
    fragment = _damage_r2n2(r2n2_root, what)
    with pytest.raises(DataError) as err:
        preprocess("r2n2", r2n2_root, tmp_path / "d", cfg=DataConfig(num_points=256, on_error="fail"))
    msg = str(err.value)
    assert "\n" not in msg and fragment in msg and "on_error" in msg


def _damage_pix3d(root: Path, what: str) -> str:
    entries = json.loads((root / "pix3d.json").read_text())
    e = entries[0]
    frag = {"leaves_root": "path leaves the dataset root", "bbox_outside": "lies entirely outside",
            "corrupt_mesh": "mesh", "faceless_mesh": "has no faces", "missing_mask": "file not found"}[what]
    if what == "leaves_root":
        e["img"] = "../../" + e["img"]
    elif what == "bbox_outside":
        e["bbox"] = [-50, -40, -5, -2]
    elif what == "corrupt_mesh":
        (root / "model" / "table" / "m0" / "model.obj").write_bytes(b"\x00\xff garbage")
    elif what == "faceless_mesh":
        (root / "model" / "table" / "m0" / "model.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 1\n")
    elif what == "missing_mask":
        (root / e["mask"]).unlink()
    (root / "pix3d.json").write_text(json.dumps(entries))
    return frag


PIX3D_DAMAGE = ["leaves_root", "bbox_outside", "corrupt_mesh", "faceless_mesh", "missing_mask"]


@pytest.mark.parametrize("what", PIX3D_DAMAGE)
def test_pix3d_bad_input_skip_and_fail(pix3d_root, tmp_path, what):
    fragment = _damage_pix3d(pix3d_root, what)
    rep = preprocess("pix3d", pix3d_root, tmp_path / "d", cfg=DataConfig(num_points=256))
    card = json.loads((tmp_path / "d" / "datacard.json").read_text())
    assert len(card["skipped"]) == 1 and fragment in card["skipped"][0]["reason"]
    expected = 5 if what in ("corrupt_mesh", "faceless_mesh") else 6  # a bad model drops both table photos
    assert rep.total == expected
    with pytest.raises(DataError) as err:
        preprocess("pix3d", pix3d_root, tmp_path / "f", cfg=DataConfig(num_points=256, on_error="fail"))
    assert "\n" not in str(err.value) and fragment in str(err.value)


def test_missing_root_and_unknown_layout(tmp_path):
    with pytest.raises(DataError, match="dataset root .*nope: not found"):
        preprocess("r2n2", tmp_path / "nope", tmp_path / "d", cfg=DataConfig())
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"ShapeNetRendering/ not found under .*; dataset r2n2 expects "
                                        r"ROOT/ShapeNetRendering/<synset>/<id>/rendering/"):
        preprocess("r2n2", tmp_path / "empty", tmp_path / "d", cfg=DataConfig())
    with pytest.raises(DataError, match="pix3d.json not found"):
        preprocess("pix3d", tmp_path / "empty", tmp_path / "d", cfg=DataConfig())
    with pytest.raises(DataError, match="no meshes under"):
        preprocess("meshes", tmp_path / "empty", tmp_path / "d", cfg=DataConfig())


def test_datacard_counts_match_index(pix3d_root, tmp_path):
    rep = preprocess("pix3d", pix3d_root, tmp_path / "d", cfg=DataConfig(num_points=256))
    index = json.loads((tmp_path / "d" / "index.json").read_text())
    card = json.loads((tmp_path / "d" / "datacard.json").read_text())
    for cat in ("chair", "table"):
        for split in ("train", "test"):
            n = sum(1 for r in index["objects"] if r["category"] == cat and r["split"] == split)
            assert card["samples"][cat][split] == n == rep.counts[cat][split]
    assert rep.counts == {"chair": {"train": 4, "test": 1}, "table": {"train": 1, "test": 1}}
    assert card["normalization"]["scope"] == "shape" and card["normalization"]["std_ddof"] == 0


# --------------------------------------------------------------------------------------------- meshes folder
def test_meshes_folder(tmp_path):
    import trimesh

    root = tmp_path / "meshes"
    (root / "chair" / "nested").mkdir(parents=True)
    (root / "table").mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        trimesh.creation.box(extents=rng.uniform(0.3, 1.0, 3)).export(root / "chair" / f"c{k}.obj")
    trimesh.creation.icosphere(1).export(root / "chair" / "nested" / "s.ply")
    trimesh.creation.cylinder(0.3, 1.2).export(root / "table" / "t0.off")
    trimesh.creation.box(extents=(1.0, 0.2, 0.6)).export(root / "table" / "t1.stl")
    trimesh.PointCloud(rng.normal(size=(30, 3))).export(root / "table" / "cloud.ply")  # no faces: skipped
    rep = preprocess("meshes", root, tmp_path / "d", cfg=DataConfig(views="all", mesh_views=2, num_points=512))
    assert rep.objects == {"chair": {"train": 3, "test": 1}, "table": {"train": 1, "test": 1}}
    assert rep.counts == {"chair": {"train": 6, "test": 2}, "table": {"train": 2, "test": 2}}
    assert len(rep.skipped) == 1 and rep.skipped[0].reason.startswith("mesh table/cloud.ply: has no faces")
    assert rep.total == 6 * 2  # 6 meshes x 2 views
    for uid, z in _npzs(tmp_path / "d").items():
        assert points_in_mask(z["points"], z["R"], z["T"], z["K"], z["mask"]) >= 0.95, uid
        raw = z["points"].astype(np.float64) * float(z["norm_scale"]) + z["norm_mean"]
        np.testing.assert_allclose(raw.mean(0), z["norm_mean"], atol=1e-5)
        np.testing.assert_allclose(raw.reshape(-1).std(), float(z["norm_scale"]), rtol=1e-5)
    # train-all: every view of a training mesh, view 00 of a test mesh, that view rendered as with "all"
    rep3 = preprocess("meshes", root, tmp_path / "f", cfg=DataConfig(views="train-all", mesh_views=2, num_points=512))
    assert rep3.counts == {"chair": {"train": 6, "test": 1}, "table": {"train": 2, "test": 1}}
    every, mixed = _npzs(tmp_path / "d"), _npzs(tmp_path / "f")
    rows = json.loads((tmp_path / "f" / "index.json").read_text())["objects"]
    assert set(mixed) < set(every) and all(r["uid"].endswith("_00") for r in rows if r["split"] == "test")
    for uid, z in mixed.items():
        np.testing.assert_array_equal(z["image"], every[uid]["image"])
    # one given category that is no folder name labels every mesh
    rep2 = preprocess("meshes", root / "chair", tmp_path / "e", cfg=DataConfig(categories=["seat"], num_points=64))
    assert list(rep2.counts) == ["seat"] and rep2.total == 4
