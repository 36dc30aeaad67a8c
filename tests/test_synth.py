"""Synthetic ShapeNet-R2N2 and Pix3D datasets: shapes, file formats, cameras, determinism, resuming."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from pdmcli.data.synth import synthesize
from pdmcli.data.synth import pipeline, r2n2_writer
from pdmcli.data.synth.shapes import CATEGORY_SYNSETS, extrude, make_object, triangulate_polygon
from pdmcli.errors import UserError
from pdmcli.geometry.cameras import camera_from_pix3d, camera_from_r2n2
from pdmcli.geometry.pointcloud import sample_mesh

R2N2_CATS = ("chair", "airplane", "car")
PIX3D_CATS = ("chair", "sofa", "table")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def r2n2_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("r2n2")
    report = synthesize(root, fmt="r2n2", categories=R2N2_CATS, per_category=3, seed=5, views=4)
    assert report.objects == 9 and report.written == 9 and report.skipped == 0
    return root


@pytest.fixture(scope="module")
def pix3d_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pix3d")
    report = synthesize(root, fmt="pix3d", categories=PIX3D_CATS, per_category=5, seed=3)
    assert report.objects == 15
    return root


# ------------------------------------------------------------------------------------------ shapes
@pytest.mark.parametrize("category", sorted(CATEGORY_SYNSETS))
def test_objects_are_normalised_closed_and_deterministic(category):
    a = make_object(category, np.random.default_rng(11))
    b = make_object(category, np.random.default_rng(11))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.visual.face_colors, b.visual.face_colors)
    lo, hi = a.bounds
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-12)
    assert a.is_watertight
    assert a.visual.face_colors.shape == (len(a.faces), 4)
    assert len(np.unique(a.visual.face_colors[:, :3] // 32, axis=0)) >= 2  # more than one material


@pytest.mark.parametrize("category", sorted(CATEGORY_SYNSETS))
def test_intra_category_variety(category):
    meshes = [make_object(category, np.random.default_rng(s)) for s in range(6)]
    extents = np.array([m.extents for m in meshes])
    parts = {m.metadata["parts"] for m in meshes}
    faces = {len(m.faces) for m in meshes}
    # every pair of objects differs in its bounding box
    d = np.abs(extents[:, None] - extents[None]).max(axis=-1)
    assert (d[~np.eye(6, dtype=bool)] > 1e-3).all()
    assert len(parts) >= 2 or len(faces) >= 3


def test_canonical_orientation_is_shapenet_v1_y_up_front_plus_x():
    for s in range(4):
        chair = make_object("chair", np.random.default_rng(s))
        top = chair.vertices[chair.vertices[:, 1] > chair.bounds[1, 1] - 0.05]
        assert top[:, 0].mean() < 0  # the back (the highest part) is behind the seat, at -x
        car = make_object("car", np.random.default_rng(s))
        assert car.extents[0] > 1.5 * car.extents[2] and car.extents[0] > car.extents[1]  # length along x
        sofa = make_object("sofa", np.random.default_rng(s))
        assert sofa.extents[2] > sofa.extents[0]  # a sofa is wide along z
        plane = make_object("airplane", np.random.default_rng(s))
        assert plane.extents[1] < 0.5 * min(plane.extents[0], plane.extents[2])  # flat: wings along z
        nose = plane.vertices[plane.vertices[:, 0] > plane.bounds[1, 0] - 0.02]
        assert np.abs(nose[:, 2]).max() < 0.1  # the nose (+x) is on the fuselage axis


def test_triangulation_and_extrusion_of_a_non_convex_profile():
    L = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 3], [0, 3]], dtype=float)  # an L, area 4
    tris = triangulate_polygon(L)
    assert tris.shape == (4, 3)
    t = L[tris]
    areas = 0.5 * ((t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1]) - (t[:, 1, 1] - t[:, 0, 1]) * (t[:, 2, 0] - t[:, 0, 0]))
    assert (areas > 0).all() and areas.sum() == pytest.approx(4.0)
    for plane in ("xy", "yz", "zx"):
        prism = extrude(L[::-1], 0.5, 2.0, plane=plane)  # clockwise input is accepted
        assert prism.is_watertight and prism.is_winding_consistent
        assert prism.volume == pytest.approx(4.0 * 1.5)  # positive: outward normals


def test_surface_samples_lie_on_the_surface():
    box = trimesh.creation.box(extents=[1.0, 2.0, 3.0])
    pts = sample_mesh(box, 2000, np.random.default_rng(0), dtype=np.float64)
    on_face = np.isclose(np.abs(pts), [0.5, 1.0, 1.5]).any(axis=1)
    assert on_face.all() and (np.abs(pts) <= np.array([0.5, 1.0, 1.5]) + 1e-12).all()
    # area-weighted: the two 2x3 faces (x = +-0.5) hold 12 / 22 of the area
    share = np.isclose(np.abs(pts[:, 0]), 0.5).mean()
    assert share == pytest.approx(12 / 22, abs=0.04)


# ------------------------------------------------------------------------------------------ R2N2 layout
def _objects(root: Path):
    split = json.loads((root / "splits" / "r2n2_split.json").read_text())
    for synset, parts in split.items():
        for part in ("train", "test"):
            for oid in parts[part]:
                yield synset, oid, part


def test_r2n2_tree_and_file_formats(r2n2_root):
    split = json.loads((r2n2_root / "splits" / "r2n2_split.json").read_text())
    assert sorted(split) == sorted(CATEGORY_SYNSETS[c] for c in R2N2_CATS)
    taxonomy = json.loads((r2n2_root / "ShapeNet.json").read_text())
    assert taxonomy["03001627"] == {"id": "03001627", "name": "chair"}
    for synset, parts in split.items():
        listed = sorted(p.name for p in (r2n2_root / "ShapeNetRendering" / synset).iterdir())
        assert parts["train"] == listed[:2] and parts["test"] == listed[2:]  # sorted ids, first int(0.8 n)
    for synset, oid, part in _objects(r2n2_root):
        assert len(oid) == 32 and int(oid, 16) >= 0
        rendering = r2n2_root / "ShapeNetRendering" / synset / oid / "rendering"
        assert (rendering / "renderings.txt").read_text().splitlines() == ["00.png", "01.png", "02.png", "03.png"]
        lines = (rendering / "rendering_metadata.txt").read_text().splitlines()
        assert len(lines) == 4
        for line in lines:
            az, el, rot, ratio, fov = (float(v) for v in line.split())
            assert 0 <= az < 360 and 25 <= el <= 30 and rot == 0 and 0.65 <= ratio <= 0.95 and fov == 25
        for k in range(4):
            im = Image.open(rendering / f"{k:02d}.png")
            assert im.mode == "RGBA" and im.size == (137, 137)
            a = np.asarray(im)[..., 3]
            border = np.concatenate([a[0], a[-1], a[:, 0], a[:, -1]])
            assert (border == 0).all() and (a > 0).sum() > 150
        cloud = np.load(r2n2_root / "ShapeNetCore.v2.PC15k" / synset / part / f"{oid}.npy")
        assert cloud.shape == (15000, 3) and cloud.dtype == np.float32
        mesh = trimesh.load(r2n2_root / "ShapeNetCore.v1" / synset / oid / "model.obj", force="mesh")
        lo, hi = mesh.bounds
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-6)
        v1 = np.stack([-cloud[:, 2], cloud[:, 1], -cloud[:, 0]], axis=1)  # the reference's v2 -> v1 map
        np.testing.assert_allclose(v1.min(axis=0), lo, atol=0.03)
        np.testing.assert_allclose(v1.max(axis=0), hi, atol=0.03)


def _inside_alpha(points_v1: np.ndarray, row: np.ndarray, alpha: np.ndarray) -> float:
    cam = camera_from_r2n2(row[0], row[1], row[3], image_size=137, dtype=torch.float64)
    uv = cam.project(torch.as_tensor(points_v1, dtype=torch.float64)[None]).uv[0].numpy()
    ij = np.floor(uv).astype(int)
    ok = (ij >= 0).all(axis=1) & (ij < 137).all(axis=1)
    hit = np.zeros(len(uv), dtype=bool)
    hit[ok] = alpha[ij[ok, 1], ij[ok, 0]] > 0
    return hit.mean()


def test_r2n2_clouds_project_into_the_rendered_alpha_in_every_view(r2n2_root):
    wrong = []
    for synset, oid, part in _objects(r2n2_root):
        cloud = np.load(r2n2_root / "ShapeNetCore.v2.PC15k" / synset / part / f"{oid}.npy").astype(np.float64)
        v1 = np.stack([-cloud[:, 2], cloud[:, 1], -cloud[:, 0]], axis=1)
        rendering = r2n2_root / "ShapeNetRendering" / synset / oid / "rendering"
        rows = r2n2_writer.parse_metadata((rendering / "rendering_metadata.txt").read_text())
        for k, row in enumerate(rows):
            alpha = np.asarray(Image.open(rendering / f"{k:02d}.png"))[..., 3]
            assert _inside_alpha(v1, row, alpha) >= 0.97, (synset, oid, k)
            wrong.append(_inside_alpha(cloud, row, alpha))  # forgetting the v2 -> v1 map
    assert min(wrong) < 0.9  # the check is sensitive to the axis convention


def test_r2n2_24_views_by_default_and_bad_arguments(tmp_path):
    report = synthesize(tmp_path / "one", fmt="r2n2", categories=["table"], per_category=1, seed=0)
    (synset, oid, _), = list(_objects(tmp_path / "one"))
    rendering = tmp_path / "one" / "ShapeNetRendering" / synset / oid / "rendering"
    assert sorted(p.name for p in rendering.glob("*.png")) == [f"{k:02d}.png" for k in range(24)]
    assert len((rendering / "rendering_metadata.txt").read_text().splitlines()) == 24
    assert report.index == tmp_path / "one" / "splits" / "r2n2_split.json"
    with pytest.raises(UserError, match="seed=0"):  # same directory, other parameters
        synthesize(tmp_path / "one", fmt="r2n2", categories=["table"], per_category=1, seed=1)
    for kwargs in ({"fmt": "obj"}, {"categories": ["lamp"]}, {"per_category": 0}, {"views": 25},
                   {"seed": -1}, {"workers": 0}):
        with pytest.raises(UserError):
            synthesize(tmp_path / "bad", **{"fmt": "r2n2", "categories": ["chair"], "per_category": 1, **kwargs})


def test_r2n2_test_per_category_fixes_the_test_split(tmp_path):
    import json

    synthesize(tmp_path / "s", fmt="r2n2", categories=["car"], per_category=7, seed=0, views=1,
               test_per_category=2)
    split = json.loads((tmp_path / "s" / "splits" / "r2n2_split.json").read_text())
    (ids,) = split.values()
    assert len(ids["train"]) == 5 and len(ids["test"]) == 2
    assert ids["test"] == sorted(ids["train"] + ids["test"])[-2:]          # the last sorted ids
    assert len(list((tmp_path / "s" / "ShapeNetCore.v2.PC15k").glob("*/test/*.npy"))) == 2
    with pytest.raises(UserError, match="test_per_category"):             # same directory, other split
        synthesize(tmp_path / "s", fmt="r2n2", categories=["car"], per_category=7, seed=0, views=1)
    for n in (0, 7):
        with pytest.raises(UserError, match="^test_per_category"):
            synthesize(tmp_path / "bad", fmt="r2n2", categories=["car"], per_category=7, test_per_category=n)


def test_r2n2_first_views_do_not_depend_on_the_view_count(r2n2_root, tmp_path):
    # A 1-view set holds the same objects and the same view-00 photo as the 4-view set: models trained on
    # either score on identical test photos.
    synthesize(tmp_path / "one", fmt="r2n2", categories=R2N2_CATS, per_category=3, seed=5, views=1)
    one, four = _files(tmp_path / "one"), _files(r2n2_root)
    renders = [k for k in one if "rendering" in k]
    assert len(renders) == 9 * 3 and all(one[k] == four[k] for k in renders if k.endswith("00.png"))
    for k in (k for k in renders if k.endswith("rendering_metadata.txt")):
        assert four[k].decode().splitlines()[0] == one[k].decode().strip()
        assert len(set(four[k].decode().splitlines())) == 4            # and the other views differ
    shapes = [k for k in one if k.startswith(("ShapeNetCore", "splits"))]     # meshes, clouds, the split
    assert len(shapes) >= 9 * 2 and all(one[k] == four[k] for k in shapes)


@pytest.mark.slow  # worker processes (quick lane: pytest -m "not slow")
def test_r2n2_is_deterministic_across_runs_and_workers(r2n2_root, tmp_path):
    again = tmp_path / "again"
    synthesize(again, fmt="r2n2", categories=R2N2_CATS, per_category=3, seed=5, views=4, workers=2)
    a, b = _files(r2n2_root), _files(again)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []
    other = synthesize(tmp_path / "other", fmt="r2n2", categories=["chair"], per_category=1, seed=6, views=1)
    assert other.objects == 1
    (_, oid_other, _), = list(_objects(tmp_path / "other"))
    assert oid_other not in {oid for _, oid, _ in _objects(r2n2_root)}


def test_r2n2_resumes_after_an_interruption(tmp_path):
    root = tmp_path / "resume"
    kwargs = dict(fmt="r2n2", categories=["sofa"], per_category=3, seed=2, views=2)
    synthesize(root, **kwargs)
    before = _files(root)
    synset, oid, _ = next(_objects(root))
    # an interrupted object: marker never written, one image missing
    (root / pipeline.MARKERS / "r2n2" / "sofa" / f"{oid}.json").unlink()
    (root / "ShapeNetRendering" / synset / oid / "rendering" / "01.png").unlink()
    calls = []
    report = synthesize(root, **kwargs, progress=lambda done, total: calls.append((done, total)))
    assert (report.written, report.skipped) == (1, 2)
    assert calls[0] == (2, 3) and calls[-1] == (3, 3)
    assert _files(root) == before


# ------------------------------------------------------------------------------------------ Pix3D layout
FIELDS = {"img": str, "category": str, "img_size": list, "2d_keypoints": list, "mask": str, "img_source": str,
          "model": str, "model_raw": str, "model_source": str, "3d_keypoints": str, "voxel": str,
          "rot_mat": list, "trans_mat": list, "focal_length": float, "cam_position": list,
          "inplane_rotation": float, "truncated": bool, "occluded": bool, "slightly_occluded": bool, "bbox": list}


def test_pix3d_json_fields_and_files(pix3d_root):
    entries = json.loads((pix3d_root / "pix3d.json").read_text())
    assert len(entries) == 15
    assert [e["category"] for e in entries] == [c for c in PIX3D_CATS for _ in range(5)]
    for e in entries:
        assert set(e) == set(FIELDS)
        for key, typ in FIELDS.items():
            assert isinstance(e[key], typ), key
        cat = e["category"]
        assert e["img"].startswith(f"img/{cat}/") and e["img"][-4:] in (".jpg", ".png")
        assert e["mask"] == f"mask/{cat}/{Path(e['img']).stem}.png"
        assert e["model"].startswith(f"model/{cat}/") and e["model"].endswith("/model.obj")
        w, h = e["img_size"]
        assert 300 <= w <= 640 and 300 <= h <= 640
        img = Image.open(pix3d_root / e["img"])
        assert img.size == (w, h) and img.mode == "RGB"
        mask = Image.open(pix3d_root / e["mask"])
        assert mask.mode == "L" and mask.size == (w, h)
        m = np.asarray(mask)
        assert set(np.unique(m)) == {0, 255}
        rows, cols = np.nonzero(m)
        assert e["bbox"] == [cols.min(), rows.min(), cols.max(), rows.max()]
        R = np.asarray(e["rot_mat"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(e["cam_position"], -R.T @ np.asarray(e["trans_mat"]), atol=1e-12)
        for key in ("model", "3d_keypoints", "voxel"):
            assert (pix3d_root / e[key]).is_file()
        # the background is a textured photo, not a flat colour
        px = np.asarray(img.convert("RGB"), dtype=float)[m == 0]
        assert px.std(axis=0).min() > 5
    models = [e["model"] for e in entries]
    assert len(set(models)) < len(models)  # photos share models, as in Pix3D
    cx = [(e["bbox"][0] + e["bbox"][2]) / 2 / e["img_size"][0] for e in entries]
    assert np.abs(np.asarray(cx) - 0.5).max() > 0.1  # off-centre placement


def test_pix3d_mesh_points_project_into_the_mask_and_truncation_is_real(pix3d_root):
    entries = json.loads((pix3d_root / "pix3d.json").read_text())
    flags = []
    for e in entries:
        mesh = trimesh.load(pix3d_root / e["model"], force="mesh")
        pts = sample_mesh(mesh, 3000, np.random.default_rng(0), dtype=np.float64)
        cam = camera_from_pix3d(e, dtype=torch.float64)
        w, h = e["img_size"]
        np.testing.assert_allclose(cam.K[0, 0, 0].item(), e["focal_length"] * w / 32.0)
        uv = cam.project(torch.as_tensor(pts)[None]).uv[0].numpy()
        ij = np.floor(uv).astype(int)
        in_frame = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        mask = np.asarray(Image.open(pix3d_root / e["mask"])) > 0
        assert mask[ij[in_frame, 1], ij[in_frame, 0]].mean() >= 0.97, e["img"]
        flags.append(e["truncated"])
        if e["truncated"]:
            assert not in_frame.all()  # the object really extends past the border
            bx0, by0, bx1, by1 = e["bbox"]
            assert bx0 == 0 or by0 == 0 or bx1 == w - 1 or by1 == h - 1
        else:
            assert in_frame.all()
    assert any(flags) and not all(flags)


@pytest.mark.slow
def test_pix3d_is_deterministic_across_workers(pix3d_root, tmp_path):
    again = tmp_path / "again"
    synthesize(again, fmt="pix3d", categories=PIX3D_CATS, per_category=5, seed=3, workers=2)
    a, b = _files(pix3d_root), _files(again)
    assert sorted(a) == sorted(b)
    assert [k for k in a if a[k] != b[k]] == []
