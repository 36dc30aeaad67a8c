"""A headless z-buffer triangle rasteriser in numpy, used to render the synthetic datasets.

No OpenGL, no system packages: each triangle's pixel bounding box is cut into 8x8 tiles, tiles that no pixel
centre of the triangle can reach are dropped, and the surviving (triangle, pixel) pairs of a chunk of
triangles are tested at once as rows of flat arrays; a z-buffer keeps the nearest fragment per pixel. :func:`rasterize` is the fast op, :func:`rasterize_naive` its per-triangle
twin that the tests compare it with.

Conventions are those of :mod:`pdmcli.geometry.cameras`: OpenCV camera frame (x right, y down, z forward),
pixel ``(row i, col j)`` covers ``[j, j+1) x [i, i+1)`` and is sampled at its centre ``(j + 0.5, i + 0.5)``.
A pixel belongs to a triangle when its centre is inside the triangle or on an edge. Depth is camera-space
``z``, interpolated perspective-correctly (``1/z`` is linear in screen space).

Triangles with a vertex at or behind the near plane are dropped, not clipped: the synthetic cameras always
see the whole object from outside it.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import numpy as np

#: Triangles with a vertex nearer than this (camera z) are dropped.
NEAR = 1e-4
#: (triangle, pixel) pairs rasterised at once; bounds the memory of :func:`rasterize` (~100 B per pair).
CHUNK_PAIRS = 1 << 21
#: Side of the pixel tiles that are tested against a triangle before its pixels are.
TILE = 8


class Fragments(NamedTuple):
    """Result of :func:`rasterize`, one entry per pixel of an (H, W) image.

    face_idx: (H, W) int64, index of the nearest triangle covering the pixel centre, -1 where none.
    depth: (H, W) float64 camera-space z of that triangle at the pixel centre, inf where none.
    bary: (H, W, 3) float64 screen-space barycentric coordinates of the pixel centre in that triangle
        (zeros where none). Perspective-correct weights are ``bary / z_vertex`` renormalised.
    """

    face_idx: np.ndarray
    depth: np.ndarray
    bary: np.ndarray


class Render(NamedTuple):
    """Result of :func:`render_mesh`.

    rgba: (H, W, 4) uint8, straight (not premultiplied) colour; alpha = pixel coverage (255 everywhere when a
        background was given).
    depth: (H, W) float32 camera-space z of the nearest surface in the pixel, inf on the background.
    mask: (H, W) bool, True where the object covers any part of the pixel (coverage > 0).
    """

    rgba: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


# ------------------------------------------------------------------------------------------- rasteriser
def _check_screen_inputs(verts: np.ndarray, faces: np.ndarray, image_size: Sequence[int]) -> tuple[int, int]:
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must be (V, 3) (u, v, z), got {verts.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError("faces index outside verts")
    if len(image_size) != 2 or min(image_size) <= 0:
        raise ValueError(f"image_size must be (H, W) > 0, got {image_size}")
    return int(image_size[0]), int(image_size[1])


def _edge_coefficients(tri: np.ndarray) -> np.ndarray:
    """Barycentric weights as affine functions of the pixel position. tri: (F, 3, 2) -> (F, 3, 3).

    ``w_k(px, py) = c[k, 0] px + c[k, 1] py + c[k, 2]``: the edge function opposite vertex k divided by the
    signed area, so the weights sum to 1 and do not depend on the winding. Shared by the fast and the naive
    rasteriser so that both decide edge cases with the same arithmetic.
    """
    ax, ay = tri[:, 0, 0], tri[:, 0, 1]
    bx, by = tri[:, 1, 0], tri[:, 1, 1]
    cx, cy = tri[:, 2, 0], tri[:, 2, 1]
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    # edge (p, q) opposite the vertex: w = (qx - px_) (y) ... expanded as A x + B y + C
    coef = np.empty((len(tri), 3, 3))
    for k, ((px_, py_), (qx, qy)) in enumerate((((bx, by), (cx, cy)), ((cx, cy), (ax, ay)), ((ax, ay), (bx, by)))):
        coef[:, k, 0] = (py_ - qy) / area
        coef[:, k, 1] = (qx - px_) / area
        coef[:, k, 2] = (px_ * qy - py_ * qx) / area
    return coef


def _edge_weights(coef: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Evaluate :func:`_edge_coefficients`. coef: (..., 3, 3), px/py: (...) -> (..., 3)."""
    return coef[..., 0] * px[..., None] + coef[..., 1] * py[..., None] + coef[..., 2]


