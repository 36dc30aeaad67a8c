"""A tiny Pix3D in the real ``pix3d.json`` format: box models, photos with masks splatted from each model with
the entry's own camera (independently of the loader), and the checks the Pix3D tests share."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from pdmcli.data.meshes import sample_surface
from pdmcli.geometry.cameras import Camera, camera_from_pix3d, pix3d_extrinsics_from_cv, pix3d_square_crop


def _rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def write_pix3d(root: Path, counts: dict[str, int], *, seed: int = 0, truncate_every: int = 0) -> list[dict]:
    """A tiny Pix3D under root: one box-shaped model per category (shared by its photos), PNG photos with
    splatted masks. ``truncate_every=k`` shifts every k-th photo so the object leaves the frame."""
    import trimesh

    rng = np.random.default_rng(seed)
    entries = []
    for cat, n in counts.items():
        mdir = root / "model" / cat / "m0"
        mdir.mkdir(parents=True)
        mesh = trimesh.creation.box(extents=rng.uniform([0.4, 0.6, 0.3], [0.6, 0.9, 0.5]))
        mesh.apply_translation(rng.uniform(-0.1, 0.1, 3))
        mesh.export(mdir / "model.obj")
        dense = sample_surface(mesh, 40000, 1)
        for k in range(n):
            number = len(entries) + 1
            w, h = int(rng.integers(120, 170)), int(rng.integers(110, 160))
            R = _rotation(rng)
            t = np.array([0.0, 0.0, rng.uniform(2.2, 2.8)])
            if truncate_every and k % truncate_every == truncate_every - 1:
                t[0] = 1.0  # pushes the object over the right edge
            focal = float(rng.uniform(30, 45))
            rot, trans = pix3d_extrinsics_from_cv(R, t)
            e = {"img": f"img/{cat}/{number:04d}.png", "mask": f"mask/{cat}/{number:04d}.png",
                 "model": f"model/{cat}/m0/model.obj", "category": cat, "img_size": [w, h],
                 "rot_mat": rot.tolist(), "trans_mat": trans.tolist(), "focal_length": focal,
                 "truncated": False, "occluded": bool(k % 3 == 1), "bbox": [0, 0, 0, 0]}
            cam = camera_from_pix3d(e, dtype=torch.float64)
            uv = cam.project(torch.as_tensor(dense)[None]).uv[0].numpy()
            mask = np.zeros((h, w), np.uint8)
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    j, i = np.floor(uv[:, 0] + dx).astype(int), np.floor(uv[:, 1] + dy).astype(int)
                    ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
                    mask[i[ok], j[ok]] = 255
            rows, cols = np.nonzero(mask)
            e["bbox"] = [int(cols.min()), int(rows.min()), int(cols.max()), int(rows.max())]
            e["truncated"] = bool((uv[:, 0] >= w).any() or (uv[:, 0] < 0).any())
            (root / "img" / cat).mkdir(parents=True, exist_ok=True)
            (root / "mask" / cat).mkdir(parents=True, exist_ok=True)
            Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(root / e["img"])
            Image.fromarray(mask).save(root / e["mask"])
            entries.append(e)
    (root / "pix3d.json").write_text(json.dumps(entries))
    return entries


def points_in_mask(points: np.ndarray, R, T, K, mask: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Share of points (N, 3) whose projection falls on mask (H, W) > 0; with ``valid`` (H, W) bool, only the
    points projecting onto valid pixels count (a truncated photo's crop is padding outside the photo)."""
    H, W = mask.shape
    uv = Camera.from_numpy(R, T, K, (H, W), dtype=torch.float64).project(
        torch.as_tensor(np.asarray(points, np.float64))[None]).uv[0].numpy()
    j, i = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (i >= 0) & (i < H) & (j >= 0) & (j < W)
    hit = np.zeros(len(uv), bool)
    hit[ok] = mask[i[ok], j[ok]] > 0
    if valid is None:
        return float(hit.mean())
    counted = np.zeros(len(uv), bool)
    counted[ok] = valid[i[ok], j[ok]]
    return float(hit[counted].mean())


def photo_area_in_crop(entry: dict, out: int = 224, margin_px: float = 0.0) -> np.ndarray:
    """(out, out) bool: the crop pixels whose centre lies inside the original photo grown by ``margin_px``
    output pixels."""
    c = pix3d_square_crop(entry["bbox"], out)
    w, h = entry["img_size"]
    m = margin_px * c.side / out
    centres = (np.arange(out) + 0.5) * c.side / out
    xs, ys = c.x0 + centres, c.y0 + centres
    return ((ys >= -m) & (ys < h + m))[:, None] & ((xs >= -m) & (xs < w + m))[None, :]
