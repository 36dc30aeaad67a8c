"""A headless numpy point splatter: a cloud seen from a point on a sphere, drawn as depth-shaded disks.

Viewpoint: ``azimuth`` / ``elevation`` in degrees on a sphere around ``center`` in the object frame (y up,
as ShapeNet v1 and the R2N2 renders); the view axes are those of the R2N2 camera
(:func:`pdmcli.geometry.cameras.r2n2_extrinsics_gl`: right, up, and "back" = from the centre towards the
viewer), so azimuth 0 / elevation 0 looks along -x.

Framing: a fixed ``extent`` (object units) maps to ``margin`` x half the image, whatever the cloud, so
clouds drawn with the same extent and centre (input, reconstruction, ground truth) are directly comparable.
``orthographic`` maps (x, y) linearly; ``perspective`` puts the eye at ``distance_factor * extent`` and scales
so that the plane through the centre has the orthographic scale.

Pixels follow the camera module's convention: pixel (row i, col j) covers [j, j+1) x [i, i+1); a point at
continuous (u, v) lands in pixel (floor(v), floor(u)) and covers the pixels within ``point_radius`` of that
one (a disk). A z-buffer keeps the nearest point per pixel (ties: the lower point index).

Shading: the view depth of a point, relative to the fixed range [-extent, +extent] around the centre (again
not per cloud), picks its colour between a dark saturated ``near`` colour and a light ``far`` one.

:func:`splat` is vectorised (sort by pixel then depth); :func:`splat_naive` is its per-point loop twin.
"""

from __future__ import annotations

from typing import Literal, NamedTuple, Sequence

import numpy as np

Projection = Literal["orthographic", "perspective"]

#: default colours (RGB uint8): background light grey; a blue for clouds.
BACKGROUND = (246, 246, 246)
BLUE = (31, 94, 180)
ORANGE = (214, 96, 20)


class Splat(NamedTuple):
    """image: (H, W, 3) uint8. depth: (H, W) float32 view depth of the visible point (inf where empty; larger is
    farther). index: (H, W) int64 index of the visible point (-1 where empty)."""

    image: np.ndarray
    depth: np.ndarray
    index: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.index >= 0


class Projected(NamedTuple):
    """uv: (N, 2) continuous pixel coordinates (u right, v down); depth: (N,) view depth (larger = farther;
    0 at the centre plane for orthographic views); shade: (N,) depth in [0, 1] over the fixed range."""

    uv: np.ndarray
    depth: np.ndarray
    shade: np.ndarray


def view_axes(azimuth: float, elevation: float) -> np.ndarray:
    """(3, 3) rows: right, up, back (towards the viewer) in object coordinates."""
    from ..geometry.cameras import r2n2_extrinsics_gl

    R, _ = r2n2_extrinsics_gl(float(azimuth), float(elevation), 1.0)
    return np.asarray(R, dtype=np.float64)


def _check(points: np.ndarray, image_size: int | Sequence[int], extent: float, point_radius: int,
           projection: str, distance_factor: float) -> tuple[np.ndarray, int, int]:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[-1] != 3:
        raise ValueError(f"splat: points must be (N, 3), got {tuple(pts.shape)}")
    pts = pts.astype(np.float64)
    if not np.isfinite(pts).all():
        pts = pts[np.isfinite(pts).all(axis=1)]  # NaN points are not drawn (a broken sample still renders)
    H, W = (int(image_size), int(image_size)) if np.isscalar(image_size) else (int(image_size[0]), int(image_size[1]))
    if H < 1 or W < 1:
        raise ValueError(f"splat: image_size must be positive, got {image_size}")
    if not extent > 0:
        raise ValueError(f"splat: extent must be > 0, got {extent}")
    if not isinstance(point_radius, (int, np.integer)) or point_radius < 0:
        raise ValueError(f"splat: point_radius must be an int >= 0, got {point_radius!r}")
    if projection not in ("orthographic", "perspective"):
        raise ValueError(f"splat: projection must be 'orthographic' or 'perspective', got {projection!r}")
    if not distance_factor > 1:
        raise ValueError(f"splat: distance_factor must be > 1 (the eye outside the framing sphere), got {distance_factor}")
    return pts, H, W


