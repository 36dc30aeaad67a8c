"""How well a point cloud's projection fits the object's mask, and the 3D step that makes it fit better.

A single photo pins down the object's outline exactly (its mask, seen through its camera) and leaves the depth
free. ``silhouette_step`` measures the outline a cloud projects to against the mask and returns, per point, the
displacement parallel to the image plane that moves its projection the way the mask asks:

* a point that projects outside the mask is pulled onto the nearest mask pixel (the "inside" term);
* a mask pixel that no projected point comes near (farther than ``cover_px``) pulls the projected point nearest
  to it (the "coverage" term); a point pulled by several such pixels moves to their mean.

Mask pixels are taken on a regular grid of stride ``stride`` (pixel centres ``(j + 0.5, i + 0.5)``, the camera's
convention). Each 2D displacement ``(du, dv)`` is lifted to 3D at the point's own depth, in the camera frame
``(du z / fx, dv z / fy, 0)`` and back to object coordinates through ``R^-1``: to first order it moves the
projection by ``(du, dv)`` and leaves the depth unchanged. The sampling loop's silhouette guidance
(``sample.silhouette``) adds a fraction of this step to each predicted x̂_0.

``silhouette_iou`` scores the fit as the IoU of the splatted projection (each point covering the pixels within
``radius_px`` of it, on the same grid) with the mask.

``silhouette_step_naive`` and ``silhouette_iou_naive`` are loop-per-point twins for the tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from .cameras import Camera

__all__ = ["SilhouetteFit", "silhouette_step", "silhouette_step_naive", "silhouette_iou", "silhouette_iou_naive",
           "mask_samples", "default_cover_px"]

#: Far away, in pixels: where padded mask samples sit so that no point is ever nearest to them.
_FAR = 1e6


class SilhouetteFit(NamedTuple):
    """Result of :func:`silhouette_step`.

    step: (B, N, 3) displacement in object coordinates (zero for points at or behind the camera).
    outside: (B,) share of the points in front of the camera whose projection falls outside the mask.
    uncovered: (B,) share of the mask samples farther than ``cover_px`` from every projected point.
    """

    step: torch.Tensor
    outside: torch.Tensor
    uncovered: torch.Tensor


def _check(points: torch.Tensor, camera: Camera, mask: torch.Tensor, stride: int) -> None:
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"silhouette: points must be (B, N, 3), got {tuple(points.shape)}")
    if mask.ndim != 4 or mask.shape[1] != 1 or mask.shape[0] != points.shape[0]:
        raise ValueError(f"silhouette: mask must be (B, 1, H, W) with B={points.shape[0]}, got {tuple(mask.shape)}")
    if tuple(mask.shape[-2:]) != tuple(camera.image_size):
        raise ValueError(f"silhouette: mask {tuple(mask.shape[-2:])} must match the camera's image_size "
                         f"{tuple(camera.image_size)}")
    if camera.batch_size != points.shape[0]:
        raise ValueError(f"silhouette: {camera.batch_size} cameras for a batch of {points.shape[0]}")
    if stride < 1:
        raise ValueError(f"silhouette: stride must be >= 1, got {stride}")


def _grid(mask: torch.Tensor, stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The sample grid: mask (B, 1, H, W) -> (inside (B, h, w) bool, centres (h, w, 2) pixel (u, v))."""
    H, W = mask.shape[-2:]
    rows = torch.arange(stride // 2, H, stride, device=mask.device)
    cols = torch.arange(stride // 2, W, stride, device=mask.device)
    inside = mask[:, 0][:, rows][:, :, cols] > 0.5
    v, u = torch.meshgrid(rows.float() + 0.5, cols.float() + 0.5, indexing="ij")
    return inside, torch.stack([u, v], dim=-1)


def mask_samples(mask: torch.Tensor, stride: int = 4) -> tuple[torch.Tensor, torch.Tensor]:
    """The mask's pixels on the stride grid: mask (B, 1, H, W) -> (coords (B, M, 2) pixel (u, v), valid (B, M)
    bool). M is the largest count in the batch; the padding (valid False) sits far outside the image."""
    inside, centres = _grid(mask, stride)
    B = inside.shape[0]
    flat = inside.reshape(B, -1)
    counts = flat.sum(1)
    M = max(int(counts.max()) if B else 0, 1)
    # Stable order: the mask pixels first, row-major, then the rest (padding).
    order = torch.argsort((~flat).to(torch.int8), dim=1, stable=True)[:, :M]
    coords = centres.reshape(-1, 2)[order]
    valid = torch.arange(M, device=mask.device)[None] < counts[:, None]
    coords = torch.where(valid[..., None], coords, torch.full_like(coords, _FAR))
    return coords, valid


def default_cover_px(mask: torch.Tensor, num_points: int) -> torch.Tensor:
    """The coverage radius: twice the spacing ``num_points`` points would have spread evenly over the mask,
    ``2 sqrt(area / N)`` pixels. mask (B, 1, H, W) -> (B,)."""
    area = (mask[:, 0] > 0.5).flatten(1).sum(1).float().clamp(min=1.0)
    return 2.0 * (area / max(int(num_points), 1)).sqrt()


def _lift(points: torch.Tensor, camera: Camera, duv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """2D displacements duv (B, N, 2) at the points' depths (B, N) -> (B, N, 3) object-frame displacements."""
    K = camera.K.to(points.dtype)
    d_cam = torch.stack([duv[..., 0] * depth / K[:, None, 0, 0], duv[..., 1] * depth / K[:, None, 1, 1],
                         torch.zeros_like(depth)], dim=-1)
    R_inv = torch.linalg.inv(camera.R.to(points.dtype))
    return d_cam @ R_inv.transpose(-1, -2)


@torch.no_grad()
def silhouette_step(points: torch.Tensor, camera: Camera, mask: torch.Tensor, *, stride: int = 4,
                    cover_px: float | torch.Tensor | None = None) -> SilhouetteFit:
    """points (B, N, 3) object coordinates, camera: B cameras of the (H, W) image, mask (B, 1, H, W) in {0, 1}
    -> :class:`SilhouetteFit` (the step that moves the projection onto the mask and over all of it).

    stride: the mask sample grid's spacing in pixels. cover_px: the coverage radius in pixels (scalar or (B,));
    None: :func:`default_cover_px`. A batch entry with an empty mask gets a zero step."""
    _check(points, camera, mask, stride)
    B, N, _ = points.shape
    cam = camera.to(points.device, torch.float32)
    p = points.float()
    uv, depth = cam.project(p)
    front = depth > 1e-6
    coords, valid = mask_samples(mask.to(p.device), stride)                         # (B, M, 2), (B, M)
    has_mask = valid.any(1)
    H, W = mask.shape[-2:]
    # Inside test at the pixel the point falls in (off-image counts as outside).
    col, row = uv[..., 0].floor().long(), uv[..., 1].floor().long()
    on_image = front & (col >= 0) & (col < W) & (row >= 0) & (row < H)
    flat = (mask[:, 0] > 0.5).to(p.device).reshape(B, -1)
    pix = (row.clamp(0, H - 1) * W + col.clamp(0, W - 1))
    inside = on_image & flat.gather(1, pix)
    uv_safe = torch.where(front[..., None], uv, torch.full_like(uv, -_FAR))
    d = torch.cdist(uv_safe, coords)                                                 # (B, N, M)
    # Inside term: an outside point in front of the camera moves onto its nearest mask sample.
    near = d.argmin(dim=2)                                                           # (B, N)
    target = coords.gather(1, near[..., None].expand(B, N, 2))
    pull_in = torch.where((front & ~inside & has_mask[:, None])[..., None], target - uv, torch.zeros_like(uv))
    # Coverage term: each uncovered mask sample pulls its nearest point; a point moves to the mean of its pulls.
    if cover_px is None:
        cover_px = default_cover_px(mask.to(p.device), N)
    radius = torch.as_tensor(cover_px, dtype=p.dtype, device=p.device).reshape(-1).expand(B)
    # Points behind the camera sit at -_FAR (uv_safe): never the nearest to a mask sample while one is in front.
    nearest_d, nearest_n = d.min(dim=1)                                              # (B, M)
    uncovered = valid & (nearest_d > radius[:, None]) & front.any(1)[:, None]
    pulled_uv = uv.gather(1, nearest_n[..., None].expand(-1, -1, 2))
    pull = torch.where(uncovered[..., None], coords - pulled_uv, torch.zeros_like(coords))
    total = torch.zeros(B, N, 2, dtype=p.dtype, device=p.device).scatter_add_(
        1, nearest_n[..., None].expand(-1, -1, 2), pull)
    count = torch.zeros(B, N, dtype=p.dtype, device=p.device).scatter_add_(1, nearest_n, uncovered.to(p.dtype))
    pull_cover = total / count.clamp(min=1.0)[..., None]
    duv = pull_in + pull_cover
    step = torch.where(front[..., None], _lift(p, cam, duv, depth), torch.zeros_like(p))
    n_front = front.sum(1).clamp(min=1)
    outside = ((front & ~inside).sum(1) / n_front).to(p.dtype)
    share = (uncovered.sum(1) / valid.sum(1).clamp(min=1)).to(p.dtype)
    return SilhouetteFit(step.to(points.dtype), outside, share)


def silhouette_step_naive(points: torch.Tensor, camera: Camera, mask: torch.Tensor, *, stride: int = 4,
                          cover_px: float | torch.Tensor | None = None) -> SilhouetteFit:
    """The same as :func:`silhouette_step`, one point and one mask sample at a time (for the tests)."""
    _check(points, camera, mask, stride)
    B, N, _ = points.shape
    H, W = mask.shape[-2:]
    step = torch.zeros(B, N, 3, dtype=torch.float64)
    outside = torch.zeros(B, dtype=torch.float64)
    uncovered_share = torch.zeros(B, dtype=torch.float64)
    radii = (default_cover_px(mask, N) if cover_px is None
             else torch.as_tensor(cover_px, dtype=torch.float64).reshape(-1).expand(B))
    for b in range(B):
        R = camera.R[b].double()
        K = camera.K[b].double()
        T = camera.T[b].double()
        samples = [((j + 0.5), (i + 0.5)) for i in range(stride // 2, H, stride) for j in range(stride // 2, W, stride)
                   if mask[b, 0, i, j] > 0.5]
        proj = []
        for n in range(N):
            x = R @ points[b, n].double() + T
            z = float(x[2])
            if z <= 1e-6:
                proj.append(None)
                continue
            u = float(K[0, 0] * x[0] / z + K[0, 1] * x[1] / z + K[0, 2])
            v = float(K[1, 1] * x[1] / z + K[1, 2])
            proj.append((u, v, z))
        duv = [[0.0, 0.0] for _ in range(N)]
        n_front = sum(q is not None for q in proj)
        n_out = 0
        for n, q in enumerate(proj):
            if q is None:
                continue
            u, v, _ = q
            c, r = math.floor(u), math.floor(v)
            ins = 0 <= c < W and 0 <= r < H and bool(mask[b, 0, r, c] > 0.5)
            if not ins:
                n_out += 1
                if samples:
                    su, sv = min(samples, key=lambda s: (s[0] - u) ** 2 + (s[1] - v) ** 2)
                    duv[n][0] += su - u
                    duv[n][1] += sv - v
        pulls: dict[int, list[tuple[float, float]]] = {}
        n_unc = 0
        for su, sv in samples:
            best, best_d = None, math.inf
            for n, q in enumerate(proj):
                if q is None:
                    continue
                dd = math.hypot(su - q[0], sv - q[1])
                if dd < best_d:
                    best, best_d = n, dd
            if best is not None and best_d > float(radii[b]):
                n_unc += 1
                pulls.setdefault(best, []).append((su - proj[best][0], sv - proj[best][1]))
        for n, ps in pulls.items():
            duv[n][0] += sum(a for a, _ in ps) / len(ps)
            duv[n][1] += sum(c for _, c in ps) / len(ps)
        R_inv = torch.linalg.inv(R)
        for n, q in enumerate(proj):
            if q is None:
                continue
            z = q[2]
            d_cam = torch.tensor([duv[n][0] * z / float(K[0, 0]), duv[n][1] * z / float(K[1, 1]), 0.0],
                                 dtype=torch.float64)
            step[b, n] = R_inv @ d_cam
        outside[b] = n_out / max(n_front, 1)
        uncovered_share[b] = n_unc / max(len(samples), 1)
    return SilhouetteFit(step.to(points.dtype), outside.to(points.dtype), uncovered_share.to(points.dtype))


@torch.no_grad()
def silhouette_iou(points: torch.Tensor, camera: Camera, mask: torch.Tensor, *, stride: int = 4,
                   radius_px: float | torch.Tensor | None = None) -> torch.Tensor:
    """IoU of the cloud's splatted projection with the mask, on the stride grid: points (B, N, 3), mask
    (B, 1, H, W) -> (B,). A grid cell is covered when a projected point in front of the camera lies within
    ``radius_px`` of its centre (None: :func:`default_cover_px`, half of it)."""
    _check(points, camera, mask, stride)
    B, N, _ = points.shape
    cam = camera.to(points.device, torch.float32)
    uv, depth = cam.project(points.float())
    inside, centres = _grid(mask.to(points.device), stride)                          # (B, h, w), (h, w, 2)
    if radius_px is None:
        radius_px = default_cover_px(mask.to(points.device), N) / 2
    radius = torch.as_tensor(radius_px, dtype=torch.float32, device=points.device).reshape(-1).expand(B)
    uv_safe = torch.where((depth > 1e-6)[..., None], uv, torch.full_like(uv, -_FAR))
    d = torch.cdist(centres.reshape(1, -1, 2).expand(B, -1, -1), uv_safe)            # (B, h*w, N)
    covered = d.min(dim=2).values <= radius[:, None]
    truth = inside.reshape(B, -1)
    inter = (covered & truth).sum(1).float()
    union = (covered | truth).sum(1).float()
    return torch.where(union > 0, inter / union.clamp(min=1.0), torch.ones_like(union))


def silhouette_iou_naive(points: torch.Tensor, camera: Camera, mask: torch.Tensor, *, stride: int = 4,
                         radius_px: float | torch.Tensor | None = None) -> torch.Tensor:
    """The same as :func:`silhouette_iou`, one grid cell at a time (for the tests)."""
    _check(points, camera, mask, stride)
    B, N, _ = points.shape
    H, W = mask.shape[-2:]
    radii = (default_cover_px(mask, N) / 2 if radius_px is None
             else torch.as_tensor(radius_px, dtype=torch.float64).reshape(-1).expand(B))
    out = torch.zeros(B, dtype=torch.float64)
    for b in range(B):
        uv, depth = camera[b].to(dtype=torch.float64).project(points[b:b + 1].double())
        pts = [(float(uv[0, n, 0]), float(uv[0, n, 1])) for n in range(N) if float(depth[0, n]) > 1e-6]
        inter = union = 0
        for i in range(stride // 2, H, stride):
            for j in range(stride // 2, W, stride):
                cu, cv = j + 0.5, i + 0.5
                cov = any(math.hypot(cu - u, cv - v) <= float(radii[b]) for u, v in pts)
                tru = bool(mask[b, 0, i, j] > 0.5)
                inter += cov and tru
                union += cov or tru
        out[b] = inter / union if union else 1.0
    return out.to(points.dtype)
