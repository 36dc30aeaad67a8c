"""Visible-point feature projection (PC^2 projection conditioning, docs/design.md §3.2) in pure PyTorch.

PC^2 rasterises the noisy points with PyTorch3D's point rasteriser (radius 0.0075 NDC, one point per pixel) and
gives each point that wins a pixel the image feature there; every other point gets zeros. This module does the
same without a rasteriser:

1. Project the points with :class:`pdmcli.geometry.cameras.Camera` (pixels of ``camera.image_size``).
2. Splat: a point in front of the camera (depth > ``z_near``) whose projection lies inside the image covers its
   own pixel and every other pixel whose centre is within ``radius`` of the projection. The radius is given in
   NDC units, where NDC spans [-1, 1] across the shorter image side (PyTorch3D's convention), so
   ``radius_px = radius_ndc * min(H, W) / 2``; the default 0.0075 is 0.84 px at 224 px, i.e. a point covers its
   own pixel and at most a few neighbours. The nearest depth per pixel goes into one flat (B * H * W) z-buffer
   with ``scatter_reduce(amin)`` — vectorised over the batch, no loop over cameras.
3. Visibility: a point is visible when at one of its covered pixels it is the nearest, up to a relative depth
   tolerance: ``depth <= zbuf * (1 + depth_tol)``. Points with (nearly) equal depth at a pixel are all visible.
4. Features: visible points take the feature map sampled at their projected location: ``mode="bilinear"``
   (default) uses ``grid_sample`` with ``align_corners=False`` and border padding, so pixel centres are at
   ``j + 0.5`` as in the camera convention; ``mode="nearest"`` takes the feature of the pixel the point falls
   in, ``floor(u * Wf / W)``. The feature map may have any resolution (Hf, Wf); it covers the same image.
   Several maps of different resolutions (a sequence) are each sampled so, with the one visibility test, and
   their features concatenated in order. Hidden, off-image and behind-camera points get zeros.
5. ``mode="zbuffer"`` (``model.feature_sampling: zbuffer``) is the reference's rule instead of 3-4: a point is
   visible when it *wins* a covered pixel (its depth is that pixel's z-buffer minimum; no tolerance), and takes
   the feature of the one pixel it wins, the nearest to its projection when it wins several (the reference
   writes one of them, which one being unspecified: an index assignment with repeated indices). Features
   and visibility are discrete there: no gradient to the points.

Precision: projection, z-test and sampling run with autocast disabled, on float32 points and camera (float64
stays float64), so a bf16/fp16 training step sees exactly the fp32 visibility and coordinates; on CUDA the
camera transform avoids the matmul, which TF32 would round.

Gradients flow to the features, and with ``mode="bilinear"`` through ``grid_sample`` to the points (and the
camera); ``mode="nearest"`` and the visibility mask are discrete.
"""

from __future__ import annotations

import contextlib
import math
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F

from ..ops.sync import avoid_syncs
from .cameras import Camera

__all__ = ["ProjectedFeatures", "project_features", "project_features_naive", "splat_radius_px",
           "REFERENCE_RADIUS_NDC", "autocast_disabled", "geometry_dtype"]

#: The splat radius of the reference's PyTorch3D point rasteriser (NDC units).
REFERENCE_RADIUS_NDC = 0.0075


class ProjectedFeatures(NamedTuple):
    """Result of :func:`project_features`.

    features: (B, N, C) per-point features, zeros where not visible (float32 for half-precision inputs).
    visible: (B, N) bool, or None when ``return_mask=False``.
    uv: (B, N, 2) projected pixel coordinates in ``camera.image_size`` (meaningless where depth <= 0).
    """

    features: torch.Tensor
    visible: torch.Tensor | None
    uv: torch.Tensor


def splat_radius_px(radius_ndc: float, image_size: tuple[int, int]) -> float:
    """Splat radius in pixels: NDC spans [-1, 1] across the shorter side, so ``radius_ndc * min(H, W) / 2``."""
    return float(radius_ndc) * min(image_size) / 2.0


