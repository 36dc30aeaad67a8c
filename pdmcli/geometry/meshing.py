"""From a point cloud to a triangle surface (open3d), and back to points on that surface.

:func:`mesh_from_cloud` meshes a cloud ``points (N, 3)`` by one of three methods:

- ``"poisson"`` (default): screened Poisson reconstruction of an indicator function. It needs oriented normals
  (estimated from ``normal_k`` nearest neighbours, oriented consistently by propagation over the k-NN graph,
  then flipped as a whole so that most point away from the centroid) and returns a closed surface; the parts it
  invents far from the data (the cap that closes an open cloud) are trimmed: every vertex farther than
  ``trim`` x the mean nearest-neighbour spacing from the cloud goes, with its triangles (and, optionally, the
  vertices of lowest Poisson density, ``density_quantile``). A closed cloud comes back watertight: on closed
  surfaces Poisson's vertices stay within a few spacings of the cloud, while the cap it invents to close an open
  one lies far beyond, and the default ``trim = 6`` lies between the two (docs/meshing.md, "Methods and
  defaults").
- ``"ball-pivoting"``: a ball of radii ``radii`` (default 1.5, 3 and 6 spacings) rolled over the oriented points;
  it only connects input points (no smoothing, no invented surface) and leaves holes where the sampling is
  sparser than the largest ball.
- ``"alpha"`` (:data:`DEFAULT_METHOD`): the alpha shape (the boundary of the Delaunay tetrahedra whose
  circumsphere is smaller than ``alpha``), no normals needed; concavities narrower than alpha are filled.
  Default alpha: 2 spacings, the setting that keeps thin parts on reconstructed clouds (chair legs, slats: on the
  demo's chairs its surface scores against the ground truth as well as the cloud itself, where Poisson melts the
  legs; docs/meshing.md, "The defaults on reconstructed clouds"), unless that shape uses fewer than half of the
  points (a smooth, evenly sampled surface: on a sphere it is empty), then the watertight search;
  ``alpha="watertight"``: the smallest of 3, 6, 12, ... spacings (up to the cloud's extent) whose shape is
  watertight (closed, evenly sampled surfaces; on a hazy reconstruction it is a wedge).

All defaults scale with the cloud's mean nearest-neighbour spacing, so the result does not depend on the units
(a cloud scaled by s gives the mesh scaled by s). The Poisson octree depth follows from the same spacing: the
smallest depth whose cells are no larger than one spacing across the cloud's extent (5-9; 5 for 512 points on
a unit sphere, 7 for 4096). docs/meshing.md has the measured times and watertightness.

Bad clouds are :class:`~pdmcli.errors.DataError` (one line, exit 2 in the CLI): not (N, 3), NaN or inf, fewer
than 10 distinct points, all points on a line, or (Poisson, alpha) all points in a plane.

:func:`write_mesh` writes ``.ply`` / ``.obj`` / ``.glb`` atomically (trimesh's exporters);
:func:`sample_mesh_surface` draws seeded area-weighted points on a mesh with the project's one sampler
(:func:`pdmcli.geometry.pointcloud.sample_mesh`), e.g. to score a mesh against a ground-truth cloud.

open3d and trimesh are imported inside the functions (no work at import time); open3d's log is set to errors only.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import DataError, UserError, option
from ..atomic import write_bytes

__all__ = ["METHODS", "DEFAULT_METHOD", "WATERTIGHT", "MESH_SUFFIXES", "MIN_POINTS", "MeshResult", "mesh_from_cloud", "mean_spacing",
           "poisson_depth", "write_mesh", "sample_mesh_surface"]

METHODS = ("poisson", "ball-pivoting", "alpha")
#: What ``pdm mesh`` and ``pdm reconstruct --mesh`` use without ``--method`` (measured: docs/meshing.md).
DEFAULT_METHOD = "alpha"
#: ``alpha="watertight"``: search the smallest watertight alpha instead of the fixed default.
WATERTIGHT = "watertight"
MESH_SUFFIXES = (".ply", ".obj", ".glb")
MIN_POINTS = 10
#: Default parameters, in units of the mean nearest-neighbour spacing (see the module docstring).
TRIM_SPACINGS = 6.0
BALL_SPACINGS = (1.5, 3.0, 6.0)
ALPHA_SPACINGS = 2.0
ALPHA_SEARCH_START = 3.0   # the watertight search: 3h, 6h, 12h, ...
MIN_COVERED = 0.5          # the default alpha falls back to the search when its shape uses fewer of the points
NORMAL_K = 30          # neighbours for the normal of each point (PCA of the neighbourhood)
ORIENT_K = 15          # neighbours of the graph the orientation propagates over
DEPTH_RANGE = (5, 9)
# A singular value of the centred cloud below this fraction of the largest means the cloud is flat along it.
_FLAT = 1e-6


@dataclass
class MeshResult:
    """A triangle mesh made from a cloud.

    vertices: (V, 3) float64; faces: (F, 3) int64 indices into vertices, counter-clockwise seen from outside
    (Poisson; the other methods follow the normals). ``watertight``: every edge is shared by exactly two faces.
    ``spacing``: the cloud's mean nearest-neighbour distance; ``params``: the parameters actually used (depth,
    radii, alpha, trim, normal_k, ...); ``trimmed``: Poisson vertices removed by trimming; ``seconds``: wall time."""

    vertices: np.ndarray
    faces: np.ndarray
    method: str
    watertight: bool
    n_points: int
    spacing: float
    params: dict[str, Any] = field(default_factory=dict)
    trimmed: int = 0
    seconds: float = 0.0

    def to_trimesh(self):
        """The mesh as a ``trimesh.Trimesh`` (no processing: the same vertices and faces)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @property
    def area(self) -> float:
        tri = self.vertices[self.faces]
        return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