def _pixel_boxes(tri: np.ndarray, H: int, W: int) -> tuple[np.ndarray, ...]:
    """Inclusive ranges of pixel columns/rows whose centres can be inside each triangle. tri: (F, 3, 2)."""
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    # centre j + 0.5 >= lo  <=>  j >= lo - 0.5
    j0 = np.clip(np.ceil(lo[:, 0] - 0.5), 0, W).astype(np.int64)
    j1 = np.clip(np.floor(hi[:, 0] - 0.5), -1, W - 1).astype(np.int64)
    i0 = np.clip(np.ceil(lo[:, 1] - 0.5), 0, H).astype(np.int64)
    i1 = np.clip(np.floor(hi[:, 1] - 0.5), -1, H - 1).astype(np.int64)
    return j0, j1, i0, i1


def _valid_faces(tri: np.ndarray, z: np.ndarray) -> np.ndarray:
    area = ((tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1])
            - (tri[:, 1, 1] - tri[:, 0, 1]) * (tri[:, 2, 0] - tri[:, 0, 0]))
    return (np.abs(area) > 1e-12) & (z.min(axis=1) > NEAR) & np.isfinite(tri).all(axis=(1, 2))


def rasterize(verts: np.ndarray, faces: np.ndarray, image_size: Sequence[int], *,
              chunk_pairs: int = CHUNK_PAIRS) -> Fragments:
    """Z-buffer rasterisation of screen-space triangles.

    verts: (V, 3) float, ``(u, v, z)``: pixel coordinates and camera-space depth. faces: (F, 3) int.
    image_size: (H, W). Ties in depth go to the lower face index. Returns :class:`Fragments`.
    """
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    H, W = _check_screen_inputs(verts, faces, image_size)
    zbuf = np.full(H * W, np.inf)
    fbuf = np.full(H * W, -1, dtype=np.int64)
    bbuf = np.zeros((H * W, 3))
    tri_all = verts[faces][:, :, :2]
    z_all = verts[faces][:, :, 2]
    face_ids = np.nonzero(_valid_faces(tri_all, z_all))[0]
    j0, j1, i0, i1 = _pixel_boxes(tri_all[face_ids], H, W)
    nx, ny = np.maximum(j1 - j0 + 1, 0), np.maximum(i1 - i0 + 1, 0)
    counts = nx * ny
    keep = counts > 0
    face_ids, j0, i0, nx, ny = face_ids[keep], j0[keep], i0[keep], nx[keep], ny[keep]
    coef = _edge_coefficients(tri_all[face_ids])
    inv_z = 1.0 / z_all[face_ids]
    # Split each box into TILE x TILE tiles and drop the tiles no pixel centre of which can be inside: the
    # maximum of each edge function over a tile is at one of its corner centres.
    ntx, nty = -(-nx // TILE), -(-ny // TILE)
    nt = ntx * nty
    tk = np.repeat(np.arange(len(face_ids)), nt)
    tloc = np.arange(int(nt.sum())) - np.repeat(np.cumsum(nt) - nt, nt)
    ty, tx = np.divmod(tloc, ntx[tk])
    cx0, cy0 = j0[tk] + tx * TILE, i0[tk] + ty * TILE
    cx1 = np.minimum(cx0 + TILE - 1, (j0 + nx - 1)[tk])
    cy1 = np.minimum(cy0 + TILE - 1, (i0 + ny - 1)[tk])
    c = coef[tk]
    edge_max = (c[..., 0] * (np.where(c[..., 0] > 0, cx1[:, None], cx0[:, None]) + 0.5)
                + c[..., 1] * (np.where(c[..., 1] > 0, cy1[:, None], cy0[:, None]) + 0.5) + c[..., 2])
    live = (edge_max >= -1e-9).all(axis=1)  # tolerance: never drop a tile over rounding
    tk, cx0, cy0 = tk[live], cx0[live], cy0[live]
    tw, th = cx1[live] - cx0 + 1, cy1[live] - cy0 + 1
    tcount = tw * th
    # Chunks of consecutive tiles with at most ~chunk_pairs (tile, pixel) pairs.
    ends = np.cumsum(tcount)
    start = 0
    while start < len(tk):
        base = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, base + chunk_pairs, side="right")), start + 1)
        cnt = tcount[start:stop]
        t = np.repeat(np.arange(start, stop), cnt)  # tile of each pair
        local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        dy, dx = np.divmod(local, tw[t])
        col, row = cx0[t] + dx, cy0[t] + dy
        k = tk[t]  # position in face_ids of each pair
        w = _edge_weights(coef[k], col + 0.5, row + 0.5)
        inside = (w >= 0).all(axis=1)
        k, w, pix = k[inside], w[inside], (row * W + col)[inside]
        depth = 1.0 / (w * inv_z[k]).sum(axis=1)
        # z-test: nearest fragment of the chunk, kept only if strictly nearer than the buffer (earlier chunks
        # hold lower face indices); among equal depths in the chunk, the first pair (lowest face) wins.
        before = zbuf[pix]
        np.minimum.at(zbuf, pix, depth)
        win = np.nonzero((depth == zbuf[pix]) & (depth < before))[0]
        _, first = np.unique(pix[win], return_index=True)
        win = win[first]
        fbuf[pix[win]] = face_ids[k[win]]
        bbuf[pix[win]] = w[win]
        start = stop
    return Fragments(fbuf.reshape(H, W), zbuf.reshape(H, W), bbuf.reshape(H, W, 3))