def _check(points: torch.Tensor, camera: Camera, features: Sequence[torch.Tensor], radius_ndc: float,
           depth_tol: float, mode: str) -> None:
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"project_features: points must be (B, N, 3), got {tuple(points.shape)}")
    if not features:
        raise ValueError("project_features: features must be a (B, C, H, W) map or a non-empty sequence of them")
    for f in features:
        if f.ndim != 4 or f.shape[0] != points.shape[0]:
            raise ValueError(f"project_features: features must be (B, C, H, W) with B={points.shape[0]}, got "
                             f"{tuple(f.shape)}")
    if camera.batch_size != points.shape[0]:
        raise ValueError(f"project_features: camera batch {camera.batch_size} != points batch {points.shape[0]}")
    if not radius_ndc >= 0 or not depth_tol >= 0:
        raise ValueError(f"project_features: radius_ndc and depth_tol must be >= 0, got {radius_ndc}, {depth_tol}")
    if mode not in ("bilinear", "nearest", "zbuffer"):
        raise ValueError(f"project_features: mode must be 'bilinear', 'nearest' or 'zbuffer', got {mode!r}")


def _sample(features: torch.Tensor, uv: torch.Tensor, visible: torch.Tensor, image_size: tuple[int, int],
            mode: str) -> torch.Tensor:
    """features (B, C, Hf, Wf) sampled at uv (B, N, 2) camera pixels -> (B, N, C), zeros where not visible."""
    H, W = image_size
    if mode == "nearest":
        # The feature of the pixel the point falls in, floor(u * Wf / W): consistent with the z-buffer's pixel
        # even exactly on a pixel border, where grid_sample's round-half-even would pick the left neighbour.
        B, C, Hf, Wf = features.shape
        with torch.no_grad():
            col = (uv[..., 0] * (Wf / W)).floor().clamp_(0, Wf - 1)
            row = (uv[..., 1] * (Hf / H)).floor().clamp_(0, Hf - 1)
            flat = torch.where(visible, row * Wf + col, torch.zeros_like(col)).long()  # (B, N)
        out = torch.gather(features.reshape(B, C, Hf * Wf), 2, flat[:, None, :].expand(B, C, flat.shape[1]))
        out = out.transpose(1, 2)
        return out * visible[..., None].to(out.dtype)
    # grid_sample's [-1, 1] coordinates (one op pair for a square image, the same numbers).
    grid = (uv * (2.0 / W) - 1.0 if H == W else
            torch.stack([uv[..., 0] * (2.0 / W) - 1.0, uv[..., 1] * (2.0 / H) - 1.0], dim=-1))
    # Invisible points may have huge uv (behind the camera); park them at the centre so nothing non-finite
    # enters grid_sample or its backward, then zero their features.
    grid = torch.where(visible[..., None], grid, 0.0)
    out = F.grid_sample(features, grid[:, None].to(features.dtype), mode=mode, padding_mode="border",
                        align_corners=False)  # (B, C, 1, N)
    out = out[:, :, 0].transpose(1, 2)
    return out * visible[..., None].to(out.dtype)