# ----------------------------------------------------------------------------------------------- checks
def _checked(points: Any) -> np.ndarray:
    """points as a (N, 3) float64 array, or a one-line DataError naming what makes the cloud unmeshable."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataError(f"cloud: expected (N, 3) xyz points, got an array of shape {pts.shape}; pass x, y, z "
                        "columns only")
    if not np.isfinite(pts).all():
        bad = int((~np.isfinite(pts)).any(axis=1).sum())
        raise DataError(f"cloud: {bad} of {len(pts)} points have NaN or infinite coordinates; drop them before "
                        "meshing")
    distinct = len(np.unique(pts, axis=0)) if len(pts) else 0
    if distinct < MIN_POINTS:
        raise DataError(f"cloud: {distinct} distinct points, a surface needs at least {MIN_POINTS}; pass a denser "
                        "cloud")
    return pts


def _unit_frame(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(unit, offset, scale)``: the cloud in the frame it is meshed in, ``pts = unit * scale + offset``.
    ``scale`` is the power of two nearest the largest extent (a power of two changes no rounding, so a cloud
    of ordinary size meshes exactly as it would unscaled) and ``offset`` is zero unless the cloud lies
    farther from the origin than a million times its size (then its bounding-box centre). Every default is
    relative to the spacing, so the mesh does not change; what changes is that no size overflows open3d (its
    Poisson octree fails on coordinates beyond about 1e15). DataError when the extent is not a finite number
    or the points collapse in that frame (spread over more orders of magnitude than float64 keeps apart)."""
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        extent = float((hi - lo).max())
        centre = (lo + hi) / 2.0
    if not (np.isfinite(extent) and extent > 0 and np.isfinite(centre).all()):
        raise DataError(f"cloud: coordinates up to {float(np.abs(pts).max()):.3g} are too large to mesh (their "
                        "extent is not a finite number); rescale the cloud")
    scale = float(2.0 ** round(math.log2(extent)))
    offset = centre if float(np.abs(centre).max()) > 1e6 * extent else np.zeros(3)
    unit = (pts - offset) / scale
    if len(np.unique(unit, axis=0)) < MIN_POINTS:
        raise DataError(f"cloud: its points are too far apart to mesh (extent {extent:.3g}, most of them one "
                        "point at that scale); drop the far outliers or rescale the cloud")
    return unit, offset, scale


