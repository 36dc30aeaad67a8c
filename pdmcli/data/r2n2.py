"""ShapeNet-R2N2 (renderings + ShapeNet ground truth) as read by the reference implementation (docs/design.md §2).

Layout under ROOT::

    ShapeNetRendering/<synset>/<id>/rendering/NN.png              137x137 RGBA, 24 views
    ShapeNetRendering/<synset>/<id>/rendering/renderings.txt      the file names, one per view (optional)
    ShapeNetRendering/<synset>/<id>/rendering/rendering_metadata.txt
        one line per view: azimuth elevation in-plane distance-ratio fov
    ShapeNetCore.v2.PC15k/<synset>/{train,val,test}/<id>.npy      gt_source="pc15k": (15000, 3) v2-axis clouds;
        inside ROOT, or beside it (the reference's layout as downloaded), or at data.pc15k_root
    pc_dict_v2.json                                               optional: the PC15k subfolder of each cloud
    ShapeNetCore.v1/<synset>/<id>/model.obj                       gt_source="mesh" (v1 axes), or
    ShapeNetCore.v2/<synset>/<id>/models/model_normalized.obj     gt_source="mesh" (v2 axes)
    R2N2_split.json or splits/r2n2_split.json                     optional split (or data.split_file)

What the reference does, and this loader with it:

* Split: the R2N2 split JSON ``{"train": {synset: {id: ...}}, "test": {...}}`` in file order (a "val" key is
  ignored, as in the reference; the synset-major ``{synset: {"train": [ids], "test": [ids]}}`` is read too);
  without one, the 80/20 rule per category in sorted id order (floor, as the reference's
  ``category_model_id_pair``) and a warning: it is not the published split. An id listed in train and in test
  is kept in both (each split its own sample, the test copy's uid ``<synset>_<id>_test_NN``), as the reference
  loads it in both datasets. An entry's ``rank`` is its position in the split's list, skipped ids counted,
  ``LoaderIndex.listed`` the list's length: ``Npct`` is then the reference's slice of that list
  (:func:`pdmcli.data.splits.reference_subset_count`).
  Objects without ground truth are skipped (the reference drops ids missing from ``pc_dict_v2.json``, which is
  why its test sets have 1323 / 809 / 707 chairs / airplanes / cars); with that file, each cloud is read from the
  subfolder it names, without it from the first of train / val / test that holds the id.
* Image: view 00 (``views="all"``: every view; ``"train-all"``: every view of a training object), RGB channels resized to 224 bilinearly, alpha *dropped* (not
  composited); the mask is the alpha channel resized the same way, foreground wherever it is > 0 (any
  coverage: thin parts such as chair legs are often under half a pixel wide at 137 px).
* Ground truth: the 15k-point v2 cloud mapped to the v1 axes, ``(x, y, z) -> (-z, y, -x)``; 4096 of its points
  drawn once (seeded, without replacement; the reference also draws once, when it builds the dataset, but with
  replacement: ``data.gt_replacement: true``).
* Normalisation ("split" scope): one mean (3,) and one scalar std per (category, split), computed over the
  *full* 15k-point clouds of every object of that split, the std over all coordinates flattened with ddof 1
  (``torch.std`` on ``points.reshape(-1)``). The reference builds one dataset per (category, split), so the
  test set is normalised by its own statistics; ``norm_stats="train"`` uses the training statistics for both.
  Deviation: the reference's training statistics cover only the Npct subset it loads; ours cover the whole
  training split, so one preprocessed folder serves every subset (the test units, which the metrics use, are
  identical).
* Camera: :func:`pdmcli.geometry.cameras.camera_from_r2n2` of the view's metadata row.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

from ..errors import DataError, option
from ..geometry.cameras import camera_from_r2n2
from ..imaging.images import load_image
from .config import DataConfig
from .meshes import load_mesh, sample_surface
from .records import (EntryRef, Geometry, LoaderIndex, ObjectRef, Skip, View, check_points, choose_points,
                      point_stats, seed_for)
from .splits import split_head_tail

RENDERINGS = "ShapeNetRendering"
PC15K = "ShapeNetCore.v2.PC15k"
PC15K_SUBDIRS = ("train", "val", "test")
#: Split files looked for under ROOT when data.split_file is empty, in this order.
SPLIT_FILES = ("R2N2_split.json", "splits/r2n2_split.json")
#: The reference's list of the PC15k subfolder of each (split, synset, id), looked for beside the split file.
PC_DICT = "pc_dict_v2.json"

#: The 13 R2N2 categories (synset -> name).
SYNSET_TO_NAME = {
    "02691156": "airplane", "02828884": "bench", "02933112": "cabinet", "02958343": "car", "03001627": "chair",
    "03211117": "display", "03636649": "lamp", "03691459": "loudspeaker", "04090263": "rifle",
    "04256520": "sofa", "04379243": "table", "04401088": "telephone", "04530566": "watercraft",
}
NAME_TO_SYNSET = {v: k for k, v in SYNSET_TO_NAME.items()}

#: ShapeNet v2 -> v1 axes, (x, y, z) -> (-z, y, -x), as a matrix acting on column vectors.
V2_TO_V1 = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def category_name(synset: str) -> str:
    return SYNSET_TO_NAME.get(synset, synset)


def _resolve_categories(requested: list[str], present: list[str], root: Path) -> list[str]:
    """Requested names or synsets -> synsets (in the requested order); all present synsets when empty."""
    if not requested:
        return present
    out = []
    for c in requested:
        syn = NAME_TO_SYNSET.get(c, c)
        if syn not in present:
            found = ", ".join(f"{category_name(s)} ({s})" for s in present) or "none"
            raise DataError(f"category {c!r} not found under {root / RENDERINGS}/ (found: {found}); pass one of "
                            f"those to {option('categories')}")
        out.append(syn)
    return out


def _load_split_file(path: Path) -> dict:
    """The split as ``{"train": {synset: ids}, "test": {synset: ids}}`` (file order kept; ``ids`` a dict or a
    list). The reference's ``R2N2_split.json`` has this shape (with a "val" part, ignored as by the reference);
    the synset-major ``{synset: {"train": [ids], "test": [ids]}}`` is read too."""
    split = _read_json(path, "split file", "pass a valid R2N2 split")
    if isinstance(split, dict) and isinstance(split.get("train"), dict) and isinstance(split.get("test"), dict):
        return split
    if isinstance(split, dict) and split and all(isinstance(v, dict) and "train" in v and "test" in v
                                                 for v in split.values()):
        return {part: {syn: v[part] for syn, v in split.items()} for part in ("train", "test")}
    raise DataError(f"split file {path}: expected {{\"train\": {{synset: {{id: ...}}}}, \"test\": ...}} or "
                    "{synset: {\"train\": [ids], \"test\": [ids]}}")


def _read_json(path: Path, what: str, fix: str):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"{what} {path}: cannot be read as JSON ({err}); {fix}") from None


def _load_pc_dict(path: Path) -> dict:
    """``pc_dict_v2.json``: ``{split: {synset: {id: "train" | "val" | "test"}}}``, the PC15k subfolder of each
    cloud the reference reads; an id missing from ``[split][synset]`` has no cloud for that split."""
    pcd = _read_json(path, "cloud list", f"restore the {PC_DICT} of the reference repository")
    if not (isinstance(pcd, dict) and all(isinstance(v, dict) for v in pcd.values())):
        raise DataError(f"cloud list {path}: expected {{split: {{synset: {{id: subfolder}}}}}}; restore the "
                        f"{PC_DICT} of the reference repository")
    return pcd


def _split_ids(section: dict, synset: str) -> list[str]:
    ids = section.get(synset, {})
    return [str(i) for i in (ids.keys() if isinstance(ids, dict) else ids)]


def pc15k_dir(root: Path, cfg: DataConfig) -> Path | None:
    """Where the PC15k clouds are: ``data.pc15k_root`` when set (relative to ROOT), else
    ``ROOT/ShapeNetCore.v2.PC15k``, else the folder of that name beside ROOT (the reference's layout as
    downloaded: ``ShapeNetCore.R2N2/`` and ``ShapeNetCore.v2.PC15k/`` side by side). None when none is there."""
    if cfg.pc15k_root:
        p = root / Path(cfg.pc15k_root).expanduser()
        return p if p.is_dir() else None
    return next((p for p in (root / PC15K, root.parent / PC15K) if p.is_dir()), None)


def _split_source(root: Path, cfg: DataConfig) -> Path | None:
    """The split file to read (None: none, the 80/20 rule); DataError for a ``data.split_file`` not there."""
    if cfg.split_file:
        path = Path(cfg.split_file)
        if not path.is_file():
            raise DataError(f"split file {path}: not found; pass an existing R2N2 split JSON or leave "
                            "data.split_file empty for the 80/20 rule")
        return path
    return next((root / f for f in SPLIT_FILES if (root / f).is_file()), None)


def _shown(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else str(path)


def build_index(root: Path, cfg: DataConfig) -> LoaderIndex:
    renders = root / RENDERINGS
    if not renders.is_dir():
        raise DataError(f"{RENDERINGS}/ not found under {root}; {option('dataset')} r2n2 expects "
                        f"ROOT/{RENDERINGS}/<synset>/<id>/rendering/")
    clouds = pc15k_dir(root, cfg)
    if cfg.gt_source == "pc15k" and clouds is None:
        where = (f"data.pc15k_root={cfg.pc15k_root} (relative to {root})" if cfg.pc15k_root else
                 f"under {root} or beside it ({root.parent / PC15K})")
        raise DataError(f"{PC15K}/ not found {where}; gt_source=pc15k expects {PC15K}/<synset>/"
                        "{train,val,test}/<id>.npy there (set data.pc15k_root, or data.gt_source=mesh)")
    present = sorted(p.name for p in renders.iterdir() if p.is_dir())
    synsets = _resolve_categories(list(cfg.categories), present, root)
    split_path = _split_source(root, cfg)
    split = _load_split_file(split_path) if split_path is not None else None
    pc_path = next((d / PC_DICT for d in dict.fromkeys([root] + ([split_path.parent] if split_path else []))
                    if (d / PC_DICT).is_file()), None)
    pc_dict = _load_pc_dict(pc_path) if pc_path is not None and cfg.gt_source == "pc15k" else None

    objects: dict[str, ObjectRef] = {}
    entries: list[EntryRef] = []
    skipped: list[Skip] = []
    listed: dict[str, int] = {}
    in_both: dict[str, list[str]] = {}
    for syn in synsets:
        name = category_name(syn)
        on_disk = sorted(p.name for p in (renders / syn).iterdir() if p.is_dir())
        if split is not None:
            parts = {"train": _split_ids(split["train"], syn), "test": _split_ids(split["test"], syn)}
        else:
            train, test = split_head_tail(on_disk, cfg.train_fraction)
            parts = {"train": train, "test": test}
        listed[name] = len(parts["train"])
        have = set(on_disk)
        seen: dict[str, str] = {}   # id -> the split it was first listed in
        for split_name, ids in parts.items():
            if pc_dict is None:
                clouds_of = None
            elif split is not None:
                clouds_of = (pc_dict.get(split_name) or {}).get(syn) or {}
            else:   # the 80/20 rule's parts are not pc_dict_v2.json's: an id's cloud is wherever it lists one
                clouds_of = {k: v for part in pc_dict.values() for k, v in ((part or {}).get(syn) or {}).items()}
            listed_here: set[str] = set()
            # rank = the position in the split file's list, skipped ids counted: the reference's Npct slices
            # that list before it drops the ids without a cloud (pdmcli.data.splits.reference_subset_count).
            for rank, oid in enumerate(ids):
                source = f"{RENDERINGS}/{syn}/{oid}"
                if oid in listed_here:
                    skipped.append(Skip(source, name, f"listed twice in the {split_name} split; the first kept"))
                    continue
                listed_here.add(oid)
                if oid not in have:
                    skipped.append(Skip(source, name, "listed in the split file but has no rendering folder"))
                    continue
                cloud = None
                if clouds_of is not None:
                    sub = clouds_of.get(oid)
                    if sub not in PC15K_SUBDIRS:
                        listing = f"{PC_DICT}[{split_name}]" if split is not None else PC_DICT
                        why = (f"not in {listing} (no PC15k cloud; the reference skips it too)"
                               if sub is None else f"{PC_DICT} names the subfolder {str(sub)[:40]!r}, not one of "
                               f"{', '.join(PC15K_SUBDIRS)}")
                        skipped.append(Skip(source, name, why))
                        continue
                    cloud = f"{syn}/{sub}/{oid}.npy"
                key = f"{syn}_{oid}"
                uid_stem = key
                if oid in seen:   # listed in train and in test (the published split has a few): kept in both
                    in_both.setdefault(name, []).append(oid)
                    uid_stem = f"{key}_{split_name}"
                    if objects[key].info.get("cloud") != cloud:
                        key = uid_stem   # its own ground truth when the two splits name different clouds
                rdir = f"{source}/rendering"
                try:
                    views = [0] if cfg.views_of(split_name) == "first" else list(range(len(_view_files(root / rdir, source))))
                except DataError as err:
                    skipped.append(Skip(source, name, str(err)))
                    continue
                seen.setdefault(oid, split_name)
                objects.setdefault(key, ObjectRef(key, name, source, {"synset": syn, "id": oid, "cloud": cloud}))
                for v in views:
                    entries.append(EntryRef(f"{uid_stem}_{v:02d}", name, split_name, rank, key, f"{source}/{v:02d}",
                                            v, {"rendering": rdir}))
    published = split_path is not None
    notes = {"split": _shown(split_path, root) if published else
             f"first {cfg.train_fraction:.0%} of the sorted ids per category (not the published split)",
             "subsets": "Npct: the first int(n x N/100) ids of the split's train list in its order, then those "
                        "with ground truth (the reference's rule)",
             "gt_source": cfg.gt_source, "axes": "ShapeNet v1 (v2 clouds mapped by (x,y,z)->(-z,y,-x))",
             "std_ddof": 1, "norm_stats": cfg.norm_stats}
    if cfg.gt_source == "pc15k":
        notes["pc15k"] = _shown(clouds, root) if clouds.is_relative_to(root) else str(clouds)
        notes["clouds"] = (f"the subfolder {_shown(pc_path, root)} names" if pc_dict is not None else
                           f"the first of {'/'.join(PC15K_SUBDIRS)} holding the id ({PC_DICT} not found)")
    if in_both:
        notes["in_train_and_test"] = {c: sorted(ids) for c, ids in in_both.items()}
    warnings = [] if published else [
        f"no split file under {root} ({' or '.join(SPLIT_FILES)}): not the published split, the 80/20 rule on "
        f"sorted ids is used instead; scores will not compare with the paper's. Put {SPLIT_FILES[0]} and "
        f"{PC_DICT} of the reference code (github.com/NWUzhouwei/PDM or github.com/mlpc-ucsd/BDM, "
        f"experiments/data/ShapeNet/) in {root}"]
    return LoaderIndex("r2n2", [category_name(s) for s in synsets], list(objects.values()), entries, skipped,
                       "split", notes, listed, warnings)


# ----------------------------------------------------------------------------------- ground truth
def _pc15k_path(root: Path, cfg: DataConfig, obj: ObjectRef) -> tuple[Path, str]:
    """(path, name for messages) of the object's cloud: the file ``pc_dict_v2.json`` named (``info["cloud"]``),
    else the first of the train / val / test subfolders that holds it."""
    base = pc15k_dir(root, cfg)
    syn, oid = obj.info["synset"], obj.info["id"]
    if base is None:
        raise DataError(f"{PC15K}/: not found for {syn}/{oid}; set data.pc15k_root")
    named = obj.info.get("cloud")
    for p in ([base / named] if named else [base / syn / sub / f"{oid}.npy" for sub in PC15K_SUBDIRS]):
        if p.is_file():
            return p, f"{PC15K}/{p.relative_to(base).as_posix()}"
    where = named or f"{syn}/*/{oid}.npy"
    raise DataError(f"{PC15K}/{where}: no ground-truth cloud for this object")


def _mesh_path(root: Path, synset: str, oid: str) -> tuple[Path, bool]:
    """(path, is_v2_axes)."""
    v1 = root / "ShapeNetCore.v1" / synset / oid / "model.obj"
    if v1.is_file():
        return v1, False
    v2 = root / "ShapeNetCore.v2" / synset / oid / "models" / "model_normalized.obj"
    if v2.is_file():
        return v2, True
    raise DataError(f"ShapeNetCore.v1/{synset}/{oid}/model.obj (or the v2 model_normalized.obj): no mesh for "
                    "this object")


def load_geometry(obj: ObjectRef, root: Path, cfg: DataConfig) -> Geometry:
    syn, oid = obj.info["synset"], obj.info["id"]
    seed = seed_for(cfg.seed, "points", obj.key)
    if cfg.gt_source == "pc15k":
        path, rel = _pc15k_path(root, cfg, obj)
        try:
            cloud = np.load(path, allow_pickle=False)
        except Exception as err:  # corrupt / truncated / pickled npy
            raise DataError(f"{rel}: cannot be read as a .npy array ({type(err).__name__}: {err})") from None
        cloud = check_points(cloud, rel).astype(np.float64) @ V2_TO_V1.T
        n, s, q = point_stats(cloud)  # statistics over the full cloud, as the reference
        pts = choose_points(cloud, cfg.num_points, seed, replace=cfg.gt_replacement)
    else:
        path, is_v2 = _mesh_path(root, syn, oid)
        rel = path.relative_to(root).as_posix()
        mesh = load_mesh(path, rel)
        pts = sample_surface(mesh, cfg.num_points, seed)
        if is_v2:
            pts = pts @ V2_TO_V1.T
        pts = check_points(pts, rel)
        n, s, q = point_stats(pts)
    return Geometry(pts, n, s, q, np.eye(3))


# ----------------------------------------------------------------------------------- views
def _view_files(rdir: Path, source: str) -> list[str]:
    """File names of the views, from renderings.txt when present, else the NN.png files in the folder."""
    if not rdir.is_dir():
        raise DataError(f"{source}/rendering/: folder not found")
    listing = rdir / "renderings.txt"
    if listing.is_file():
        names = [ln.strip() for ln in listing.read_text(encoding="utf-8", errors="replace").splitlines()
                 if ln.strip()]
    else:
        names = sorted(p.name for p in rdir.glob("[0-9][0-9].png"))
    if not names:
        raise DataError(f"{source}/rendering/: no views (renderings.txt empty and no NN.png files)")
    for name in names:
        # renderings.txt lists file names in this folder; a path ('../x.png', '/x.png') would leave the root.
        if name in (".", "..") or Path(name).name != name or "\\" in name:
            raise DataError(f"{source}/rendering/renderings.txt: {name[:80]!r} is not a file name in this folder "
                            "(path leaves the dataset root); list the view files by name, e.g. 00.png")
    return names


def read_metadata_row(rdir: Path, view: int, source: str) -> tuple[float, float, float]:
    """(azimuth deg, elevation deg, distance ratio) of one view, from rendering_metadata.txt."""
    path = rdir / "rendering_metadata.txt"
    if not path.is_file():
        raise DataError(f"{source}/rendering/rendering_metadata.txt: not found")
    lines = [ln for ln in path.read_text(encoding="utf-8", errors="replace").splitlines() if ln.strip()]
    if view >= len(lines):
        raise DataError(f"{source}/rendering/rendering_metadata.txt: has {len(lines)} rows, view {view} "
                        "has none")
    try:
        vals = [float(v) for v in lines[view].split()]
    except ValueError:
        vals = []
    if len(vals) < 4 or not np.isfinite(vals[:4]).all() or vals[3] <= 0:
        raise DataError(f"{source}/rendering/rendering_metadata.txt: row {view} is not 'azimuth elevation "
                        f"in-plane distance-ratio fov' numbers: {lines[view][:80]!r}")
    return vals[0], vals[1], vals[3]


def _resize(channel: np.ndarray, size: int) -> np.ndarray:
    """One uint8 channel (H, W) resized bilinearly to (size, size), channels resized independently (as the
    reference, which splits RGBA and resizes RGB; Pillow would otherwise premultiply by alpha)."""
    return np.asarray(Image.fromarray(channel, mode="L").resize((size, size), Image.BILINEAR))


def load_view(entry: EntryRef, root: Path, cfg: DataConfig) -> View:
    rdir = root / entry.info["rendering"]
    source = entry.source_id.rsplit("/", 1)[0]
    names = _view_files(rdir, source)
    if entry.view >= len(names):
        raise DataError(f"{source}/rendering/: view {entry.view} not listed in renderings.txt")
    rgba = load_image(rdir / names[entry.view], mode="RGBA")
    alpha = rgba[..., 3]
    if alpha.min() == 255:
        raise DataError(f"{source}/rendering/{names[entry.view]}: no transparent background (alpha is all "
                        "opaque); R2N2 renderings are RGBA with the object's silhouette in alpha")
    S = cfg.image_size
    image = np.stack([_resize(np.ascontiguousarray(rgba[..., c]), S) for c in range(3)], axis=-1)
    mask = (_resize(np.ascontiguousarray(alpha), S) > 0).astype(np.uint8)  # any coverage
    if not mask.any():
        raise DataError(f"{source}/rendering/{names[entry.view]}: empty silhouette (alpha is 0 everywhere)")
    az, el, ratio = read_metadata_row(rdir, entry.view, source)
    import torch

    cam = camera_from_r2n2(az, el, ratio, image_size=S, dtype=torch.float64)
    return View(image, mask, cam.R[0].numpy(), cam.T[0].numpy(), cam.K[0].numpy())