def project(points: np.ndarray, *, azimuth: float = 30.0, elevation: float = 20.0,
            image_size: int | Sequence[int] = 256, extent: float = 1.0, center: Sequence[float] | None = None,
            projection: Projection = "orthographic", margin: float = 0.92,
            distance_factor: float = 3.0) -> Projected:
    """Project points (N, 3) to the pixels of the view (see the module doc). NaN points must be removed first."""
    pts = np.asarray(points, dtype=np.float64)
    H, W = (int(image_size), int(image_size)) if np.isscalar(image_size) else (int(image_size[0]), int(image_size[1]))
    c = np.zeros(3) if center is None else np.asarray(center, dtype=np.float64).reshape(3)
    axes = view_axes(azimuth, elevation)
    cam = (pts - c) @ axes.T  # (N, 3): right, up, back
    scale = margin * min(H, W) / 2.0 / extent  # pixels per object unit at the centre plane
    rel_depth = -cam[:, 2]  # > 0 behind the centre plane
    if projection == "orthographic":
        x, y, depth = cam[:, 0], cam[:, 1], rel_depth
    else:
        eye = distance_factor * extent
        z = np.maximum(eye - cam[:, 2], 1e-6 * extent)  # distance along the view axis from the eye
        x, y, depth = cam[:, 0] * eye / z, cam[:, 1] * eye / z, z
    uv = np.stack([W / 2.0 + scale * x, H / 2.0 - scale * y], axis=1)
    shade = np.clip((rel_depth + extent) / (2.0 * extent), 0.0, 1.0)
    return Projected(uv, depth, shade)


def shade_colors(shade: np.ndarray, color: Sequence[int] = BLUE) -> np.ndarray:
    """(N,) depth in [0, 1] -> (N, 3) uint8: near (0) = the colour darkened and saturated, far (1) = a light
    tint of it. Monotone: brightness increases with depth."""
    base = np.asarray(color, dtype=np.float64) / 255.0
    near = base * 0.55  # darker, same hue
    far = 0.3 * base + 0.7 * np.ones(3) * 0.93  # light tint, below the background's brightness
    t = np.asarray(shade, dtype=np.float64)[:, None]
    rgb = (1.0 - t) * near + t * far
    return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)


def _disk(radius: int) -> np.ndarray:
    r = int(radius)
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    keep = dx * dx + dy * dy <= r * r
    return np.stack([dy[keep], dx[keep]], axis=1)  # (K, 2) row, col offsets