def rasterize_naive(verts: np.ndarray, faces: np.ndarray, image_size: Sequence[int]) -> Fragments:
    """Reference twin of :func:`rasterize`: one triangle at a time over the whole image (slow; tests only)."""
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    H, W = _check_screen_inputs(verts, faces, image_size)
    zbuf = np.full((H, W), np.inf)
    fbuf = np.full((H, W), -1, dtype=np.int64)
    bbuf = np.zeros((H, W, 3))
    py, px = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    valid = _valid_faces(verts[faces][:, :, :2], verts[faces][:, :, 2])
    for f in range(len(faces)):
        if not valid[f]:
            continue
        tri = verts[faces[f]]
        w = _edge_weights(_edge_coefficients(tri[None, :, :2])[0], px, py)
        inside = (w >= 0).all(axis=-1)
        depth = np.full((H, W), np.inf)
        depth[inside] = 1.0 / (w[inside] * (1.0 / tri[:, 2])).sum(axis=-1)
        better = depth < zbuf
        zbuf[better], fbuf[better], bbuf[better] = depth[better], f, w[better]
    return Fragments(fbuf, zbuf, bbuf)


# ------------------------------------------------------------------------------------------- shading
#: A procedural texture: object points (P, 3) and their face indices (P,) -> brightness factors (P,).
Texture = Callable[[np.ndarray, np.ndarray], np.ndarray]


def camera_relative_light(R: np.ndarray, direction_cam: Sequence[float] = (-0.4, -0.6, -0.7)) -> np.ndarray:
    """A light direction in object coordinates given in the camera frame (x right, y down, z forward).

    The default points from the surface towards the viewer's upper left, so every view is lit from the
    front. R: (3, 3) object-to-camera rotation. Returns a unit (3,) vector.
    """
    d = np.asarray(direction_cam, dtype=np.float64)
    d = np.asarray(R, dtype=np.float64).T @ d
    return d / np.linalg.norm(d)