def project_features(points: torch.Tensor, camera: Camera, features: torch.Tensor | Sequence[torch.Tensor], *,
                     radius_ndc: float = REFERENCE_RADIUS_NDC, depth_tol: float = 1e-4, z_near: float = 1e-6,
                     mode: str = "bilinear", return_mask: bool = True) -> ProjectedFeatures:
    """Image features of the points visible from the camera (module docstring for the exact rules).

    points: (B, N, 3) in the camera's object frame; camera: B cameras; features: (B, C, Hf, Wf) covering the
    camera's image (any resolution), or a sequence of such maps (each its own C and resolution; C = their
    sum). radius_ndc: splat radius (0.0075 as the reference). depth_tol: relative depth tolerance of the z-test
    (not used by "zbuffer"). z_near: minimum depth in front of the camera. mode: "bilinear" | "nearest" |
    "zbuffer".
    Returns ProjectedFeatures(features (B, N, C), visible (B, N) bool or None, uv (B, N, 2) pixels).
    """
    maps = [features] if isinstance(features, torch.Tensor) else list(features)
    _check(points, camera, maps, radius_ndc, depth_tol, mode)
    B, N, _ = points.shape
    H, W = camera.image_size
    # The projection's matmul and the z-test run in float32 (float64 stays float64) whatever autocast is
    # active: in bf16 the depths of neighbouring points round together (8 mantissa bits, a relative error of
    # ~4e-3 against the 1e-4 depth tolerance), and a large share of the points flips visibility.
    dtype = geometry_dtype(points.dtype)
    with autocast_disabled(points.device.type):
        # Off the CPU (the accelerator path of pdmcli.ops.sync) the 3x3 transform is formed element-wise: `pdm
        # train` enables TF32 on CUDA, under which a float32 matmul keeps only 10 mantissa bits, as unfit for the
        # z-test as bf16.
        proj = camera.to(dtype=dtype).project(points.to(dtype), elementwise=avoid_syncs(points.device))
        uv, depth = proj.uv, proj.depth
        maps = [f.to(torch.promote_types(f.dtype, torch.float32)) for f in maps]
        with torch.no_grad():   # (detach only what carries a graph: a detach is an op too)
            cover = _coverage(uv.detach() if uv.requires_grad else uv,
                              depth.detach() if depth.requires_grad else depth, (H, W),
                              splat_radius_px(radius_ndc, (H, W)), z_near)
        if mode == "zbuffer":
            visible, pixel = _won_pixel(cover, W)
            parts = [_gather_pixels(f, pixel, visible, (H, W)) for f in maps]
        else:
            visible = (cover.covered & (cover.z <= cover.nearest * (1.0 + depth_tol))).any(dim=0)
            # Half-precision feature maps are sampled in float32 too: grid_sample casts the grid to the
            # features' dtype, and a bf16 grid is off by up to ~0.9 px at 224 px.
            parts = [_sample(f, uv, visible, (H, W), mode) for f in maps]
        feats = parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)
    return ProjectedFeatures(feats, visible if return_mask else None, uv)


def geometry_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype camera geometry is computed in: float64 stays, everything else becomes float32."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def autocast_disabled(device_type: str) -> contextlib.AbstractContextManager:
    """A context in which autocast is off for ``device_type`` (a no-op where autocast does not exist)."""
    try:
        return torch.autocast(device_type, enabled=False)
    except RuntimeError:  # a device type without autocast support: nothing to disable
        return contextlib.nullcontext()


class _Coverage(NamedTuple):
    """Per splat offset o (O of them), batch b and point n: pixel (O, B, N) the flat z-buffer index (base b H W
    + row W + col; uncovered: the dump slot B H W), covered (O, B, N) bool, z (O, B, N) the point's depth where
    covered (inf elsewhere), nearest (O, B, N) the pixel's z-buffer minimum, d2 (O, B, N) squared distance from
    the projection to the pixel's centre, base (B, 1) the flat index of each image's first pixel."""

    pixel: torch.Tensor
    covered: torch.Tensor
    z: torch.Tensor
    nearest: torch.Tensor
    d2: torch.Tensor
    base: torch.Tensor


