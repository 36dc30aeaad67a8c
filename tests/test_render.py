"""The numpy z-buffer rasteriser and the mesh renderer of the synthetic datasets."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import ConvexHull

from pdmcli.data.synth.render import rasterize, rasterize_naive, render_mesh
from pdmcli.geometry.cameras import Camera, camera_from_r2n2


def _inside_brute_force(tri: np.ndarray, H: int, W: int) -> np.ndarray:
    """Pixel centres inside or on a triangle, by the signs of the three cross products (independent code)."""
    out = np.zeros((H, W), dtype=bool)
    for i in range(H):
        for j in range(W):
            p = np.array([j + 0.5, i + 0.5])
            s = []
            for k in range(3):
                e, d = tri[(k + 1) % 3] - tri[k], p - tri[k]
                s.append(e[0] * d[1] - e[1] * d[0])
            out[i, j] = all(v >= 0 for v in s) or all(v <= 0 for v in s)
    return out


def _camera_facing(image_size=(32, 32), f=30.0) -> Camera:
    """Identity pose, principal point at the image centre: the camera looks down +z from the origin."""
    H, W = image_size
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    return Camera.from_numpy(np.eye(3), np.zeros(3), K, image_size, dtype=torch.float64)


@pytest.mark.parametrize("seed", range(6))
def test_single_triangle_covers_exactly_the_pixel_centres_inside_it(seed):
    rng = np.random.default_rng(seed)
    H, W = 23, 29
    tri = rng.uniform([-4, -4], [W + 4, H + 4], size=(3, 2))
    verts = np.c_[tri, rng.uniform(1, 3, 3)]
    faces = np.array([[0, 1, 2]]) if seed % 2 else np.array([[0, 2, 1]])  # both windings
    expected = _inside_brute_force(tri, H, W)
    assert expected.any()
    for frags in (rasterize(verts, faces, (H, W), chunk_pairs=7), rasterize_naive(verts, faces, (H, W))):
        np.testing.assert_array_equal(frags.face_idx >= 0, expected)
        assert np.isinf(frags.depth[~expected]).all()
        b = frags.bary[expected]
        np.testing.assert_allclose(b.sum(axis=1), 1.0, atol=1e-12)
        # barycentrics reproduce the pixel centres
        rows, cols = np.nonzero(expected)
        np.testing.assert_allclose(b @ tri[faces[0]], np.c_[cols + 0.5, rows + 0.5], atol=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_fast_rasteriser_matches_naive_twin_on_a_triangle_soup(seed):
    rng = np.random.default_rng(100 + seed)
    H, W = 31, 37
    verts = np.c_[rng.uniform(-6, 44, (80, 2)), rng.uniform(0.5, 6.0, 80)]
    faces = rng.integers(0, 80, (60, 3))
    faces[:3] = [[0, 0, 1], [2, 3, 2], [4, 5, 6]]  # degenerate ones are skipped by both
    fast = rasterize(verts, faces, (H, W), chunk_pairs=64 + 50 * seed)  # many chunks and tiles
    naive = rasterize_naive(verts, faces, (H, W))
    np.testing.assert_array_equal(fast.face_idx, naive.face_idx)
    np.testing.assert_array_equal(fast.depth, naive.depth)
    np.testing.assert_allclose(fast.bary, naive.bary, atol=1e-12)
    assert (fast.face_idx >= 0).sum() > 100


def test_nearer_triangle_wins_whatever_the_order():
    H, W = 20, 20
    big = [[-5, -5], [40, -5], [-5, 40]]
    verts = np.array([[*big[0], 3.0], [*big[1], 3.0], [*big[2], 3.0],
                      [*big[0], 2.0], [*big[1], 2.0], [*big[2], 2.0]])
    for faces, near_idx in ((np.array([[0, 1, 2], [3, 4, 5]]), 1), (np.array([[3, 4, 5], [0, 1, 2]]), 0)):
        for frags in (rasterize(verts, faces, (H, W)), rasterize(verts, faces, (H, W), chunk_pairs=50)):
            covered = frags.face_idx >= 0
            assert covered.sum() > 150
            assert (frags.face_idx[covered] == near_idx).all()
            np.testing.assert_allclose(frags.depth[covered], 2.0)


def test_depth_is_perspective_correct_on_a_tilted_plane():
    # plane z = 2 + 0.5 x (camera coords); render it through a pinhole and intersect the pixel rays.
    cam = _camera_facing((24, 24), f=20.0)
    xs = np.array([-1.0, 1.0, 1.0, -1.0])
    ys = np.array([-1.0, -1.0, 1.0, 1.0])
    V = np.c_[xs, ys, 2 + 0.5 * xs]
    mesh = trimesh.Trimesh(V, [[0, 1, 2], [0, 2, 3]], process=False)
    r = render_mesh(mesh, cam, supersample=1)
    i, j = np.nonzero(r.mask)
    assert len(i) > 100
    dx = (j + 0.5 - 12) / 20.0  # ray direction (dx, dy, 1): z = 2 + 0.5 * dx * z
    expected = 2.0 / (1.0 - 0.5 * dx)
    np.testing.assert_allclose(r.depth[i, j], expected, rtol=1e-5)
    assert np.isinf(r.depth[~r.mask]).all()


def test_cube_silhouette_is_the_convex_hull_of_its_projected_vertices():
    cube = trimesh.creation.box(extents=[0.5, 0.5, 0.5])
    cam = camera_from_r2n2(37.0, 28.0, 0.7, image_size=64, dtype=torch.float64)
    r = render_mesh(cube, cam, supersample=1)
    uv = cam.project(torch.as_tensor(cube.vertices)[None]).uv[0].numpy()
    hull = ConvexHull(uv)
    jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(64) + 0.5)
    centres = np.c_[jj.ravel(), ii.ravel()]
    signed = centres @ hull.equations[:, :2].T + hull.equations[:, 2]  # <= 0 inside every facet
    inside = (signed <= 0).all(axis=1).reshape(64, 64)
    near_boundary = (np.abs(signed).min(axis=1) < 1e-6).reshape(64, 64)
    assert inside.sum() > 300
    np.testing.assert_array_equal(r.mask[~near_boundary], inside[~near_boundary])


def test_lambert_shading_matches_the_hand_computed_value_and_favours_faces_towards_the_light():
    cam = _camera_facing((16, 16), f=20.0)
    quad = trimesh.Trimesh([[-1, -1, 3], [1, -1, 3], [1, 1, 3], [-1, 1, 3]], [[0, 1, 2], [0, 2, 3]], process=False)
    quad.visual = trimesh.visual.ColorVisuals(quad, face_colors=np.tile([200, 100, 50, 255], (2, 1)))
    ambient = 0.25
    values = []
    for angle in (0.0, 0.6, 1.2, 2.0):  # angle between the light and the normal that faces the camera (-z)
        light = [np.sin(angle), 0.0, -np.cos(angle)]
        r = render_mesh(quad, cam, light_dir=light, ambient=ambient, supersample=1)
        px = r.rgba[8, 8]
        shade = ambient + (1 - ambient) * max(0.0, np.cos(angle))
        np.testing.assert_array_equal(px[:3], np.round(np.array([200, 100, 50]) * shade))
        assert px[3] == 255
        values.append(int(px[0]))
    assert values[0] > values[1] > values[2] > values[3]
    # two-sided: flipping the winding does not change the shading
    flipped = trimesh.Trimesh(quad.vertices, quad.faces[:, ::-1], process=False)
    flipped.visual = trimesh.visual.ColorVisuals(flipped, face_colors=np.tile([200, 100, 50, 255], (2, 1)))
    a = render_mesh(quad, cam, light_dir=[0, 0, -1.0], supersample=1).rgba
    b = render_mesh(flipped, cam, light_dir=[0, 0, -1.0], supersample=1).rgba
    np.testing.assert_array_equal(a, b)


def test_supersampled_alpha_is_the_pixel_coverage_and_background_composites():
    cam = _camera_facing((8, 8), f=8.0)
    # A rectangle whose right edge projects to u = 4.5 (pixel 4 half covered at 2x supersampling).
    z = 2.0
    x_edge = (4.5 - 4.0) / 8.0 * z
    V = [[-5, -5, z], [x_edge, -5, z], [x_edge, 5, z], [-5, 5, z]]
    rect = trimesh.Trimesh(V, [[0, 1, 2], [0, 2, 3]], process=False)
    r = render_mesh(rect, cam, supersample=2)
    alpha = r.rgba[..., 3]
    assert (alpha[:, :4] == 255).all() and (alpha[:, 4] == 128).all() and (alpha[:, 5:] == 0).all()
    np.testing.assert_array_equal(r.mask, alpha > 0)
    assert (r.rgba[:, 5:, :3] == 0).all()  # transparent background is black, like the R2N2 PNGs
    bg = np.full((8, 8, 3), 40, dtype=np.uint8)
    rb = render_mesh(rect, cam, supersample=2, background=bg)
    assert (rb.rgba[..., 3] == 255).all()
    np.testing.assert_array_equal(rb.rgba[:, 5:, :3], 40)
    # half-covered pixel: the average of the object's colour and the background
    mid = (r.rgba[0, 3, :3].astype(float) + 40) / 2
    np.testing.assert_allclose(rb.rgba[:, 4, :3], np.broadcast_to(mid, (8, 3)), atol=1.0)


def test_render_checks_its_inputs():
    cube = trimesh.creation.box()
    cam = camera_from_r2n2(0.0, 25.0, 0.8, image_size=16)
    with pytest.raises(ValueError):
        render_mesh(cube, Camera.stack([cam, cam]))
    with pytest.raises(ValueError):
        render_mesh(cube, cam, supersample=0)
    with pytest.raises(ValueError):
        rasterize(np.zeros((3, 2)), np.array([[0, 1, 2]]), (4, 4))
    with pytest.raises(ValueError):
        rasterize(np.zeros((3, 3)), np.array([[0, 1, 3]]), (4, 4))
