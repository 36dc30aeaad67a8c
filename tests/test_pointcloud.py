"""Normalisation, PLY / cloud file I/O, mesh sampling and random rotations."""

import numpy as np
import pytest
import torch
import trimesh

from pdmcli.errors import DataError
from pdmcli.geometry.pointcloud import (denormalize, fit_normalization, normalize, random_rotation, read_cloud,
                                        read_ply, sample_mesh, write_ply)


def test_normalize_definition_and_roundtrip():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(100, 3)) * [1.0, 2.0, 0.5] + [3.0, -1.0, 2.0]
    n = normalize(pts)
    np.testing.assert_allclose(n.mean, pts.mean(0))
    np.testing.assert_allclose(n.scale, np.std(pts - pts.mean(0)))  # std over all centred coordinates
    np.testing.assert_allclose(n.points.mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(np.std(n.points), 1.0)
    np.testing.assert_allclose(denormalize(n.points, n.mean, n.scale), pts)
    # Batched torch input, per-cloud statistics; given mean/scale are used as they are.
    t = torch.as_tensor(np.stack([pts, pts * 2]))
    nt = normalize(t)
    torch.testing.assert_close(nt.points[0], nt.points[1])
    torch.testing.assert_close(nt.scale, torch.tensor([n.scale, 2 * n.scale], dtype=torch.float64))
    fixed = normalize(pts, mean=np.zeros(3), scale=2.0)
    np.testing.assert_allclose(fixed.points, pts / 2.0)
    with pytest.raises(ValueError, match="zero spread"):
        normalize(np.ones((5, 3)))


def test_fit_normalization_pools_clouds():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(30, 3)), rng.normal(size=(50, 3)) + 1.0
    mean, scale = fit_normalization([a, b])
    n = normalize(np.concatenate([a, b]))
    np.testing.assert_allclose(mean, n.mean)
    np.testing.assert_allclose(scale, n.scale)


def test_ply_roundtrip_with_and_without_colors(tmp_path):
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(37, 3)).astype(np.float32)
    cols = rng.integers(0, 256, size=(37, 3)).astype(np.uint8)
    write_ply(tmp_path / "a.ply", pts, cols)
    cloud = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(cloud.points, pts)
    np.testing.assert_array_equal(cloud.colors, cols)
    write_ply(tmp_path / "b.ply", torch.as_tensor(pts), np.full((37, 3), 0.5))
    assert read_ply(tmp_path / "b.ply").colors[0].tolist() == [128, 128, 128]
    write_ply(tmp_path / "c.ply", pts)
    assert read_ply(tmp_path / "c.ply").colors is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ply", "b.ply", "c.ply"]  # no temp files left


def test_read_ply_ascii_and_mesh_written_by_trimesh(tmp_path):
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\ncomment hi\nelement vertex 2\nproperty float x\n"
                                    "property float y\nproperty float z\nproperty float nx\nend_header\n"
                                    "1 2 3 0\n4 5 6 1\n")
    np.testing.assert_array_equal(read_cloud(tmp_path / "a.ply"), [[1, 2, 3], [4, 5, 6]])
    box = trimesh.creation.box()
    box.export(tmp_path / "box.ply")  # binary, vertices then faces (lists)
    np.testing.assert_allclose(read_ply(tmp_path / "box.ply").points, box.vertices, atol=1e-6)


def test_read_cloud_formats(tmp_path):
    pts = np.arange(12, dtype=np.float32).reshape(4, 3)
    np.save(tmp_path / "a.npy", pts)
    np.savez(tmp_path / "b.npz", points=pts, other=np.zeros(2))
    np.savez(tmp_path / "c.npz", pts)
    (tmp_path / "d.xyz").write_text("# comment\n" + "\n".join(" ".join(map(str, r)) + " 0.5" for r in pts))
    for name in ("a.npy", "b.npz", "c.npz", "d.xyz"):
        np.testing.assert_array_equal(read_cloud(tmp_path / name), pts)