def _coverage(uv: torch.Tensor, depth: torch.Tensor, image_size: tuple[int, int], radius_px: float,
              z_near: float) -> _Coverage:
    """The splat and its z-buffer. uv (B, N, 2), depth (B, N) -> :class:`_Coverage`."""
    B, N = depth.shape
    H, W = image_size
    u, v = uv[..., 0], uv[..., 1]
    inside = (depth > z_near) & (u >= 0) & (u < W) & (v >= 0) & (v < H)  # NaN compares False: excluded
    px0 = torch.where(inside, u, 0.0).floor().long()
    py0 = torch.where(inside, v, 0.0).floor().long()
    # Offsets that can hold a pixel centre within radius: |j + 0.5 - u| <= r with j - floor(u) in
    # (-0.5 - r, 0.5 + r), i.e. |offset| <= ceil(r + 0.5) - 1.
    R = max(0, math.ceil(radius_px + 0.5) - 1)
    r2 = radius_px * radius_px
    dump = B * H * W  # an extra z-buffer slot where uncovered entries go, instead of boolean indexing
    base = torch.arange(B, device=depth.device)[:, None] * (H * W)
    # Every offset (dy, dx) of the (2R + 1)^2 window at once: dy along a first axis, dx along a second, against
    # the (B, N) points (broadcast to (2R + 1, 2R + 1, B, N)): a fixed handful of ops whatever R is.
    side = torch.arange(-R, R + 1, device=depth.device)
    dy, dx = side.view(-1, 1, 1, 1), side.view(1, -1, 1, 1)
    px, py = px0 + dx, py0 + dy                                          # (1, 2R + 1, B, N), (2R + 1, 1, B, N)
    du = (px.to(u.dtype) + 0.5) - u
    dv = (py.to(v.dtype) + 0.5) - v
    d2 = du * du + dv * dv
    near = (px >= 0) & (px < W) & (py >= 0) & (py < H) & (d2 <= r2)
    # A point always covers its own pixel (offset (0, 0)), whatever the radius.
    cov = inside & (near | ((dx == 0) & (dy == 0)))
    pix = torch.where(cov, base + py * W + px, dump).flatten(0, 1)             # (O, B, N), dy major
    cov = cov.flatten(0, 1)
    z = torch.where(cov, depth, float("inf"))                                  # (O, B, N)
    zbuf = torch.full((dump + 1,), float("inf"), dtype=depth.dtype, device=depth.device)
    zbuf.scatter_reduce_(0, pix.reshape(-1), z.reshape(-1), reduce="amin", include_self=True)
    return _Coverage(pix, cov, z, zbuf[pix], d2.flatten(0, 1), base)


