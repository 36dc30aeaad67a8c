"""Write synthetic photos, masks and models in the Pix3D layout, with a ``pix3d.json`` index.

Layout under the dataset root, as in the Pix3D download::

    pix3d.json                                  a list of entries (fields below), categories in order
    img/<category>/NNNN.jpg (or .png)           RGB photos, sides 300-640 px, textured background
    mask/<category>/NNNN.png                    L-mode masks, 0 / 255
    model/<category>/<name>/model.obj           the mesh (the frame of :mod:`.shapes`: y up, front +x)
    model/<category>/<name>/3d_keypoints.txt    the 8 corners of the model's bounding box, one ``x y z`` a line
    model/<category>/<name>/voxel.mat           ``voxel``: (128, 128, 128) uint8 surface occupancy (MATLAB v5)

Entry fields (Pix3D's names and conventions): ``img``, ``category``, ``img_size`` [w, h], ``2d_keypoints``
([]), ``mask``, ``img_source``, ``model``, ``model_raw`` (the same file as ``model``: there is no raw export),
``model_source``, ``3d_keypoints``, ``voxel``, ``rot_mat`` (3x3), ``trans_mat`` (3), ``focal_length`` (mm on a
32 mm wide sensor: f_px = focal_length * w / 32), ``cam_position`` (camera centre in model coordinates),
``inplane_rotation`` (radians), ``truncated``, ``occluded``, ``slightly_occluded``, ``bbox`` [x0, y0, x1, y1]
(the mask's extent in pixels, inclusive).

The camera is chosen in the OpenCV frame of :mod:`pdmcli.geometry.cameras` and stored with
:func:`~pdmcli.geometry.cameras.pix3d_extrinsics_from_cv`; the photo is rendered with the camera that
:func:`~pdmcli.geometry.cameras.camera_from_pix3d` reads back from the entry, so the two agree exactly.
Several photos share one model, as in Pix3D. ``truncated`` entries have the object partly outside the frame.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from ... import atomic
from .r2n2_writer import obj_text, png_bytes

SIDE_RANGE = (300, 640)
FOCAL_MM_RANGE = (28.0, 60.0)
VOXEL_RESOLUTION = 128
#: Share of the image side (the smaller one) the object's projection spans in a non-truncated photo.
FILL_RANGE = (0.35, 0.75)


def model_name(category: str, index: int) -> str:
    """The model folder name, e.g. ``SYNTH_CHAIR_0003``."""
    return f"SYNTH_{category.upper()}_{index:04d}"


# ------------------------------------------------------------------------------------------ backgrounds
def photo_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A room-like backdrop (H, W, 3) uint8: a wall with a vertical gradient and wallpaper stripes, a floor
    with boards or tiles below a horizon, a few wall panels, and sensor noise."""
    h, w = height, width
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    wall_top, wall_bottom = rng.uniform(0.35, 0.95, 3), rng.uniform(0.3, 0.9, 3)
    t = (yy / max(h - 1, 1))[..., None]
    img = wall_top * (1 - t) + wall_bottom * t
    angle = rng.uniform(0, math.pi)
    stripes = np.sin((xx * math.cos(angle) + yy * math.sin(angle)) * rng.uniform(0.05, 0.4))
    img = img * (1 + rng.uniform(0.0, 0.08) * stripes)[..., None]
    for _ in range(int(rng.integers(0, 4))):  # picture frames / doors on the wall
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        pw, ph = rng.integers(w // 10, w // 3), rng.integers(h // 10, h // 3)
        img[y0:y0 + ph, x0:x0 + pw] = img[y0:y0 + ph, x0:x0 + pw] * rng.uniform(0.5, 1.2) + rng.uniform(-0.1, 0.1, 3)
    horizon = int(h * rng.uniform(0.45, 0.8))
    floor = rng.uniform(0.2, 0.8, 3)
    fy = (yy[horizon:] - horizon) / max(h - horizon, 1)
    if rng.random() < 0.5:  # boards, converging to a vanishing point
        vx = rng.uniform(0.2, 0.8) * w
        u = (xx[horizon:] - vx) / (fy + 0.15)
        pattern = 0.9 + 0.1 * np.sign(np.sin(u * rng.uniform(0.04, 0.12)))
    else:  # tiles
        period = rng.uniform(20, 60)
        pattern = 0.9 + 0.1 * np.sign(np.sin(xx[horizon:] / period * math.pi) * np.sin(fy * 8 * math.pi))
    img[horizon:] = floor * (pattern * (0.75 + 0.35 * fy))[..., None]
    img = img + rng.normal(0.0, rng.uniform(0.005, 0.03), img.shape)
    return np.round(np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------ cameras
def _look_at_cv(azimuth_deg: float, elevation_deg: float, inplane: float) -> np.ndarray:
    """Rotation of a camera on the view sphere looking at the origin (OpenCV frame), rolled by ``inplane``."""
    from ...geometry.cameras import r2n2_extrinsics_gl

    R_gl, _ = r2n2_extrinsics_gl(azimuth_deg, elevation_deg, 1.0)
    R_cv = np.diag([1.0, -1.0, -1.0]) @ R_gl
    c, s = math.cos(inplane), math.sin(inplane)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R_cv


def _project(V: np.ndarray, R: np.ndarray, t: np.ndarray, f: float, w: int, h: int) -> np.ndarray:
    cam = V @ R.T + t
    return np.stack([f * cam[:, 0] / cam[:, 2] + w / 2.0, f * cam[:, 1] / cam[:, 2] + h / 2.0], axis=1)


def sample_camera(rng: np.random.Generator, vertices: np.ndarray, truncated: bool) -> dict[str, Any]:
    """A photo's size and camera for a model with ``vertices`` (V, 3).

    Returns img_size [w, h], focal_length (mm), inplane_rotation, R (3, 3) and t (3,) in the OpenCV frame.
    With ``truncated`` the object crosses one image border by 10-35 % of its extent; otherwise it lies inside
    with a margin. The object is placed off-centre in both cases.
    """
    w, h = (int(v) for v in rng.integers(SIDE_RANGE[0], SIDE_RANGE[1] + 1, size=2))
    focal_mm = float(rng.uniform(*FOCAL_MM_RANGE))
    f = focal_mm * w / 32.0
    az = float(rng.uniform(-80, 80) + (180.0 if rng.random() < 0.15 else 0.0))
    el = float(rng.uniform(5, 35))
    inplane = float(rng.uniform(-0.08, 0.08))
    R = _look_at_cv(az, el, inplane)
    cam0 = vertices @ R.T
    span = max(np.ptp(cam0[:, 0]), np.ptp(cam0[:, 1]))
    fill = float(rng.uniform(*FILL_RANGE))
    d = max(f * span / (fill * min(w, h)), float(-cam0[:, 2].min()) + 0.3)
    t = np.array([0.0, 0.0, d])
    uv = _project(vertices, R, t, f, w, h)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    size = hi - lo
    margin = 0.03 * min(w, h)
    if truncated:
        axis = int(rng.integers(2))
        side = int(rng.integers(2))
        over = float(rng.uniform(0.10, 0.35)) * size[axis]
        limit = (w, h)[axis]
        shift = np.zeros(2)
        shift[axis] = (-over - lo[axis]) if side == 0 else (limit + over - hi[axis])
        other = 1 - axis
        lo_other, hi_other = margin - lo[other], (w, h)[other] - margin - hi[other]
        shift[other] = rng.uniform(lo_other, hi_other) if lo_other < hi_other else 0.0
    else:
        lo_shift = margin - lo
        hi_shift = np.array([w, h]) - margin - hi
        shift = np.where(lo_shift < hi_shift, rng.uniform(lo_shift, np.maximum(hi_shift, lo_shift)), 0.0)
    # Move the object in the camera's x/y plane; perspective makes the image shift depth dependent, so shrink
    # the move until a non-truncated object is inside the frame (and a truncated one still crosses it).
    for _ in range(20):
        t = np.array([shift[0] * d / f, shift[1] * d / f, d])
        uv = _project(vertices, R, t, f, w, h)
        inside = (uv.min(axis=0) >= 0).all() and (uv.max(axis=0) <= [w, h]).all()
        if inside != truncated:
            break
        shift = shift * (0.8 if not truncated else 1.15)
    return {"img_size": [w, h], "focal_length": focal_mm, "inplane_rotation": inplane, "R": R, "t": t}


def projected_outside(vertices: np.ndarray, entry: dict) -> bool:
    """True when the model's projection (with the entry's camera) leaves the image."""
    import torch

    from ...geometry.cameras import camera_from_pix3d

    cam = camera_from_pix3d(entry, dtype=torch.float64)
    uv = cam.project(torch.as_tensor(vertices, dtype=torch.float64)[None]).uv[0].numpy()
    w, h = entry["img_size"]
    return bool((uv.min(axis=0) < 0).any() or uv[:, 0].max() > w or uv[:, 1].max() > h)


# ------------------------------------------------------------------------------------------ writing
def voxel_mat_bytes(mesh, rng: np.random.Generator, resolution: int = VOXEL_RESOLUTION) -> bytes:
    """MATLAB v5 file with ``voxel``: (R, R, R) uint8 surface occupancy of the mesh's bounding cube."""
    import scipy.io

    from ...geometry.pointcloud import sample_mesh

    pts = sample_mesh(mesh, 200_000, rng, dtype=np.float64)
    lo, hi = mesh.bounds
    side = float((hi - lo).max())
    idx = np.clip(((pts - (lo + hi) / 2) / side + 0.5) * resolution, 0, resolution - 1).astype(np.int64)
    vox = np.zeros((resolution,) * 3, dtype=np.uint8)
    vox[idx[:, 0], idx[:, 1], idx[:, 2]] = 1
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"voxel": vox}, do_compression=True)
    # The 116-byte text header carries a creation time; a fixed text keeps the bytes deterministic.
    header = b"MATLAB 5.0 MAT-file, written by pdm synth".ljust(116, b" ")
    return header + buf.getvalue()[116:]


