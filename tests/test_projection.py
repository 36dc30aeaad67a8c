"""Visible-point feature projection: naive twin, occlusion, off-image / behind-camera points, gradients."""

import pytest
import torch

from pdmcli.geometry.cameras import Camera, camera_from_r2n2
from pdmcli.geometry.projection import project_features, project_features_naive, splat_radius_px


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _simple_camera(size=(16, 20), f=20.0, dtype=torch.float32):
    """Identity extrinsics, camera at the origin looking down +z; principal point at the image centre."""
    H, W = size
    K = torch.tensor([[[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]], dtype=dtype)
    return Camera(torch.eye(3, dtype=dtype)[None], torch.zeros(1, 3, dtype=dtype), K, size)


@pytest.mark.parametrize("mode,radius", [("bilinear", 0.0075), ("nearest", 0.0075), ("bilinear", 0.25),
                                         ("zbuffer", 0.0075), ("zbuffer", 0.25)])
def test_matches_naive_twin(mode, radius):
    cams = Camera.stack([camera_from_r2n2(40.0 * i, 25.0, 0.8, image_size=16) for i in range(2)])
    pts = torch.randn(2, 150, 3, generator=_gen(1)) * 0.3
    feats = torch.rand(2, 4, 12, 12, generator=_gen(2))  # another resolution than the camera's 16
    a = project_features(pts, cams, feats, radius_ndc=radius, mode=mode)
    b = project_features_naive(pts, cams, feats, radius_ndc=radius, mode=mode)
    assert torch.equal(a.visible, b.visible)
    assert 0.1 < a.visible.float().mean() < 0.95  # a real mix of visible and hidden points
    torch.testing.assert_close(a.features, b.features, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a.uv, b.uv)


def test_occlusion_and_moving_aside():
    cam = _simple_camera()
    feats = torch.arange(16 * 20, dtype=torch.float32).reshape(1, 1, 16, 20)
    front = torch.tensor([0.05, 0.02, 1.0])
    behind = front * 2.0  # same ray, twice as far: same pixel
    res = project_features(torch.stack([front, behind])[None], cam, feats)
    assert res.visible.tolist() == [[True, False]]
    assert res.features[0, 1, 0] == 0 and res.features[0, 0, 0] != 0
    aside = behind + torch.tensor([0.3, 0.0, 0.0])  # 3 pixels to the right
    res2 = project_features(torch.stack([front, aside])[None], cam, feats)
    assert res2.visible.tolist() == [[True, True]]
    # Nearest mode takes exactly the feature of the pixel the point falls in.
    res3 = project_features(front[None, None], cam, feats, mode="nearest")
    u, v = res3.uv[0, 0].floor().long().tolist()
    assert res3.features[0, 0, 0] == feats[0, 0, v, u]


def test_off_image_and_behind_camera_are_invisible_with_zero_features():
    cam = _simple_camera()
    feats = torch.ones(1, 3, 16, 20)
    pts = torch.tensor([[[0.0, 0.0, 1.0],      # centre: visible
                         [5.0, 0.0, 1.0],      # far right: off image
                         [0.0, 0.0, -1.0],     # behind the camera (projects to the centre if unmasked)
                         [0.0, 0.0, 0.0]]])    # at the camera centre
    res = project_features(pts, cam, feats)
    assert res.visible.tolist() == [[True, False, False, False]]
    assert torch.equal(res.features[0, 1:], torch.zeros(3, 3))
    assert torch.equal(res.features[0, 0], torch.ones(3))
    # A point behind the camera never hides one in front.
    res2 = project_features(torch.tensor([[[0.0, 0.0, 2.0], [0.0, 0.0, -0.5]]]), cam, feats)
    assert res2.visible.tolist() == [[True, False]]


def test_splat_radius_covers_neighbour_pixels():
    assert splat_radius_px(0.0075, (224, 224)) == pytest.approx(0.84)
    cam = _simple_camera(size=(16, 16), f=16.0)
    feats = torch.ones(1, 1, 16, 16)
    # a (depth 1) at u = 8.9 in pixel column 8; b (depth 2) at u = 9.05 in column 9, same row. With 0.84 px,
    # a also covers column 9 (centre 9.5 is 0.6 px away) and b also covers column 8 (centre 8.5, 0.55 px
    # away): a is nearer at both of b's pixels, so b is hidden.
    za, zb = 1.0, 2.0
    a = torch.tensor([(8.9 - 8.0) / 16.0 * za, (8.5 - 8.0) / 16.0 * za, za])
    b = torch.tensor([(9.05 - 8.0) / 16.0 * zb, (8.5 - 8.0) / 16.0 * zb, zb])
    res = project_features(torch.stack([a, b])[None], cam, feats, radius_ndc=0.84 / 8.0)
    assert res.visible.tolist() == [[True, False]]
    # A tiny radius: each covers only its own pixel, both visible.
    res_small = project_features(torch.stack([a, b])[None], cam, feats, radius_ndc=0.0)
    assert res_small.visible.tolist() == [[True, True]]


def test_gradients_to_features_and_points():
    cam = _simple_camera(size=(6, 6), f=6.0, dtype=torch.float64)
    pts = torch.tensor([[[0.02, -0.03, 1.0], [-0.15, 0.1, 1.3], [0.2, 0.17, 0.9]]], dtype=torch.float64,
                       requires_grad=True)
    feats = torch.rand(1, 2, 6, 6, generator=_gen(3), dtype=torch.float64, requires_grad=True)
    vis = project_features(pts, cam, feats).visible
    assert bool(vis.all())
    assert torch.autograd.gradcheck(lambda p, f: project_features(p, cam, f).features, (pts, feats))
    # Hidden points get no gradient into the feature map.
    hidden = torch.tensor([[[0.02, -0.03, 1.0], [0.04, -0.06, 2.0]]], dtype=torch.float64)
    f2 = feats.detach().clone().requires_grad_(True)
    out = project_features(hidden, cam, f2)
    assert out.visible.tolist() == [[True, False]]
    out.features[0, 1].sum().backward()
    assert f2.grad is None or torch.all(f2.grad == 0)


def test_batched_equals_per_camera():
    cams = Camera.stack([camera_from_r2n2(90.0 * i, 20.0, 0.9, image_size=24) for i in range(3)])
    pts = torch.randn(3, 200, 3, generator=_gen(4)) * 0.3
    feats = torch.rand(3, 2, 24, 24, generator=_gen(5))
    full = project_features(pts, cams, feats)
    for i in range(3):
        one = project_features(pts[i:i + 1], cams[i], feats[i:i + 1])
        assert torch.equal(one.visible, full.visible[i:i + 1])
        assert torch.equal(one.features, full.features[i:i + 1])


def test_input_errors():
    cam = _simple_camera()
    with pytest.raises(ValueError, match="camera batch"):
        project_features(torch.rand(2, 4, 3), cam, torch.rand(2, 1, 16, 20))
    with pytest.raises(ValueError, match="mode"):
        project_features(torch.rand(1, 4, 3), cam, torch.rand(1, 1, 16, 20), mode="bicubic")


def _dense_cloud_and_camera():
    """A dense cloud seen by an R2N2-like camera at 64 px: neighbouring points share pixels, so the z-test
    decides between depths that differ by far less than bf16's resolution."""
    cams = Camera.stack([camera_from_r2n2(30.0 + 50.0 * i, 25.0, 0.8, image_size=64) for i in range(2)])
    pts = torch.randn(2, 3000, 3, generator=_gen(5)) * 0.25
    feats = torch.rand(2, 4, 64, 64, generator=_gen(6))
    return pts, cams, feats


def test_projection_under_bf16_autocast_equals_fp32_exactly():
    pts, cams, feats = _dense_cloud_and_camera()
    ref = project_features(pts, cams, feats)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        amp = project_features(pts, cams, feats)
    assert amp.uv.dtype == torch.float32 and amp.features.dtype == torch.float32
    assert torch.equal(amp.visible, ref.visible)
    assert torch.equal(amp.uv, ref.uv)
    assert torch.equal(amp.features, ref.features)
    # bf16 points (not only autocast) are upcast as well: same visibility as the fp32 points rounded to bf16.
    rounded = pts.to(torch.bfloat16)
    assert torch.equal(project_features(rounded, cams, feats).visible,
                       project_features(rounded.float(), cams, feats).visible)


def test_without_the_guard_bf16_autocast_flips_visibility():
    """What the guard prevents: the unguarded projection under bf16 autocast (its matmul in bf16) gives
    another visibility for a real share of the points."""
    from pdmcli.geometry.projection import _coverage

    pts, cams, feats = _dense_cloud_and_camera()
    ref = project_features(pts, cams, feats).visible
    with torch.autocast("cpu", dtype=torch.bfloat16):
        proj = cams.project(pts)
    assert not torch.equal(proj.depth, cams.project(pts).depth)  # the matmul did run in bf16
    cover = _coverage(proj.uv.float(), proj.depth.float(), (64, 64), splat_radius_px(0.0075, (64, 64)), 1e-6)
    flipped = (cover.covered & (cover.z <= cover.nearest * (1 + 1e-4))).any(dim=0)
    assert (flipped != ref).float().mean() > 0.01


def test_point_inputs_keep_the_camera_in_fp32_for_bf16_points():
    from pdmcli.models.conditioning import point_inputs
    from pdmcli.models.config import ModelConfig

    pts, cams, feats = _dense_cloud_and_camera()
    cfg = ModelConfig(preset="custom", dim=32, depth=2)
    half = point_inputs(cfg, pts.to(torch.bfloat16), feats, cams)
    full = point_inputs(cfg, pts.to(torch.bfloat16).float(), feats, cams)
    assert half.dtype == torch.bfloat16
    # Same visible set as the fp32 computation on the same (rounded) points.
    assert torch.equal(half[..., 3:].abs().sum(-1) > 0, full[..., 3:].abs().sum(-1) > 0)


def test_elementwise_camera_transform_matches_matmul():
    """The CUDA form of the camera transform (element-wise, immune to TF32) equals the matmul to rounding."""
    pts, cams, _ = _dense_cloud_and_camera()
    a, b = cams.project(pts), cams.project(pts, elementwise=True)
    torch.testing.assert_close(b.uv, a.uv, rtol=1e-6, atol=1e-4)
    torch.testing.assert_close(b.depth, a.depth, rtol=1e-6, atol=1e-6)


def test_the_accelerator_path_gives_the_same_visibility_and_features():
    """The element-wise camera transform of the accelerator path (forced here) against the naive twin."""
    from pdmcli.ops.sync import forced

    g = torch.Generator().manual_seed(5)
    cams = Camera.stack([camera_from_r2n2(40.0 * i, 30.0, 0.9, image_size=48) for i in range(2)])
    pts = 0.3 * torch.randn(2, 900, 3, generator=g)
    feats = torch.rand(2, 4, 24, 24, generator=g)
    ref = project_features_naive(pts, cams, feats)
    with forced():
        out = project_features(pts, cams, feats)
    assert 0.05 < ref.visible.float().mean() < 0.95
    assert torch.equal(out.visible, ref.visible)
    torch.testing.assert_close(out.features, ref.features, rtol=1e-5, atol=1e-6)


def test_zbuffer_mode_takes_the_won_pixel_and_needs_a_strict_win():
    """The reference's rule: a point is visible only where it is the nearest at a pixel (no depth tolerance),
    and reads that pixel's feature, not a bilinear sample between pixels."""
    cam = _simple_camera()
    feats = torch.arange(16 * 20, dtype=torch.float32).reshape(1, 1, 16, 20)
    front = torch.tensor([0.05, 0.02, 1.0])
    just_behind = front * (1 + 5e-5)                          # same ray, within bilinear's 1e-4 tolerance
    pts = torch.stack([front, just_behind])[None]
    assert project_features(pts, cam, feats).visible.tolist() == [[True, True]]
    res = project_features(pts, cam, feats, mode="zbuffer")
    assert res.visible.tolist() == [[True, False]] and res.features[0, 1, 0] == 0
    u, v = res.uv[0, 0].floor().long().tolist()
    assert res.features[0, 0, 0] == feats[0, 0, v, u]         # its own pixel (the nearest won pixel)
    bilinear = project_features(pts, cam, feats).features[0, 0, 0]
    assert bilinear != res.features[0, 0, 0]                  # between pixel centres bilinear mixes neighbours