@pytest.mark.parametrize("name,content", [
    ("bad.ply", b"not a ply"),
    ("trunc.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
                  b"property float y\nproperty float z\nend_header\n\x00\x00"),
    ("nan.xyz", b"1 2 nan\n"),
    ("short.xyz", b"1 2\n"),
    ("bad.npy", b"garbage"),
    ("x.obj", b"v 1 2 3\n"),
])
def test_bad_files_raise_one_line_data_error(tmp_path, name, content):
    (tmp_path / name).write_bytes(content)
    with pytest.raises(DataError) as err:
        read_cloud(tmp_path / name)
    assert "\n" not in str(err.value) and name in str(err.value)


def test_bad_shapes_and_missing_file(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((4, 2)))
    with pytest.raises(DataError, match=r"\(N, 3\)"):
        read_cloud(tmp_path / "a.npy")
    with pytest.raises(DataError, match="not found"):
        read_cloud(tmp_path / "missing.ply")


def test_sample_mesh_deterministic_area_weighted_on_surface():
    # Two squares in the z=0 and z=1 planes; the second has 4x the area.
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [2, 0, 1], [2, 2, 1], [0, 2, 1]],
                     dtype=float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    mesh = trimesh.Trimesh(verts, faces, process=False)
    a, b = sample_mesh(mesh, 4000, seed=3), sample_mesh(mesh, 4000, seed=3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, sample_mesh(mesh, 4000, seed=4))
    assert a.shape == (4000, 3) and a.dtype == np.float32
    top = a[:, 2] > 0.5
    assert abs(top.mean() - 0.8) < 0.03  # area 4 vs 1
    assert np.all((a[top, :2] >= 0) & (a[top, :2] <= 2)) and np.all((a[~top, :2] >= 0) & (a[~top, :2] <= 1))
    np.testing.assert_allclose(a[~top].mean(0)[:2], [0.5, 0.5], atol=0.03)  # uniform within the square
    with pytest.raises(DataError):
        sample_mesh(trimesh.Trimesh(verts[:3], np.array([[0, 1, 1]]), process=False), 10, seed=0)


def test_sample_mesh_seed_or_generator_and_dtype():
    # The one surface sampler serves the loaders (int seed, float32) and the synthetic writers (a Generator
    # they keep drawing from, float64): the same stream, rounded only at the end.
    mesh = trimesh.creation.box(extents=[1.0, 2.0, 3.0])
    f32 = sample_mesh(mesh, 500, seed=9)
    f64 = sample_mesh(mesh, 500, np.random.default_rng(9), dtype=np.float64)
    assert f64.dtype == np.float64 and f32.dtype == np.float32
    np.testing.assert_array_equal(f64.astype(np.float32), f32)
    assert not np.array_equal(f64, f32.astype(np.float64))  # float64 really is unrounded
    # A Generator is advanced, not copied: two calls continue one stream, unlike two calls with the seed.
    rng = np.random.default_rng(9)
    first, second = sample_mesh(mesh, 500, rng), sample_mesh(mesh, 500, rng)
    np.testing.assert_array_equal(first, f32)
    assert not np.array_equal(second, first)
    assert (np.abs(f64) <= np.array([0.5, 1.0, 1.5]) + 1e-12).all()
    assert np.isclose(np.abs(f64), [0.5, 1.0, 1.5]).any(axis=1).all()  # every point on a face of the box


def test_random_rotation_is_rotation_and_deterministic():
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    R = random_rotation(g1, batch_size=2000, dtype=torch.float64)
    torch.testing.assert_close(R, random_rotation(g2, batch_size=2000, dtype=torch.float64))
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2000, 3, 3))
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(2000, dtype=torch.float64))
    assert R.mean(0).abs().max() < 0.05  # uniform on SO(3): E[R] = 0
    assert random_rotation(torch.Generator().manual_seed(0)).shape == (3, 3)
