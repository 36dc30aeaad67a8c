"""Point-cloud utilities: normalisation, PLY / cloud file I/O, mesh surface sampling, random rotations.

Normalisation (docs/design.md §2): ``p_n = (p - mean) / scale`` with ``mean`` the per-axis mean (3,) and ``scale`` one
scalar, the population standard deviation over all 3N coordinates of the *centred* cloud,
``scale = sqrt(mean(|p - mean|^2) / 3)``. The reference (PointFlow's ShapeNet-15k loader, kept by PC^2 / BDM)
takes ``np.std`` of the flattened raw coordinates, i.e. it centres on the scalar mean of all x, y and z values
instead of per axis; on centred-ish ShapeNet objects the two agree closely, and ours does not depend on where
the object sits. Split-wide normalisation (R2N2) uses :func:`fit_normalization` over all training clouds, and
per-shape normalisation (Pix3D) calls :func:`normalize` on one cloud.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, NamedTuple

import numpy as np
import torch

from ..atomic import atomic_open
from ..errors import DataError, clip

__all__ = ["Normalized", "normalize", "denormalize", "fit_normalization", "Cloud", "write_ply", "read_ply",
           "read_cloud", "sample_mesh", "random_rotation", "CLOUD_SUFFIXES"]

CLOUD_SUFFIXES = (".ply", ".npy", ".npz", ".xyz")


# ---------------------------------------------------------------------------------------------- normalisation
class Normalized(NamedTuple):
    """Result of :func:`normalize`: points (..., N, 3) normalised, mean (..., 3), scale (...) (same array type
    as the input: numpy or torch)."""

    points: Any
    mean: Any
    scale: Any


def _is_torch(x: Any) -> bool:
    return isinstance(x, torch.Tensor)


def normalize(points: Any, mean: Any = None, scale: Any = None) -> Normalized:
    """``(points - mean) / scale`` per cloud.

    points: (N, 3) or (B, N, 3), numpy or torch. mean: (3,) / (B, 3) and scale: scalar / (B,); each computed
    from the cloud when None (module docstring: per-axis mean, scalar std of the centred cloud). Raises
    ValueError for a cloud with zero spread.
    """
    if points.ndim not in (2, 3) or points.shape[-1] != 3:
        raise ValueError(f"normalize: points must be (N, 3) or (B, N, 3), got {tuple(points.shape)}")
    if points.shape[-2] == 0 and (mean is None or scale is None):
        raise ValueError("normalize: cannot compute mean/scale of an empty cloud")
    t = _is_torch(points)
    if mean is None:
        mean = points.mean(axis=-2) if not t else points.mean(dim=-2)
    else:
        mean = torch.as_tensor(mean, dtype=points.dtype, device=points.device) if t else \
            np.asarray(mean, dtype=points.dtype)
    centred = points - mean[..., None, :]
    if scale is None:
        sq = centred ** 2
        scale = (sq.mean(axis=(-2, -1)) if not t else sq.mean(dim=(-2, -1))) ** 0.5
        if bool((scale <= 0).any()) if t else bool(np.any(scale <= 0)):
            raise ValueError("normalize: a cloud has zero spread (all points equal); it cannot be normalised")
    else:
        scale = torch.as_tensor(scale, dtype=points.dtype, device=points.device) if t else \
            np.asarray(scale, dtype=points.dtype)
    return Normalized(centred / scale[..., None, None], mean, scale)


def denormalize(points: Any, mean: Any, scale: Any) -> Any:
    """Inverse of :func:`normalize`: points (..., N, 3) * scale (...) + mean (..., 3)."""
    if _is_torch(points):
        mean = torch.as_tensor(mean, dtype=points.dtype, device=points.device)
        scale = torch.as_tensor(scale, dtype=points.dtype, device=points.device)
    else:
        mean, scale = np.asarray(mean), np.asarray(scale)
    return points * scale[..., None, None] + mean[..., None, :]


def fit_normalization(clouds: Iterable[np.ndarray]) -> tuple[np.ndarray, float]:
    """Split-wide (mean (3,), scale) over many (N_i, 3) clouds pooled, with the same definition as
    :func:`normalize` (two passes in float64, so it works on a stream of clouds)."""
    clouds = [np.asarray(c, dtype=np.float64) for c in clouds]
    if not clouds or sum(len(c) for c in clouds) == 0:
        raise ValueError("fit_normalization: no points given")
    total = sum(len(c) for c in clouds)
    mean = sum(c.sum(axis=0) for c in clouds) / total
    var = sum(((c - mean) ** 2).sum() for c in clouds) / (3 * total)
    if not var > 0:
        raise ValueError("fit_normalization: the clouds have zero spread")
    return mean, float(np.sqrt(var))


# ---------------------------------------------------------------------------------------------- PLY I/O
class Cloud(NamedTuple):
    """A cloud read from disk: points (N, 3) float32, colors (N, 3) uint8 or None."""

    points: np.ndarray
    colors: np.ndarray | None


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def write_ply(path: str | os.PathLike, points: Any, colors: Any = None) -> None:
    """Write a binary little-endian PLY (float32 x, y, z and optional uchar red, green, blue), atomically.

    points: (N, 3); colors: (N, 3) uint8, or floats in [0, 1] (scaled by 255 and rounded)."""
    pts = np.asarray(points.detach().cpu() if _is_torch(points) else points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"write_ply: points must be (N, 3), got {pts.shape}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        col = np.asarray(colors.detach().cpu() if _is_torch(colors) else colors)
        if col.shape != pts.shape:
            raise ValueError(f"write_ply: colors must be (N, 3) like points {pts.shape}, got {col.shape}")
        if col.dtype != np.uint8:
            col = np.clip(np.rint(col.astype(np.float64) * 255.0), 0, 255).astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    data = np.empty(len(pts), dtype=fields)
    data["x"], data["y"], data["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        data["red"], data["green"], data["blue"] = col[:, 0], col[:, 1], col[:, 2]
    with atomic_open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(data.tobytes())


def _bad(path: Path, what: str) -> DataError:
    return DataError(f"point cloud {path}: {what}; re-export it as a PLY/NPY with an (N, 3) array of xyz")


def read_ply(path: str | os.PathLike) -> Cloud:
    """Read the vertices (x, y, z, optional red/green/blue) of an ascii or binary PLY. Other elements (faces)
    are ignored when they come after the vertices. Raises DataError on a malformed file."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise DataError(f"point cloud {path}: cannot read it ({err.strerror}); check the path") from err
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise _bad(path, "not a PLY file (no 'ply' magic or no end_header)")
    nl = raw.find(b"\n", end)
    body = raw[nl + 1:] if nl >= 0 else b""
    lines = raw[:end].decode("ascii", errors="backslashreplace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            if not (tok[2].isascii() and tok[2].isdigit()):
                raise _bad(path, f"element {clip(tok[1], 40)!r} has the count {clip(tok[2], 40)!r}, not a whole "
                                 "number")
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property" and elements:
            if len(tok) >= 2 and tok[1] == "list":
                elements[-1][2].append(("list", " ".join(tok[2:])))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES and tok[2].isascii() and tok[2].isprintable():
                if tok[2] in [n for n, _ in elements[-1][2]]:
                    raise _bad(path, f"element {clip(elements[-1][0], 40)!r} declares the property "
                                     f"{clip(tok[2], 40)!r} twice")
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise _bad(path, f"unsupported property line {clip(line.strip())!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _bad(path, f"unknown PLY format {fmt!r}")
    offset = 0  # bytes (binary) or lines (ascii) consumed by elements before the vertices
    text_rows = body.decode("ascii", errors="replace").splitlines() if fmt == "ascii" else None
    for name, count, props in elements:
        if name != "vertex":
            if any(p[0] == "list" for p in props):
                raise _bad(path, f"element {name!r} with list properties before the vertices")
            offset += count if fmt == "ascii" else count * sum(int(t[1:]) for _, t in props)
            continue
        names = [p[0] for p in props]
        if not {"x", "y", "z"} <= set(names) or any(p[0] == "list" for p in props):
            raise _bad(path, "the vertex element lacks x, y, z properties")
        if fmt == "ascii":
            rows = text_rows[offset:offset + count]
            try:
                arr = np.array([[float(v) for v in r.split()[:len(names)]] for r in rows], dtype=np.float64)
            except ValueError as err:
                raise _bad(path, "non-numeric vertex data") from err
            if arr.shape != (count, len(names)):
                raise _bad(path, f"expected {count} vertex rows of {len(names)} values")
            col = {n: arr[:, i] for i, n in enumerate(names)}
        else:
            endian = "<" if fmt == "binary_little_endian" else ">"
            try:
                dt = np.dtype([(n, endian + t) for n, t in props])
            except (ValueError, TypeError) as err:   # names numpy will not take as fields
                raise _bad(path, f"a vertex property numpy cannot read ({clip(str(err), 80)})") from None
            if len(body) < offset + count * dt.itemsize:
                raise _bad(path, f"truncated: {count} vertices announced, the file is shorter")
            data = np.frombuffer(body, dtype=dt, count=count, offset=offset)
            col = {n: data[n] for n in names}
        points = np.stack([col["x"], col["y"], col["z"]], axis=1).astype(np.float64)
        colors = None
        if {"red", "green", "blue"} <= set(names):
            colors = np.stack([col["red"], col["green"], col["blue"]], axis=1)
            colors = np.clip(colors, 0, 255).astype(np.uint8)
        return Cloud(_validated(points, path), colors)
    raise _bad(path, "no vertex element")


#: The largest magnitude a float32 coordinate holds; clouds are kept as float32.
FLOAT32_MAX = float(np.finfo(np.float32).max)


def _validated(points: np.ndarray, path: Path) -> np.ndarray:
    """``points`` as a (N, 3) float32 array; DataError for another shape, no points, NaN / inf, or values
    float32 cannot hold (checked before the cast, which would turn them into inf)."""
    if points.ndim != 2 or points.shape[1] != 3:
        raise _bad(path, f"expected an (N, 3) array, got shape {points.shape}")
    if len(points) == 0:
        raise _bad(path, "it holds no points")
    pts = np.asarray(points, dtype=np.float64) if points.dtype.kind != "f" or points.itemsize > 8 else points
    if not np.isfinite(pts).all():
        raise _bad(path, "it holds NaN or infinite coordinates")
    largest = float(np.abs(pts).max())
    if largest > FLOAT32_MAX:
        raise DataError(f"point cloud {path}: coordinates up to {largest:.3g} overflow float32 (at most "
                        f"{FLOAT32_MAX:.3g}); rescale the cloud (e.g. to metres) and save it again")
    return np.ascontiguousarray(pts, dtype=np.float32)


def read_cloud(path: str | os.PathLike) -> np.ndarray:
    """Points (N, 3) float32 of a .ply, .npy, .npz (key ``points``, else its only array) or .xyz (whitespace
    text, first three columns) file. Raises DataError naming the file on anything malformed."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise DataError(f"point cloud {path}: unsupported extension {suffix!r}; use one of "
                        f"{', '.join(CLOUD_SUFFIXES)}")
    if not path.is_file():
        raise DataError(f"point cloud {path}: file not found; check the path")
    if suffix == ".ply":
        return read_ply(path).points
    try:
        if suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
        elif suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                keys = list(z.keys())
                if "points" in keys:
                    arr = z["points"]
                elif len(keys) == 1:
                    arr = z[keys[0]]
                else:
                    raise _bad(path, f"no 'points' array among {keys}")
        else:
            rows = [r.split() for r in path.read_text(encoding="utf-8", errors="replace").splitlines()
                    if r.strip() and not r.lstrip().startswith("#")]
            if any(len(r) < 3 for r in rows):
                raise _bad(path, "a line has fewer than 3 columns")
            arr = np.array([[float(v) for v in r[:3]] for r in rows], dtype=np.float64).reshape(-1, 3)
    except DataError:
        raise
    except (ValueError, OSError, EOFError) as err:
        raise _bad(path, f"cannot parse it ({' '.join(str(err).split())[:120]})") from err
    if not np.issubdtype(np.asarray(arr).dtype, np.number) or np.issubdtype(np.asarray(arr).dtype, np.complexfloating):
        raise _bad(path, f"non-numeric array of dtype {np.asarray(arr).dtype}")
    return _validated(np.asarray(arr), path)


# ---------------------------------------------------------------------------------------------- sampling
def sample_mesh(mesh: Any, n: int, seed: int | np.random.Generator, *, dtype: Any = np.float32) -> np.ndarray:
    """n points (n, 3) of ``dtype`` drawn uniformly on the surface of a ``trimesh.Trimesh``: faces chosen with
    probability proportional to their area, then a uniform point in the triangle. Raises DataError for a mesh
    without area.

    The project's one area-weighted surface sampler. ``seed``: an int (a private ``numpy.random.Generator``
    made from it; no global RNG) or a Generator to draw from (and advance), so
    ``sample_mesh(m, n, s)`` equals ``sample_mesh(m, n, np.random.default_rng(s))``. The points are computed in
    float64 and rounded to ``dtype`` at the end: the dataset loaders keep float32 (through
    :func:`pdmcli.data.meshes.sample_surface`), the synthetic-data writers ask for float64."""
    if n < 1:
        raise ValueError(f"sample_mesh: n must be >= 1, got {n}")
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise DataError("mesh: it has no triangle faces; check the mesh file (it may be a point cloud or empty)")
    tri = vertices[faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        raise DataError("mesh: its faces have no area (degenerate or non-finite); check the mesh file")
    rng = np.random.default_rng(seed)  # a Generator passes through unchanged
    face = rng.choice(len(faces), size=n, p=area / total)
    r1, r2 = rng.random(n), rng.random(n)
    # Uniform barycentric sample: fold the unit square onto the triangle.
    flip = r1 + r2 > 1.0
    r1, r2 = np.where(flip, 1.0 - r1, r1), np.where(flip, 1.0 - r2, r2)
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    pts = a + r1[:, None] * (b - a) + r2[:, None] * (c - a)
    return pts.astype(dtype, copy=False)


def random_rotation(generator: torch.Generator | None = None, *, batch_size: int | None = None,
                    dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Rotation matrices drawn uniformly from SO(3) (unit quaternion from four normals).

    Returns (3, 3), or (batch_size, 3, 3) when batch_size is given; det = +1. Deterministic for a generator."""
    n = 1 if batch_size is None else int(batch_size)
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=1).reshape(n, 3, 3).to(dtype)
    return R[0] if batch_size is None else R