def write_model(root: Path, category: str, name: str, mesh, rng: np.random.Generator) -> dict[str, str]:
    """Write a model folder (obj, 3D keypoints, voxels). Returns the entry's path fields."""
    folder = f"model/{category}/{name}"
    atomic.write_text(root / folder / "model.obj", obj_text(mesh))
    lo, hi = mesh.bounds
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    atomic.write_text(root / folder / "3d_keypoints.txt", "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in corners))
    atomic.write_bytes(root / folder / "voxel.mat", voxel_mat_bytes(mesh, rng))
    return {"model": f"{folder}/model.obj", "model_raw": f"{folder}/model.obj",
            "3d_keypoints": f"{folder}/3d_keypoints.txt", "voxel": f"{folder}/voxel.mat"}


def write_photo(root: Path, *, category: str, number: int, mesh, model_fields: dict[str, str],
                rng: np.random.Generator, truncated: bool, supersample: int = 2) -> dict[str, Any]:
    """Render and write one photo and its mask. Returns its ``pix3d.json`` entry."""
    import torch

    from ...geometry.cameras import camera_from_pix3d, pix3d_extrinsics_from_cv
    from .render import render_mesh
    from .shapes import surface_texture

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    view = sample_camera(rng, vertices, truncated)
    rot, trans = pix3d_extrinsics_from_cv(view["R"], view["t"])
    ext = "png" if rng.random() < 0.2 else "jpg"
    w, h = view["img_size"]
    entry: dict[str, Any] = {
        "img": f"img/{category}/{number:04d}.{ext}",
        "category": category,
        "img_size": [w, h],
        "2d_keypoints": [],
        "mask": f"mask/{category}/{number:04d}.png",
        "img_source": "pdm-synth",
        **{k: model_fields[k] for k in ("model", "model_raw")},
        "model_source": "pdm-synth",
        **{k: model_fields[k] for k in ("3d_keypoints", "voxel")},
        "rot_mat": rot.tolist(),
        "trans_mat": trans.tolist(),
        "focal_length": view["focal_length"],
        "cam_position": (-view["R"].T @ view["t"]).tolist(),
        "inplane_rotation": view["inplane_rotation"],
        "truncated": False,
        "occluded": False,
        "slightly_occluded": False,
        "bbox": [0, 0, 0, 0],
    }
    camera = camera_from_pix3d(entry, dtype=torch.float64)  # exactly what a loader reads back
    background = photo_background(rng, w, h)
    render = render_mesh(mesh, camera, background=background, supersample=supersample,
                         texture=surface_texture(mesh))
    rows, cols = np.nonzero(render.mask)
    entry["bbox"] = [int(cols.min()), int(rows.min()), int(cols.max()), int(rows.max())]
    entry["truncated"] = projected_outside(vertices, entry)
    rgb = render.rgba[..., :3]
    if ext == "png":
        data = png_bytes(rgb)
    else:
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="JPEG", quality=92)
        data = buf.getvalue()
    atomic.write_bytes(root / entry["img"], data)
    atomic.write_bytes(root / entry["mask"], png_bytes(np.where(render.mask, 255, 0).astype(np.uint8)))
    return entry