def _flatness(pts: np.ndarray) -> tuple[bool, bool]:
    """(collinear, planar) from the singular values of the centred cloud (planar includes collinear)."""
    s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    return bool(s[1] <= _FLAT * s[0]), bool(s[2] <= _FLAT * s[0])


def mean_spacing(points: np.ndarray) -> float:
    """Mean distance from each point of ``points (N, 3)`` to its nearest other point (duplicates skipped)."""
    from scipy.spatial import cKDTree

    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    d, _ = cKDTree(pts).query(pts, k=2)
    return float(d[:, 1].mean())


def poisson_depth(points: np.ndarray, spacing: float | None = None) -> int:
    """The Poisson octree depth for ``points (N, 3)``: the smallest whose cells (the cloud's largest extent x
    1.1, open3d's default box scale, over 2^depth) are at most one mean spacing wide, clipped to 5-9."""
    spacing = mean_spacing(points) if spacing is None else spacing
    extent = float(np.ptp(np.asarray(points, dtype=np.float64), axis=0).max()) * 1.1
    depth = math.ceil(math.log2(max(extent / spacing, 1.0)))
    return int(min(max(depth, DEPTH_RANGE[0]), DEPTH_RANGE[1]))


# ----------------------------------------------------------------------------------------------- meshing
def _o3d():
    """open3d, imported; UserError (one line) when it is missing or installed but cannot load."""
    try:
        import open3d as o3d
    except ImportError as err:  # an optional dependency (the `open3d` extra)
        if ".so" not in str(err):
            raise UserError("meshing needs open3d, which is not installed; pip install 'pdm-recon[open3d]' "
                            "(or open3d)") from None
        # Installed, but a system library it links to is missing.
        lib = str(err).split(":")[0]
        fix = ("install Debian's libusb-1.0-0 (apt-get install libusb-1.0-0)" if "libusb" in lib
               else "install the system library it names, or reinstall open3d")
        raise UserError(f"meshing needs open3d, which is installed but cannot load ({lib[:80]}); {fix}") from None

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def check_mesher() -> None:
    """UserError (one line) unless open3d loads: commands that mesh call it before any work."""
    _o3d()