def render_mesh(mesh, camera, *, light_dir: Sequence[float] | None = None, ambient: float = 0.35,
                background: np.ndarray | Sequence[int] | None = None, supersample: int = 2,
                texture: Texture | None = None) -> Render:
    """Render a coloured triangle mesh with Lambertian shading.

    mesh: a ``trimesh.Trimesh`` (face colours are read from ``mesh.visual.face_colors``).
    camera: :class:`pdmcli.geometry.cameras.Camera` with batch size 1; the output has its ``image_size``.
    light_dir: (3,) direction *towards* the light in object coordinates (default: from the viewer's upper
        left, :func:`camera_relative_light`). Shading is two-sided: each face's normal is turned to the camera.
    ambient: share of the colour lit regardless of the light, in [0, 1].
    background: None (transparent) or an RGB colour (3,) or image (H, W, 3) uint8 to composite over.
    supersample: render at this factor and average down; alpha is the pixel coverage.
    texture: optional brightness factors per surface point (see :data:`Texture`).
    """
    if camera.batch_size != 1:
        raise ValueError(f"render_mesh needs a camera with batch size 1, got {camera.batch_size}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if not 0.0 <= ambient <= 1.0:
        raise ValueError(f"ambient must be in [0, 1], got {ambient}")
    H, W = camera.image_size
    s = int(supersample)
    R = camera.R[0].detach().cpu().double().numpy()
    T = camera.T[0].detach().cpu().double().numpy()
    K = camera.K[0].detach().cpu().double().numpy()
    K = np.diag([s, s, 1.0]) @ K  # pixel coordinates scale with the resolution (continuous convention)
    V = np.asarray(mesh.vertices, dtype=np.float64)
    F = np.asarray(mesh.faces, dtype=np.int64)
    cam = V @ R.T + T
    z = cam[:, 2]
    zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
    uvw = cam @ K.T
    screen = np.stack([uvw[:, 0] / zs, uvw[:, 1] / zs, z], axis=1)
    frags = rasterize(screen, F, (H * s, W * s))

    hit = frags.face_idx >= 0
    fid = frags.face_idx[hit]
    # Perspective-correct barycentrics: screen weights over vertex depth, renormalised.
    b = frags.bary[hit] / z[F[fid]]
    b /= b.sum(axis=1, keepdims=True)
    points = np.einsum("pk,pkc->pc", b, V[F[fid]])

    tri = V[F]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-20)
    centre = -R.T @ T
    facing = np.einsum("fc,fc->f", normals, centre - tri[:, 0])
    normals[facing < 0] *= -1.0
    light = camera_relative_light(R) if light_dir is None else np.asarray(light_dir, dtype=np.float64)
    light = light / np.linalg.norm(light)
    lambert = np.clip(normals @ light, 0.0, None)
    intensity = ambient + (1.0 - ambient) * lambert[fid]
    if texture is not None:
        intensity = intensity * np.asarray(texture(points, fid), dtype=np.float64)
    base = np.asarray(mesh.visual.face_colors, dtype=np.float64)[:, :3] / 255.0
    colour = np.zeros((H * s, W * s, 3))
    colour[hit] = np.clip(base[fid] * intensity[:, None], 0.0, 1.0)

    # Box-filter down: premultiplied colour and coverage.
    cover = hit.reshape(H, s, W, s).mean(axis=(1, 3))
    premult = colour.reshape(H, s, W, s, 3).mean(axis=(1, 3))
    depth = frags.depth.reshape(H, s, W, s).min(axis=(1, 3)).astype(np.float32)
    mask = cover > 0
    rgba = np.zeros((H, W, 4), dtype=np.uint8)
    if background is None:
        straight = np.where(mask[..., None], premult / np.maximum(cover, 1e-12)[..., None], 0.0)
        rgba[..., :3] = np.round(np.clip(straight, 0, 1) * 255.0)
        rgba[..., 3] = np.round(cover * 255.0)
    else:
        bg = np.asarray(background, dtype=np.float64) / 255.0
        bg = np.broadcast_to(bg, (H, W, 3))
        out = premult + (1.0 - cover)[..., None] * bg
        rgba[..., :3] = np.round(np.clip(out, 0, 1) * 255.0)
        rgba[..., 3] = 255
    return Render(rgba, depth, mask)
