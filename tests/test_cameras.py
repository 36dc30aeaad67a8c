"""The camera module against the R2N2 test vectors, the optical axis, and the Pix3D crop (K' = A K)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pdmcli.geometry.cameras import (Camera, camera_from_pix3d, camera_from_r2n2, pix3d_square_crop,
                                     r2n2_extrinsics_gl)

# A copy of shared/reference/r2n2_cameras.json (the project's camera test vectors), kept with the tests so they
# never depend on where the checkout sits.
VECTORS = Path(__file__).resolve().parent / "data" / "r2n2_cameras.json"


def _views():
    return json.loads(VECTORS.read_text())["views"]


def test_r2n2_vectors_reproduced():
    for view in _views():
        az, el, _, ratio, _ = view["metadata_row"]
        R_gl, T_gl = r2n2_extrinsics_gl(az, el, ratio * 1.75)
        np.testing.assert_allclose(R_gl, view["R_world_to_camera"], atol=1e-8)
        np.testing.assert_allclose(T_gl, view["T_world_to_camera"], atol=1e-8)
        pts = np.asarray(view["points_obj"])
        np.testing.assert_allclose(pts @ R_gl.T + T_gl, view["points_camera"], atol=1e-8)
        cam = camera_from_r2n2(az, el, ratio, image_size=137, dtype=torch.float64)
        proj = cam.project(torch.as_tensor(pts)[None])
        np.testing.assert_allclose(proj.uv[0].numpy(), view["pixel_uv_137"], atol=1e-5)
        # NDC (GL: x right, y up) from pixels of the 137 render.
        ndc = np.stack([proj.uv[0, :, 0].numpy() / 137 * 2 - 1, 1 - proj.uv[0, :, 1].numpy() / 137 * 2], 1)
        np.testing.assert_allclose(ndc, view["ndc_xy"], atol=1e-7)
        assert torch.all(proj.depth > 0)  # in front of the camera in the CV frame


def test_optical_axis_projects_to_principal_point():
    cam = camera_from_r2n2(37.0, 21.0, 0.9, image_size=224, dtype=torch.float64)
    center = cam.centers()[0]
    # Points on the ray from the camera centre through the origin (the look-at point).
    pts = torch.stack([center * (1 - t) for t in (0.5, 1.0, 1.7)])[None]
    uv = cam.project(pts).uv[0]
    torch.testing.assert_close(uv, cam.K[0, :2, 2].expand(3, 2))
    # A general camera: X_cam = (0, 0, z) maps to (cx, cy).
    K = torch.tensor([[[300.0, 0, 101.5], [0, 310.0, 77.25], [0, 0, 1]]], dtype=torch.float64)
    R = torch.linalg.qr(torch.randn(1, 3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64))[0]
    cam2 = Camera(R, torch.tensor([[0.1, -0.2, 2.0]], dtype=torch.float64), K, (160, 200))
    on_axis = torch.linalg.solve(R[0], torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64) - cam2.T[0])
    torch.testing.assert_close(cam2.project(on_axis[None, None]).uv[0, 0], K[0, :2, 2])


def test_pix3d_crop_equals_project_then_crop():
    entry = {"rot_mat": np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0].tolist(),
             "trans_mat": [0.05, -0.1, 2.5], "focal_length": 35.0, "img_size": [640, 480]}
    bbox = [100.0, 60.0, 420.0, 300.0]
    crop = pix3d_square_crop(bbox, 224)
    full = camera_from_pix3d(entry, dtype=torch.float64)
    cropped = camera_from_pix3d(entry, crop, dtype=torch.float64)
    pts = torch.randn(1, 20, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 0.3
    uv_full = full.project(pts).uv
    s = 224 / crop.side
    expected = (uv_full - torch.tensor([crop.x0, crop.y0], dtype=torch.float64)) * s
    torch.testing.assert_close(cropped.project(pts).uv, expected)
    A = torch.tensor([[s, 0, -s * crop.x0], [0, s, -s * crop.y0], [0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(cropped.K[0], A @ full.K[0])
    assert cropped.image_size == (224, 224)
    assert crop.side == 320.0 and crop.x0 == 100.0 and crop.y0 == 20.0