def _oriented_cloud(o3d, pts: np.ndarray, normal_k: int):
    """An open3d cloud with unit normals, consistently oriented and pointing outwards on the whole."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    k = max(3, min(int(normal_k), len(pts) - 1))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=k))
    try:
        # Propagates one orientation over the k-NN graph (Hoppe et al. 1992): consistent on non-convex shapes.
        pcd.orient_normals_consistent_tangent_plane(max(3, min(ORIENT_K, len(pts) - 1)))
    except RuntimeError:
        # A graph open3d cannot walk (e.g. disconnected pieces): point every normal away from the centroid,
        # which is right for star-shaped clouds.
        pcd.orient_normals_towards_camera_location(pts.mean(axis=0))
        pcd.normals = o3d.utility.Vector3dVector(-np.asarray(pcd.normals))
    normals = np.asarray(pcd.normals)
    # Propagation fixes the orientation up to one global sign: outwards is where most normals leave the centroid.
    if float(((pts - pts.mean(axis=0)) * normals).sum()) < 0:
        pcd.normals = o3d.utility.Vector3dVector(-normals)
    return pcd


def _clean(o3d, mesh):
    mesh.remove_duplicated_vertices()
    mesh.remove_duplicated_triangles()
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    return mesh


def _watertight(faces: np.ndarray) -> bool:
    """Every undirected edge is shared by exactly two faces (the definition trimesh uses)."""
    if len(faces) == 0:
        return False
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return bool((counts == 2).all())


def _alpha_shape(o3d, pts: np.ndarray, alpha: float | str | None, h: float):
    """(mesh, alpha used). ``alpha``: absolute, None for ALPHA_SPACINGS x h, or ``"watertight"``: the smallest of
    3h, 6h, 12h, ... (doubling up to the cloud's extent) whose shape is watertight, else the last tried. Why a
    search for watertightness: the Delaunay tetrahedra of points
    sampled on a surface are slivers whose circumradius is set by the surface's curvature, not by the spacing
    (on a sphere every one has the sphere's radius), so no fixed multiple of h suits a chair (5h) and a cube (20h)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    tetra, pt_map = o3d.geometry.TetraMesh.create_from_point_cloud(pcd)  # once, reused by every alpha
    if alpha != WATERTIGHT:
        a = ALPHA_SPACINGS * h if alpha is None else float(alpha)
        mesh = _clean(o3d, o3d.geometry.TriangleMesh.create_from_point_cloud_alpha_shape(pcd, a, tetra, pt_map))
        # The default's fallback: on a smooth, evenly sampled surface every tetrahedron is a sliver as wide as
        # the curvature (a sphere's: its radius), so 2 h keeps (almost) nothing; then search a closed shape.
        if alpha is not None or len(mesh.vertices) >= MIN_COVERED * len(pts):
            return mesh, a
    limit = float(np.ptp(pts, axis=0).max())
    a = ALPHA_SEARCH_START * h
    while True:
        mesh = _clean(o3d, o3d.geometry.TriangleMesh.create_from_point_cloud_alpha_shape(pcd, a, tetra, pt_map))
        if a >= limit or _watertight(np.asarray(mesh.triangles)):
            return mesh, float(a)
        a = min(2.0 * a, limit)


def mesh_from_cloud(points: Any, method: str = DEFAULT_METHOD, *, depth: int | None = None,
                    trim: float = TRIM_SPACINGS, density_quantile: float = 0.0,
                    radii: Sequence[float] | None = None, alpha: float | str | None = None,
                    normal_k: int = NORMAL_K) -> MeshResult:
    """Mesh a cloud ``points (N, 3)`` (array-like, any units) with ``method`` (see the module docstring).

    Options (None = the default scaled to the cloud's mean spacing h):
      poisson:        depth (octree depth, default :func:`poisson_depth`), trim (drop vertices farther than
                      trim x h from the cloud, default 6; 0 = off), density_quantile (also drop the vertices
                      below this quantile of Poisson density, default 0 = off; cuts holes in closed surfaces).
      ball-pivoting:  radii (absolute ball radii, default (1.5, 3, 6) x h).
      alpha:          alpha (absolute; default 2 h; "watertight": the smallest of 3h, 6h, 12h, ... that is).
      all with normals: normal_k (neighbours per normal, default 30).
    Raises DataError (one line) for an unmeshable cloud or a method that produced no triangles; ValueError for an
    unknown method or an option out of range."""
    if method not in METHODS:
        raise ValueError(f"mesh_from_cloud: method must be one of {METHODS}, got {method!r}")
    if depth is not None and not 1 <= int(depth) <= 12:
        raise ValueError(f"mesh_from_cloud: depth must be in 1..12, got {depth}")
    if trim < 0 or not 0.0 <= density_quantile < 1.0:
        raise ValueError(f"mesh_from_cloud: need trim >= 0 and 0 <= density_quantile < 1, got {trim}, "
                         f"{density_quantile}")
    if radii is not None and (len(radii) == 0 or min(radii) <= 0):
        raise ValueError(f"mesh_from_cloud: radii must be positive, got {list(radii)}")
    if alpha is not None and alpha != WATERTIGHT and not float(alpha) > 0:
        raise ValueError(f"mesh_from_cloud: alpha must be positive or {WATERTIGHT!r}, got {alpha}")
    t0 = time.perf_counter()
    pts, offset, size = _unit_frame(_checked(points))
    if radii is not None:
        radii = [float(r) / size for r in radii]
    if alpha is not None and alpha != WATERTIGHT:
        alpha = float(alpha) / size
    collinear, planar = _flatness(pts)
    if collinear:
        raise DataError(f"cloud: all {len(pts)} points lie on a line, which bounds no surface; pass a 3-D cloud")
    if planar and method != "ball-pivoting":
        raise DataError(f"cloud: all {len(pts)} points lie in a plane, which bounds no volume for {option('method')} "
                        f"{method}; use {option('method')} ball-pivoting for a flat patch")
    o3d = _o3d()
    h = mean_spacing(pts)
    params: dict[str, Any] = {}
    trimmed = 0
    try:
        if method == "alpha":
            mesh, params["alpha"] = _alpha_shape(o3d, pts, alpha, h)
        else:
            params["normal_k"] = int(normal_k)
            pcd = _oriented_cloud(o3d, pts, normal_k)
            if method == "ball-pivoting":
                params["radii"] = [float(r) for r in (radii if radii is not None else [f * h for f in BALL_SPACINGS])]
                mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
                    pcd, o3d.utility.DoubleVector(params["radii"]))
            else:
                params.update(depth=int(depth if depth is not None else poisson_depth(pts, h)), trim=float(trim),
                              density_quantile=float(density_quantile))
                # One thread: the result must not depend on the machine, and at these sizes threads gain little.
                mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
                    pcd, depth=params["depth"], n_threads=1)
                drop = np.zeros(len(mesh.vertices), dtype=bool)
                if trim > 0:
                    from scipy.spatial import cKDTree

                    drop |= cKDTree(pts).query(np.asarray(mesh.vertices))[0] > trim * h
                if density_quantile > 0:
                    dens = np.asarray(dens)
                    drop |= dens < np.quantile(dens, density_quantile)
                trimmed = int(drop.sum())
                if trimmed:
                    mesh.remove_vertices_by_mask(drop)
    except RuntimeError as err:  # open3d reports qhull and octree failures as RuntimeError
        raise DataError(f"cloud: {option('method')} {method} failed ({' '.join(str(err).split())[:160]}); try another "
                        f"{option('method')}") from None
    mesh = _clean(o3d, mesh)
    vertices = np.asarray(mesh.vertices, dtype=np.float64).copy()
    faces = np.asarray(mesh.triangles, dtype=np.int64).copy()
    if len(faces) == 0:
        hint = {"poisson": f"a smaller {option('trim')} or another "
                           f"{option('method')}", "ball-pivoting": f"a larger {option('radius')}",
                "alpha": f"a larger {option('alpha')}"}[method]
        raise DataError(f"cloud: {option('method')} {method} produced no triangles from {len(pts)} points; try {hint}")
    if not np.isfinite(vertices).all():
        raise DataError(f"cloud: {option('method')} {method} produced non-finite vertices; try another "
                        f"{option('method')}")
    # Back from the unit frame: vertices, the spacing and the absolute parameters in the cloud's own units.
    vertices = vertices * size + offset
    h *= size
    if "radii" in params:
        params["radii"] = [r * size for r in params["radii"]]
    if "alpha" in params:
        params["alpha"] *= size
    return MeshResult(vertices, faces, method, _watertight(faces), len(pts), h, params, trimmed,
                      time.perf_counter() - t0)


