"""Any folder of meshes as a dataset, plus the mesh reading / sampling every loader uses.

Layout: ``ROOT/**/<name>.{obj,ply,glb,gltf,off,stl}`` (recursive, case-insensitive suffix). Each mesh is one
object; its category is the name of the folder it is in directly below ROOT (``ROOT/chair/a.obj`` and
``ROOT/chair/x/model.obj`` -> ``chair``, so a ShapeNetCore.v1 folder gives its synsets; a mesh directly in
``ROOT`` takes ROOT's own name). ``categories`` filters by those names, except that a single given category that
matches no folder labels *every* mesh with it (a flat folder of chairs: ``--categories chair``).

Each mesh is first turned so that its up axis points up, +y (``data.up_axis``: ``+y`` by default, the ShapeNet
and glTF convention; ``+z`` / ``z`` for z-up collections, ``-y``, ``-z``, ``+x``, ``-x``; :func:`up_rotation`, a
proper rotation, so nothing is mirrored), then centred on its bounding box and scaled to a unit bounding-box
diagonal (the ShapeNet v1 convention the R2N2 cameras were designed for), rendered with the synthetic renderer
(:func:`pdmcli.data.synth.render.render_mesh`) from R2N2-style cameras drawn per (mesh, view) from the seed:
azimuth uniform in [0, 360), elevation uniform in [25, 30] degrees, distance ratio uniform in [0.65, 0.95]
(the ranges of the R2N2 metadata). Ground truth: ``num_points`` surface samples, normalised per shape (mean and
scalar std, as Pix3D). Split: per category, in sorted path order, the first 80 % train.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DataError, option
from ..geometry.cameras import camera_from_r2n2
from .config import DataConfig
from .records import EntryRef, Geometry, LoaderIndex, ObjectRef, Skip, View, check_points, point_stats, seed_for
from .splits import safe_name, split_head_tail
from ..geometry.pointcloud import FLOAT32_MAX, sample_mesh

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".off", ".stl")
#: R2N2-style camera ranges (degrees, degrees, distance ratio).
ELEVATION_RANGE = (25.0, 30.0)
DISTANCE_RATIO_RANGE = (0.65, 0.95)


# ----------------------------------------------------------------------------------- shared mesh helpers
def load_mesh(path: Path, source: str):
    """Read a triangle mesh with trimesh (scenes are merged). DataError for an unreadable file, a mesh without
    faces (e.g. a PLY point cloud), or non-finite vertices."""
    import trimesh

    if not path.is_file():
        raise DataError(f"mesh {source}: file not found")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for corrupt files
        raise DataError(f"mesh {source}: cannot be read ({type(err).__name__}: {err})") from None
    if not isinstance(mesh, trimesh.Trimesh):
        raise DataError(f"mesh {source}: has no faces (read as {type(mesh).__name__})")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise DataError(f"mesh {source}: has no faces")
    if not np.isfinite(np.asarray(mesh.vertices)).all():
        raise DataError(f"mesh {source}: vertices contain NaN or inf")
    largest = float(np.abs(np.asarray(mesh.vertices, dtype=np.float64)).max())
    if largest > FLOAT32_MAX:   # its areas and a float32 copy would overflow
        raise DataError(f"mesh {source}: coordinates up to {largest:.3g} overflow float32 (at most "
                        f"{FLOAT32_MAX:.3g}); rescale the mesh (e.g. to metres) and save it again")
    if float(np.asarray(mesh.area_faces).sum()) <= 0.0:
        raise DataError(f"mesh {source}: all faces have zero area")
    return mesh


def sample_surface(mesh, n: int, seed: int) -> np.ndarray:
    """n points (n, 3) float64 uniformly on the surface (area-weighted), seeded
    (:func:`pdmcli.geometry.pointcloud.sample_mesh`)."""

    return np.asarray(sample_mesh(mesh, int(n), int(seed)), dtype=np.float64)


def up_rotation(up_axis: str) -> np.ndarray:
    """The rotation (3, 3) that turns a mesh whose up axis is ``up_axis`` (``"+y"``, ``"-z"``, ...) into y-up:
    ``v' = R v`` maps the up axis to +y by a quarter or half turn (det +1). ``+y``: the identity."""
    turns = {
        "+y": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        "-y": [[1, 0, 0], [0, -1, 0], [0, 0, -1]],    # half a turn about x
        "+z": [[1, 0, 0], [0, 0, 1], [0, -1, 0]],     # a quarter turn about x: z -> y, y -> -z
        "-z": [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
        "+x": [[0, -1, 0], [1, 0, 0], [0, 0, 1]],     # a quarter turn about z: x -> y, y -> -x
        "-x": [[0, 1, 0], [-1, 0, 0], [0, 0, 1]],
    }
    if up_axis not in turns:
        raise ValueError(f"up_rotation: up_axis must be one of {sorted(turns)}, got {up_axis!r}")
    return np.asarray(turns[up_axis], dtype=np.float64)


def unit_box_transform(vertices: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre (3,), scale) that map vertices to a bbox centred at 0 with unit diagonal: v' = (v - c) / s."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if diag <= 1e-12:
        raise ValueError("mesh has zero extent")
    return (lo + hi) / 2.0, diag


# ----------------------------------------------------------------------------------- the meshes loader
def _find_meshes(root: Path) -> list[Path]:
    return sorted((p for p in root.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file()),
                  key=lambda p: p.relative_to(root).as_posix())


def build_index(root: Path, cfg: DataConfig) -> LoaderIndex:
    if not root.is_dir():
        raise DataError(f"dataset root {root}: not a folder; {option('dataset')} meshes expects a folder of "
                        f"{'/'.join(s.lstrip('.') for s in MESH_SUFFIXES)} files")
    found = _find_meshes(root)
    if not found:
        raise DataError(f"no meshes under {root}; {option('dataset')} meshes expects ROOT/**/*.obj (or .ply, .glb, "
                        ".off, .stl) files")
    root_r = root.resolve()
    skipped: list[Skip] = []
    by_cat: dict[str, list[tuple[str, Path]]] = {}
    for p in found:
        rel = p.relative_to(root).as_posix()
        if root_r not in p.resolve().parents:  # a symlink pointing out of the root
            skipped.append(Skip(rel, "", "path leaves the dataset root"))
            continue
        parts = Path(rel).parts
        cat = parts[0] if len(parts) > 1 else root_r.name
        by_cat.setdefault(cat, []).append((rel, p))
    wanted = list(cfg.categories)
    if len(wanted) == 1 and wanted[0] not in by_cat:
        by_cat = {wanted[0]: sorted((x for v in by_cat.values() for x in v), key=lambda x: x[0])}
    elif wanted:
        missing = [c for c in wanted if c not in by_cat]
        if missing:
            raise DataError(f"categories {missing} not found under {root} (found: {sorted(by_cat)}); the category "
                            "of a mesh is the name of its folder directly below the root")
        by_cat = {c: by_cat[c] for c in wanted}
    categories = wanted if wanted else sorted(by_cat)
    objects: list[ObjectRef] = []
    entries: list[EntryRef] = []
    for cat in categories:
        items = by_cat[cat]
        train, test = split_head_tail(items, cfg.train_fraction)
        for split, members in (("train", train), ("test", test)):
            n_views = 1 if cfg.views_of(split) == "first" else cfg.mesh_views
            for rank, (rel, _) in enumerate(members):
                key = safe_name(Path(rel).with_suffix("").as_posix() + "_" + Path(rel).suffix.lstrip("."))
                objects.append(ObjectRef(key, cat, rel, {"path": rel}))
                for view in range(n_views):
                    entries.append(EntryRef(f"{key}_{view:02d}", cat, split, rank, key, rel, view,
                                            {"path": rel}))
    notes = {"cameras": {"azimuth_deg": [0.0, 360.0], "elevation_deg": list(ELEVATION_RANGE),
                         "distance_ratio": list(DISTANCE_RATIO_RANGE)},
             "up_axis": cfg.up_axis,
             "mesh_frame": f"turned so that the files' {cfg.up_axis} axis points up (+y), then bounding box "
                           "centred at 0, unit diagonal"}
    return LoaderIndex("meshes", categories, objects, entries, skipped, "shape", notes)


def _normalised_mesh(root: Path, rel: str, up_axis: str = "+y"):
    """The mesh ``root/rel`` turned y-up (:func:`up_rotation`), centred on its bounding box, unit diagonal:
    the one frame both its render and its ground-truth cloud are made in."""
    mesh = load_mesh(root / rel, rel)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    if up_axis != "+y":
        vertices = vertices @ up_rotation(up_axis).T
    centre, scale = unit_box_transform(vertices)
    mesh.vertices = (vertices - centre) / scale
    return mesh


def load_geometry(obj: ObjectRef, root: Path, cfg: DataConfig) -> Geometry:
    mesh = _normalised_mesh(root, obj.info["path"], cfg.up_axis)
    pts = check_points(sample_surface(mesh, cfg.num_points, seed_for(cfg.seed, "points", obj.key)), obj.source)
    n, s, q = point_stats(pts)
    return Geometry(pts, n, s, q, np.eye(3))


def view_camera(key: str, view: int, seed: int, image_size: int):
    """The seeded R2N2-style camera of view ``view`` of mesh ``key``: (Camera, (azimuth, elevation, ratio))."""
    import torch

    rng = np.random.default_rng(seed_for(seed, "camera", key, view))
    az = float(rng.uniform(0.0, 360.0))
    el = float(rng.uniform(*ELEVATION_RANGE))
    ratio = float(rng.uniform(*DISTANCE_RATIO_RANGE))
    return camera_from_r2n2(az, el, ratio, image_size=image_size, dtype=torch.float64), (az, el, ratio)


def _ensure_face_colors(mesh) -> None:
    """The renderer reads ``mesh.visual.face_colors``: textured meshes take their material's main colour,
    uncoloured ones a neutral grey (trimesh's default grey is very dark once shaded)."""
    kind = getattr(mesh.visual, "kind", None)
    if kind == "texture":
        try:
            mesh.visual = mesh.visual.to_color()
            kind = mesh.visual.kind
        except Exception:  # a material trimesh cannot flatten: fall back to grey
            kind = None
    if kind is None:
        import trimesh

        mesh.visual = trimesh.visual.ColorVisuals(
            mesh, face_colors=np.tile(np.array([[180, 180, 180, 255]], np.uint8), (len(mesh.faces), 1)))


def load_view(entry: EntryRef, root: Path, cfg: DataConfig) -> View:
    from .synth.render import render_mesh

    mesh = _normalised_mesh(root, entry.info["path"], cfg.up_axis)
    _ensure_face_colors(mesh)
    cam, _ = view_camera(entry.object_key, entry.view, cfg.seed, cfg.image_size)
    out = render_mesh(mesh, cam)
    rgba = np.asarray(out.rgba)
    mask = (rgba[..., 3] > 0).astype(np.uint8)  # any coverage, as the R2N2 loader
    if not mask.any():
        raise DataError(f"mesh {entry.source_id}: view {entry.view} renders empty (the mesh is not in view)")
    return View(np.ascontiguousarray(rgba[..., :3]), mask, cam.R[0].numpy(), cam.T[0].numpy(), cam.K[0].numpy())
