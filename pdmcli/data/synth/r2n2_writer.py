"""Write synthetic objects in the on-disk layouts of ShapeNet-R2N2, ShapeNetCore v1 and PC15k.

Layout under the dataset root (the same names as the real downloads, so the real loaders read it)::

    ShapeNetRendering/<synset>/<id>/rendering/00.png .. NN.png   137x137 RGBA, transparent background
    ShapeNetRendering/<synset>/<id>/rendering/renderings.txt      one PNG file name per line
    ShapeNetRendering/<synset>/<id>/rendering/rendering_metadata.txt
                                        one line per view: azimuth elevation 0 distance_ratio 25
    ShapeNetCore.v1/<synset>/<id>/model.obj                       the mesh, ShapeNet v1 frame (y up, front +x)
    ShapeNetCore.v2.PC15k/<synset>/<train|test>/<id>.npy          (15000, 3) float32, ShapeNet v2 frame
    splits/r2n2_split.json          {synset: {"train": [ids], "test": [ids]}}
    ShapeNet.json                   the taxonomy file the reference reads: {synset: {"id", "name"}}

Split rule (the reference's ``category_model_id_pair``): per synset, the object ids sorted, the first
``int(0.8 n)`` train and the rest test. The reference lists the model folders and applies the same rule, so
the split file and a directory listing agree. PC15k's ``val`` folder is not used (the reference never reads it).

``layout="reference"`` writes the layout of the real downloads instead, with their quirks (:func:`reference_plan`)::

    ShapeNetCore.R2N2/ShapeNetRendering/...              the renders, as above
    ShapeNetCore.R2N2/R2N2_split.json                    {"train": {synset: {id: [views]}}, "val": ..., "test": ...}
    ShapeNetCore.R2N2/pc_dict_v2.json                    {split: {synset: {id: "train" | "val" | "test"}}}
    ShapeNetCore.R2N2/ShapeNetCore.v1/<synset>/<id>/model.obj                      every other object, and
    ShapeNetCore.R2N2/ShapeNetCore.v2/<synset>/<id>/models/model_normalized.obj    the others (v2 axes)
    ShapeNetCore.v2.PC15k/<synset>/<train|val|test>/<id>.npy                       beside ShapeNetCore.R2N2/

Cameras: each view's azimuth is uniform in [0, 360), elevation in [25, 30] deg and distance ratio in
[0.65, 0.95] (the ranges of the R2N2 renders). The image is rendered with
:func:`pdmcli.geometry.cameras.camera_from_r2n2` applied to the numbers *as written* in the metadata file, so a
loader that parses the file reproduces the render's camera exactly.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np

from ... import atomic

PC15K_DIR = "ShapeNetCore.v2.PC15k"
#: The folder the reference's layout puts the renders, the split and pc_dict_v2.json in (PC15k beside it).
R2N2_DIR = "ShapeNetCore.R2N2"
#: Size of the R2N2 renders.
R2N2_IMAGE_SIZE = 137
#: Views per object in R2N2.
R2N2_VIEWS = 24
#: Points per PC15k cloud.
PC15K_POINTS = 15000
AZIMUTH_RANGE = (0.0, 360.0)
ELEVATION_RANGE = (25.0, 30.0)
DISTANCE_RATIO_RANGE = (0.65, 0.95)
FIELD_OF_VIEW = 25
TRAIN_FRACTION = 0.8


def object_id(seed: int, category: str, index: int) -> str:
    """A ShapeNet-like 32-hex-digit model id, a pure function of (seed, category, index)."""
    return hashlib.md5(f"pdm-synth/{seed}/{category}/{index}".encode()).hexdigest()


def v1_to_v2(points: np.ndarray) -> np.ndarray:
    """ShapeNet v1 -> v2 axes: the inverse of the reference's v2 -> v1 map ``(x, y, z) -> (-z, y, -x)``.

    That map is its own inverse, so this is ``(x, y, z) -> (-z, y, -x)`` too. points: (N, 3) -> (N, 3).
    """
    points = np.asarray(points)
    return np.stack([-points[:, 2], points[:, 1], -points[:, 0]], axis=1)


def sample_views(rng: np.random.Generator, views: int) -> np.ndarray:
    """R2N2 metadata rows (views, 5): azimuth, elevation, in-plane rotation 0, distance ratio, fov 25."""
    rows = np.zeros((views, 5))
    # One view after the other, so the first k views do not depend on how many are drawn: an object's view 00
    # is the same photo in a 1-view and a 24-view set (a model trained on many views scores on the same test
    # photos as one trained on one).
    for k in range(views):
        rows[k, 0] = rng.uniform(*AZIMUTH_RANGE)
        rows[k, 1] = rng.uniform(*ELEVATION_RANGE)
        rows[k, 3] = rng.uniform(*DISTANCE_RATIO_RANGE)
    rows[:, 4] = FIELD_OF_VIEW
    return rows


def format_metadata(rows: np.ndarray) -> str:
    """``rendering_metadata.txt`` text: one ``az el 0 ratio 25`` line per view (as in R2N2's files)."""
    return "".join(f"{az:.9g} {el:.9g} 0 {ratio:.9g} {FIELD_OF_VIEW}\n" for az, el, _, ratio, _ in rows)


def parse_metadata(text: str) -> np.ndarray:
    """Inverse of :func:`format_metadata`: (views, 5) float64."""
    return np.array([[float(v) for v in line.split()] for line in text.splitlines() if line.strip()])


def png_bytes(image: np.ndarray) -> bytes:
    """Encode an (H, W), (H, W, 3) or (H, W, 4) uint8 array as PNG (deterministic bytes)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    return buf.getvalue()


def npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def obj_text(mesh) -> str:
    """The mesh as OBJ text, geometry only (vertices and faces)."""
    import trimesh

    return trimesh.exchange.obj.export_obj(mesh, include_normals=False, include_color=False,
                                           include_texture=False, write_texture=False, header=None)


def render_views(mesh, rows: np.ndarray, image_size: int = R2N2_IMAGE_SIZE, supersample: int = 2) -> list:
    """Render one :class:`~pdmcli.data.synth.render.Render` per metadata row (transparent background)."""
    import torch

    from ...geometry.cameras import camera_from_r2n2
    from .render import render_mesh
    from .shapes import surface_texture

    texture = surface_texture(mesh)
    out = []
    for az, el, _, ratio, _ in rows:
        cam = camera_from_r2n2(float(az), float(el), float(ratio), image_size=image_size, dtype=torch.float64)
        out.append(render_mesh(mesh, cam, supersample=supersample, texture=texture))
    return out


def paths(root: Path, synset: str, oid: str, split: str, *, pc15k: Path | None = None,
          mesh_v2: bool = False) -> dict[str, Path]:
    """Where the files of one object go. split: the PC15k subfolder of its cloud. pc15k: the PC15k folder
    (default ROOT/ShapeNetCore.v2.PC15k). mesh_v2: the mesh in the ShapeNetCore v2 layout (and axes)."""
    rendering = root / "ShapeNetRendering" / synset / oid / "rendering"
    return {
        "rendering": rendering,
        "renderings_txt": rendering / "renderings.txt",
        "metadata_txt": rendering / "rendering_metadata.txt",
        "obj": (root / "ShapeNetCore.v2" / synset / oid / "models" / "model_normalized.obj" if mesh_v2 else
                root / "ShapeNetCore.v1" / synset / oid / "model.obj"),
        "pc15k": (pc15k or root / PC15K_DIR) / synset / split / f"{oid}.npy",
    }


def write_object(root: Path, *, category: str, synset: str, oid: str, split: str, mesh,
                 view_rng: np.random.Generator, point_rng: np.random.Generator, views: int,
                 pc15k: Path | None = None, cloud: bool = True, mesh_v2: bool = False) -> dict[str, Any]:
    """Write all files of one object (each atomically). Returns the object's record (for the marker).
    split: the PC15k subfolder of the cloud; cloud=False writes none (a split entry without ground truth);
    pc15k / mesh_v2: see :func:`paths`."""
    from ...geometry.pointcloud import sample_mesh

    p = paths(root, synset, oid, split, pc15k=pc15k, mesh_v2=mesh_v2)
    metadata = format_metadata(sample_views(view_rng, views))
    rows = parse_metadata(metadata)  # render from the numbers as written, not as drawn
    names = [f"{k:02d}.png" for k in range(views)]
    for name, render in zip(names, render_views(mesh, rows)):
        atomic.write_bytes(p["rendering"] / name, png_bytes(render.rgba))
    atomic.write_text(p["renderings_txt"], "".join(n + "\n" for n in names))
    atomic.write_text(p["metadata_txt"], metadata)
    points = v1_to_v2(sample_mesh(mesh, PC15K_POINTS, point_rng, dtype=np.float64))   # from the v1 mesh
    if mesh_v2:
        import trimesh

        # the v2 axes (the loader maps them back with the same map); the map is a mirror, so the faces are
        # turned to keep their outward orientation
        mesh = trimesh.Trimesh(v1_to_v2(np.asarray(mesh.vertices)), np.asarray(mesh.faces)[:, ::-1],
                               process=False)
    atomic.write_text(p["obj"], obj_text(mesh))
    if cloud:
        atomic.write_bytes(p["pc15k"], npy_bytes(points.astype(np.float32)))
    return {"category": category, "synset": synset, "id": oid, "split": split, "views": views,
            "faces": int(len(mesh.faces)), "parts": int(mesh.metadata.get("parts", 0))}


def split_ids(ids: Sequence[str], n_test: int | None = None) -> dict[str, list[str]]:
    """The reference rule: sorted ids, first ``int(0.8 n)`` train, the rest test; with ``n_test``, the last
    ``n_test`` sorted ids test (at least one id stays in train)."""
    ordered = sorted(ids)
    n_train = int(len(ordered) * TRAIN_FRACTION) if n_test is None else max(1, len(ordered) - int(n_test))
    return {"train": ordered[:n_train], "test": ordered[n_train:]}


def write_index(root: Path, ids_by_synset: dict[str, Sequence[str]], names: dict[str, str],
                n_test: int | None = None) -> None:
    """Write ``splits/r2n2_split.json`` and the taxonomy ``ShapeNet.json`` for the given synsets."""
    atomic.write_json(root / "splits" / "r2n2_split.json",
                      {s: split_ids(ids, n_test) for s, ids in sorted(ids_by_synset.items())})
    atomic.write_json(root / "ShapeNet.json", {s: {"id": s, "name": names[s]} for s in sorted(ids_by_synset)})


# ------------------------------------------------------------------------------------------ the downloads' layout
class ReferencePlan(NamedTuple):
    """One category's split as the real downloads have it (:func:`reference_plan`).

    train / test: ids in the split file's order (not sorted); one id is in both. cloud: id -> the PC15k
    subfolder of its cloud, or None (listed, rendered, but without a cloud). mesh_v2: ids whose mesh is in the
    ShapeNetCore v2 layout."""

    train: list[str]
    test: list[str]
    cloud: dict[str, str | None]
    mesh_v2: frozenset[str]


#: Every this-many-th object (by index) of the reference layout has no cloud, as some R2N2 ids lack one in PC15k.
NO_CLOUD_EVERY = 7


def reference_plan(ids: Sequence[str], rng: np.random.Generator, n_test: int | None = None) -> ReferencePlan:
    """The quirks of the real R2N2 split and PC15k, on the ids of one category (in index order): the ids in a
    seeded order (the published split is not sorted), the first ``int(0.8 n)`` (or all but ``n_test``) train
    and the rest test; the first test id with a cloud listed in the middle of the train list too (the published split has
    one such id in seven categories); every ``NO_CLOUD_EVERY``-th id without a cloud (index 3, 10, ...); each
    cloud in a train / val / test subfolder drawn independently of the split (as ``pc_dict_v2.json`` has them);
    every other id's mesh in the v2 layout."""
    ids = list(ids)
    order = [ids[i] for i in rng.permutation(len(ids))]
    n_train = int(len(order) * TRAIN_FRACTION) if n_test is None else max(1, len(order) - int(n_test))
    train, test = order[:n_train], order[n_train:]
    subs = rng.choice(["train", "val", "test"], size=len(ids), p=[0.7, 0.1, 0.2])
    cloud = {oid: (None if i % NO_CLOUD_EVERY == 3 else str(subs[i])) for i, oid in enumerate(ids)}
    both = next((oid for oid in test if cloud[oid] is not None), None)
    if both is not None and len(train) >= 2:
        train.insert(len(train) // 2, both)
    return ReferencePlan(train, test, cloud, frozenset(ids[1::2]))


def write_reference_index(r2n2_root: Path, plans: dict[str, ReferencePlan], names: dict[str, str],
                          views: int) -> None:
    """``R2N2_split.json`` and ``pc_dict_v2.json`` (the reference's shapes, in the plans' order) and the
    taxonomy ``ShapeNet.json`` under the R2N2 folder."""
    listed = list(range(views))
    atomic.write_json(r2n2_root / "R2N2_split.json", {
        part: {syn: {oid: listed for oid in getattr(plan, part)} for syn, plan in plans.items()} if part != "val"
        else {syn: {} for syn in plans} for part in ("train", "val", "test")})
    atomic.write_json(r2n2_root / "pc_dict_v2.json", {
        part: {syn: {oid: plan.cloud[oid] for oid in getattr(plan, part) if plan.cloud[oid] is not None}
               for syn, plan in plans.items()} for part in ("train", "test")})
    atomic.write_json(r2n2_root / "ShapeNet.json", {s: {"id": s, "name": names[s]} for s in sorted(plans)})