# ----------------------------------------------------------------------------------------------- I/O
def write_mesh(path: str | os.PathLike, result: MeshResult) -> None:
    """Write ``result`` as ``.ply`` (binary), ``.obj`` or ``.glb`` (by the suffix), atomically. UserError for
    another suffix (checked before anything is written) or an unwritable path."""

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise UserError(f"mesh {path}: unsupported extension {suffix!r}; use one of {', '.join(MESH_SUFFIXES)}")
    data = result.to_trimesh().export(file_type=suffix.lstrip("."))
    write_bytes(path, data.encode("utf-8") if isinstance(data, str) else bytes(data))


def sample_mesh_surface(mesh: Any, n: int, seed: int) -> np.ndarray:
    """n points (n, 3) float64 drawn uniformly (area-weighted, seeded) on ``mesh``: a :class:`MeshResult` or a
    ``trimesh.Trimesh``. The same seed gives the same points: the project's one surface sampler,
    :func:`pdmcli.geometry.pointcloud.sample_mesh` (float32 points, as the dataset loaders keep, widened)."""
    from .pointcloud import sample_mesh

    tri = mesh.to_trimesh() if isinstance(mesh, MeshResult) else mesh
    return np.asarray(sample_mesh(tri, int(n), int(seed)), dtype=np.float64)