def _won_pixel(cover: _Coverage, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``mode="zbuffer"``: visible (B, N) = the point wins a covered pixel; pixel (B, N, 2) the (row, col) of the
    won pixel nearest to its projection (first in offset order on a tie; (0, 0) where not visible)."""
    won = cover.covered & (cover.z <= cover.nearest)
    visible = won.any(dim=0)
    pick = torch.where(won, cover.d2, torch.full_like(cover.d2, float("inf"))).argmin(dim=0)     # (B, N)
    flat = torch.gather(cover.pixel, 0, pick[None]).squeeze(0) - cover.base                       # (B, N)
    flat = torch.where(visible, flat, torch.zeros_like(flat))
    return visible, torch.stack([flat // W, flat % W], dim=-1)


def _gather_pixels(features: torch.Tensor, pixel: torch.Tensor, visible: torch.Tensor,
                   image_size: tuple[int, int]) -> torch.Tensor:
    """features (B, C, Hf, Wf) at image pixels (B, N, 2) (row, col of ``image_size``; the feature pixel holding
    that pixel's centre) -> (B, N, C), zeros where not visible."""
    H, W = image_size
    B, C, Hf, Wf = features.shape
    row = ((2 * pixel[..., 0] + 1) * Hf) // (2 * H)
    col = ((2 * pixel[..., 1] + 1) * Wf) // (2 * W)
    flat = (row * Wf + col).long()
    out = torch.gather(features.reshape(B, C, Hf * Wf), 2, flat[:, None, :].expand(B, C, flat.shape[1]))
    return out.transpose(1, 2) * visible[..., None].to(out.dtype)


def project_features_naive(points: torch.Tensor, camera: Camera, features: torch.Tensor, *,
                           radius_ndc: float = REFERENCE_RADIUS_NDC, depth_tol: float = 1e-4,
                           z_near: float = 1e-6, mode: str = "bilinear") -> ProjectedFeatures:
    """Reference twin of :func:`project_features`: Python loops over cameras, points and pixels, a dict z-buffer
    and hand-written bilinear / nearest sampling (border padding, pixel centres at j + 0.5). For tests."""
    _check(points, camera, [features], radius_ndc, depth_tol, mode)
    B, N, _ = points.shape
    H, W = camera.image_size
    C, Hf, Wf = features.shape[1:]
    uv_all = camera.project(points).uv.detach()
    depth_all = camera.project(points).depth.detach()
    r = splat_radius_px(radius_ndc, (H, W))
    R = max(0, math.ceil(r + 0.5) - 1)
    out = features.new_zeros(B, N, C)
    visible = torch.zeros(B, N, dtype=torch.bool)
    for b in range(B):
        covered: list[list[int]] = [[] for _ in range(N)]
        zbuf: dict[int, float] = {}
        for n in range(N):
            u, v, z = float(uv_all[b, n, 0]), float(uv_all[b, n, 1]), float(depth_all[b, n])
            if not (z > z_near and 0 <= u < W and 0 <= v < H):
                continue
            j0, i0 = math.floor(u), math.floor(v)
            for dy in range(-R, R + 1):
                for dx in range(-R, R + 1):
                    j, i = j0 + dx, i0 + dy
                    if not (0 <= j < W and 0 <= i < H):
                        continue
                    if (dx, dy) != (0, 0) and (j + 0.5 - u) ** 2 + (i + 0.5 - v) ** 2 > r * r:
                        continue
                    covered[n].append(i * W + j)
                    zbuf[i * W + j] = min(zbuf.get(i * W + j, math.inf), z)
        for n in range(N):
            z = float(depth_all[b, n])
            if mode == "zbuffer":
                u, v = float(uv_all[b, n, 0]), float(uv_all[b, n, 1])
                best = None                                  # (squared distance to the centre, pixel)
                for p in covered[n]:
                    i, j = divmod(p, W)
                    d2 = (j + 0.5 - u) ** 2 + (i + 0.5 - v) ** 2
                    if z <= zbuf[p] and (best is None or d2 < best[0]):
                        best = (d2, p)
                if best is not None:
                    visible[b, n] = True
                    i, j = divmod(best[1], W)
                    out[b, n] = features[b, :, math.floor((i + 0.5) * Hf / H), math.floor((j + 0.5) * Wf / W)]
                continue
            if any(z <= zbuf[p] * (1.0 + depth_tol) for p in covered[n]):
                visible[b, n] = True
                u, v = float(uv_all[b, n, 0]), float(uv_all[b, n, 1])
                if mode == "nearest":
                    j = min(max(math.floor(u * Wf / W), 0), Wf - 1)
                    i = min(max(math.floor(v * Hf / H), 0), Hf - 1)
                    out[b, n] = features[b, :, i, j]
                else:
                    out[b, n] = _bilinear(features[b], u * Wf / W - 0.5, v * Hf / H - 0.5)
    return ProjectedFeatures(out, visible, uv_all)


def _bilinear(fmap: torch.Tensor, x: float, y: float) -> torch.Tensor:
    """fmap (C, Hf, Wf) at continuous array coordinates (x col, y row; pixel centres at integers), border."""
    _, Hf, Wf = fmap.shape
    x = min(max(x, 0.0), Wf - 1.0)
    y = min(max(y, 0.0), Hf - 1.0)
    x0, y0 = math.floor(x), math.floor(y)
    x1, y1 = min(x0 + 1, Wf - 1), min(y0 + 1, Hf - 1)
    ax, ay = x - x0, y - y0
    return ((1 - ax) * (1 - ay) * fmap[:, y0, x0] + ax * (1 - ay) * fmap[:, y0, x1]
            + (1 - ax) * ay * fmap[:, y1, x0] + ax * ay * fmap[:, y1, x1])
