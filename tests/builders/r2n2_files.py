"""A tiny ShapeNet-R2N2 in the real on-disk layout (renderings + PC15k clouds). Its silhouettes are splatted
from the ground-truth cloud with each metadata row's camera, independently of the loader, so a wrong axis map,
camera or resize moves the projected points off the mask."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from pdmcli.geometry.cameras import camera_from_r2n2

CHAIR, PLANE = "03001627", "02691156"


def _box_cloud(rng: np.random.Generator, n: int, extents, offset) -> np.ndarray:
    """n points on the surface of an axis-aligned box (v1 axes)."""
    face = rng.integers(0, 6, n)
    p = rng.uniform(-0.5, 0.5, (n, 3))
    axis, sign = face // 2, np.where(face % 2 == 0, -0.5, 0.5)
    p[np.arange(n), axis] = sign
    return p * np.asarray(extents) + np.asarray(offset)


def splat_silhouette(points_v1: np.ndarray, row, size: int = 137, radius: float = 1.5) -> np.ndarray:
    """(size, size) uint8 alpha: 255 within ``radius`` px of a projected point."""
    import torch

    cam = camera_from_r2n2(row[0], row[1], row[3], image_size=size, dtype=torch.float64)
    uv = cam.project(torch.as_tensor(points_v1)[None]).uv[0].numpy()
    alpha = np.zeros((size, size), np.uint8)
    r = int(np.ceil(radius))
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            if dx * dx + dy * dy <= radius * radius:
                j = np.floor(uv[:, 0] + dx).astype(int)
                i = np.floor(uv[:, 1] + dy).astype(int)
                ok = (i >= 0) & (i < size) & (j >= 0) & (j < size)
                alpha[i[ok], j[ok]] = 255
    return alpha


def v1_to_v2(p: np.ndarray) -> np.ndarray:
    """Inverse of the loader's v2 -> v1 map (it is an involution)."""
    return np.stack([-p[:, 2], p[:, 1], -p[:, 0]], axis=1)


def write_r2n2(root: Path, counts: dict[str, int], *, views: int = 2, seed: int = 0, cloud_points: int = 3000
               ) -> dict[str, dict[str, np.ndarray]]:
    """Write a tiny R2N2 dataset (renderings + PC15k) under root. Returns {synset: {id: cloud_v1 (M, 3)}}."""
    rng = np.random.default_rng(seed)
    clouds: dict[str, dict[str, np.ndarray]] = {}
    for syn, n in counts.items():
        clouds[syn] = {}
        for k in range(n):
            oid = f"obj{k:03d}{syn[-2:]}"
            ext = rng.uniform([0.3, 0.2, 0.5], [0.5, 0.4, 0.8])
            off = rng.uniform(-0.1, 0.1, 3)
            cloud = _box_cloud(rng, cloud_points, ext, off)
            clouds[syn][oid] = cloud
            rdir = root / "ShapeNetRendering" / syn / oid / "rendering"
            rdir.mkdir(parents=True)
            rows = [(float(rng.uniform(0, 360)), float(rng.uniform(25, 30)), 0.0, float(rng.uniform(0.65, 0.95)),
                     25.0) for _ in range(views)]
            (rdir / "rendering_metadata.txt").write_text("".join(" ".join(f"{v:.6f}" for v in r) + "\n"
                                                                 for r in rows))
            (rdir / "renderings.txt").write_text("".join(f"{v:02d}.png\n" for v in range(views)))
            for v, row in enumerate(rows):
                alpha = splat_silhouette(cloud, row)
                rgb = rng.integers(0, 256, (137, 137, 3), dtype=np.uint8)
                Image.fromarray(np.dstack([rgb, alpha]), "RGBA").save(rdir / f"{v:02d}.png")
            pdir = root / "ShapeNetCore.v2.PC15k" / syn / ("train" if k % 2 == 0 else "val")
            pdir.mkdir(parents=True, exist_ok=True)
            np.save(pdir / f"{oid}.npy", v1_to_v2(cloud).astype(np.float32))
    return clouds


def write_listed(r2n2_root: Path, pc15k_root: Path, clouds: dict[str, dict[str, str | None]], *, views: int = 1,
                 seed: int = 0, cloud_points: int = 600) -> dict[str, dict[str, np.ndarray]]:
    """Renders of the given ids under ``r2n2_root`` and their PC15k clouds under ``pc15k_root``
    (``{synset: {id: subfolder or None}}``: None writes no cloud). Returns {synset: {id: cloud_v1}}."""
    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, np.ndarray]] = {}
    for syn, ids in clouds.items():
        out[syn] = {}
        for oid, sub in ids.items():
            cloud = _box_cloud(rng, cloud_points, rng.uniform([0.3, 0.2, 0.5], [0.5, 0.4, 0.8]),
                               rng.uniform(-0.1, 0.1, 3))
            out[syn][oid] = cloud
            rdir = r2n2_root / "ShapeNetRendering" / syn / oid / "rendering"
            rdir.mkdir(parents=True)
            rows = [(float(rng.uniform(0, 360)), 27.0, 0.0, 0.8, 25.0) for _ in range(views)]
            (rdir / "rendering_metadata.txt").write_text("".join(" ".join(f"{v:.6f}" for v in r) + "\n"
                                                                 for r in rows))
            for v, row in enumerate(rows):
                rgb = rng.integers(0, 256, (137, 137, 3), dtype=np.uint8)
                Image.fromarray(np.dstack([rgb, splat_silhouette(cloud, row)]), "RGBA").save(rdir / f"{v:02d}.png")
            if sub is not None:
                (pc15k_root / syn / sub).mkdir(parents=True, exist_ok=True)
                np.save(pc15k_root / syn / sub / f"{oid}.npy", v1_to_v2(cloud).astype(np.float32))
    return out