def splat(points: np.ndarray, *, azimuth: float = 30.0, elevation: float = 20.0,
          image_size: int | Sequence[int] = 256, extent: float = 1.0, center: Sequence[float] | None = None,
          projection: Projection = "orthographic", point_radius: int = 1, color: Sequence[int] = BLUE,
          background: Sequence[int] = BACKGROUND, margin: float = 0.92, distance_factor: float = 3.0) -> Splat:
    """Render points (N, 3) into a :class:`Splat` (see the module doc for view, framing and shading)."""
    pts, H, W = _check(points, image_size, extent, point_radius, projection, distance_factor)
    img = np.empty((H, W, 3), dtype=np.uint8)
    img[:] = np.asarray(background, dtype=np.uint8)
    depth_img = np.full((H, W), np.inf, dtype=np.float32)
    index_img = np.full((H, W), -1, dtype=np.int64)
    if pts.shape[0] == 0:
        return Splat(img, depth_img, index_img)
    proj = project(pts, azimuth=azimuth, elevation=elevation, image_size=(H, W), extent=extent, center=center,
                   projection=projection, margin=margin, distance_factor=distance_factor)
    col0 = np.floor(proj.uv[:, 0]).astype(np.int64)
    row0 = np.floor(proj.uv[:, 1]).astype(np.int64)
    offs = _disk(point_radius)
    rows = (row0[:, None] + offs[None, :, 0]).ravel()
    cols = (col0[:, None] + offs[None, :, 1]).ravel()
    pid = np.repeat(np.arange(pts.shape[0]), offs.shape[0])
    inside = (rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)
    rows, cols, pid = rows[inside], cols[inside], pid[inside]
    if pid.size == 0:
        return Splat(img, depth_img, index_img)
    pix = rows * W + cols
    # z-buffer without a Python loop: sort by (pixel, depth, point index) and keep the first of each pixel.
    order = np.lexsort((pid, proj.depth[pid], pix))
    pix_sorted = pix[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = pix_sorted[1:] != pix_sorted[:-1]
    win_pix, win_pid = pix_sorted[first], pid[order][first]
    colors = shade_colors(proj.shade, color)
    img.reshape(-1, 3)[win_pix] = colors[win_pid]
    depth_img.reshape(-1)[win_pix] = proj.depth[win_pid]
    index_img.reshape(-1)[win_pix] = win_pid
    return Splat(img, depth_img, index_img)


def splat_naive(points: np.ndarray, *, azimuth: float = 30.0, elevation: float = 20.0,
                image_size: int | Sequence[int] = 256, extent: float = 1.0, center: Sequence[float] | None = None,
                projection: Projection = "orthographic", point_radius: int = 1, color: Sequence[int] = BLUE,
                background: Sequence[int] = BACKGROUND, margin: float = 0.92, distance_factor: float = 3.0) -> Splat:
    """Per-point, per-pixel loop twin of :func:`splat` (a strict ``<`` z-test keeps the lower index on ties)."""
    pts, H, W = _check(points, image_size, extent, point_radius, projection, distance_factor)
    img = np.empty((H, W, 3), dtype=np.uint8)
    img[:] = np.asarray(background, dtype=np.uint8)
    depth_img = np.full((H, W), np.inf, dtype=np.float32)
    best = np.full((H, W), np.inf, dtype=np.float64)
    index_img = np.full((H, W), -1, dtype=np.int64)
    if pts.shape[0] == 0:
        return Splat(img, depth_img, index_img)
    proj = project(pts, azimuth=azimuth, elevation=elevation, image_size=(H, W), extent=extent, center=center,
                   projection=projection, margin=margin, distance_factor=distance_factor)
    colors = shade_colors(proj.shade, color)
    r = int(point_radius)
    for i in range(pts.shape[0]):
        c0, r0 = int(np.floor(proj.uv[i, 0])), int(np.floor(proj.uv[i, 1]))
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                if dx * dx + dy * dy > r * r:
                    continue
                y, x = r0 + dy, c0 + dx
                if 0 <= y < H and 0 <= x < W and proj.depth[i] < best[y, x]:
                    best[y, x] = proj.depth[i]
                    depth_img[y, x] = proj.depth[i]
                    index_img[y, x] = i
                    img[y, x] = colors[i]
    return Splat(img, depth_img, index_img)


def framing(*clouds: np.ndarray | None, percentile: float = 99.5, pad: float = 1.08) -> tuple[np.ndarray, float]:
    """(center (3,), extent) that frames the clouds: the first cloud's mean, and ``pad`` x the largest
    ``percentile`` distance from it over all clouds (a percentile, so a few stray points don't shrink the
    object). Draw related clouds with the same framing so they compare. NaN points are ignored."""
    valid = [np.asarray(c, dtype=np.float64) for c in clouds if c is not None and np.ndim(c) == 2 and len(c)]
    valid = [c[np.isfinite(c).all(axis=1)] for c in valid]
    valid = [c for c in valid if len(c)]
    if not valid:
        return np.zeros(3), 1.0
    center = valid[0].mean(axis=0)
    radius = max(float(np.percentile(np.linalg.norm(c - center, axis=1), percentile)) for c in valid)
    return center, max(radius * pad, 1e-6)
