"""Pix3D (photos of real objects with aligned CAD models) as read by the reference implementation (docs/design.md §2).

Layout: ``ROOT/pix3d.json`` (a list of entries) and the files its entries name, relative to ROOT
(``img/<cat>/NNNN.jpg``, ``mask/<cat>/NNNN.png``, ``model/<cat>/<name>/model.obj``). Fields used: img, mask,
model, category, bbox [x0, y0, x1, y1], img_size [w, h], rot_mat, trans_mat, focal_length (mm on a 32 mm
sensor), truncated, occluded.

* Split: per category, in json order, the first ``floor(0.8 n)`` entries train, the rest test (reference test
  sizes: chair 768, sofa 390, table 374); ``Npct`` = the first ``int(n_train x N/100)`` training entries in
  json order, as the reference (the entries' ``rank`` is their position, ``LoaderIndex.listed`` the count).
  ``exclude_occluded`` / ``exclude_slightly_occluded`` / ``exclude_truncated`` drop flagged entries *after* the
  split, so an entry never changes sides (the reference filters nothing).
* A mask of another size than its photo (two in Pix3D, ``img/table/1749.jpg`` and ``img/table/0045.png``:
  their files hold other photos' masks, xingyuansun/pix3d#18) would drop an entry the reference keeps (it
  reads no masks): the entry is kept and its mask is the model's silhouette rendered with the entry's own pose
  and crop (:func:`model_silhouette`); the datacard lists these entries (notes, ``mask_fallback``).
* Every path is resolved (symlinks too) and must stay inside ROOT; one that leaves it skips the entry with the
  reason "path leaves the dataset root".
* Ground truth: ``num_points`` points sampled once per model (seeded by the model path, so every photo of a
  model shares them), normalised per shape by their mean and the scalar std of all coordinates (ddof 0, as
  numpy in the reference), then rotated from the ShapeNet v2 to the v1 axes, ``(x, y, z) -> (-z, y, x)``, the
  rotation the reference applies to Pix3D clouds (so Pix3D and R2N2 objects share an orientation). Both the
  normalisation and the rotation are folded into the camera.
* Image: the square crop of :func:`pdmcli.geometry.cameras.pix3d_square_crop` (side max(w, h) of the bbox,
  centred on it), padded with black where it leaves the photo (as Pillow's crop in the reference), resized to
  224 with antialiasing at the exact (sub-pixel) crop box; the mask is cropped the same way (padding = 0) and
  foreground wherever the resized mask is > 0 (any coverage, as the R2N2 loader). The intrinsics follow the
  crop exactly (:func:`camera_from_pix3d`).
* A bbox entirely outside the photo skips the entry; a partly outside one is normal (truncated photos).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError, option
from ..geometry.cameras import camera_from_pix3d, pix3d_square_crop
from ..imaging.images import crop_square, load_image, load_mask
from .config import DataConfig
from .meshes import load_mesh, sample_surface
from .records import (EntryRef, Geometry, LoaderIndex, ObjectRef, Skip, View, check_points, point_stats,
                      resolve_inside, seed_for)
from .splits import safe_name, split_head_tail

#: The reason a mask is replaced by the model's silhouette (the datacard lists the entries).
MASK_FALLBACK = "mask of another size than the photo: the model's silhouette in its pose used as the mask"

JSON_NAME = "pix3d.json"
#: ShapeNet v2 -> v1 rotation the reference applies to normalised Pix3D clouds: (x, y, z) -> (-z, y, x).
PIX3D_V2_TO_V1 = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])

_REQUIRED = ("img", "mask", "model", "category", "bbox", "img_size", "rot_mat", "trans_mat", "focal_length")


def _number_list(value: Any, n: int) -> list[float] | None:
    try:
        out = [float(v) for v in np.asarray(value, dtype=np.float64).reshape(-1)]
    except (TypeError, ValueError):
        return None
    return out if len(out) == n and all(math.isfinite(v) for v in out) else None


def _check_entry(e: Any, root: Path) -> dict[str, Any]:
    """The fields of one json entry, validated; DataError naming the first problem."""
    if not isinstance(e, dict):
        raise DataError("entry is not a JSON object")
    missing = [k for k in _REQUIRED if k not in e]
    if missing:
        raise DataError(f"entry lacks {', '.join(missing)}")
    for k in ("img", "mask", "model"):
        resolve_inside(root, e[k], k)
    bbox = _number_list(e["bbox"], 4)
    size = _number_list(e["img_size"], 2)
    rot = _number_list(e["rot_mat"], 9)
    trans = _number_list(e["trans_mat"], 3)
    focal = _number_list(e["focal_length"], 1)
    if bbox is None or size is None or rot is None or trans is None or focal is None:
        raise DataError("bbox / img_size / rot_mat / trans_mat / focal_length are not finite numbers of the "
                        "expected lengths (4 / 2 / 9 / 3 / 1)")
    if size[0] < 1 or size[1] < 1 or focal[0] <= 0:
        raise DataError(f"img_size {size} or focal_length {focal[0]} is not positive")
    return {"img": e["img"], "mask": e["mask"], "model": e["model"], "bbox": bbox,
            "img_size": [int(size[0]), int(size[1])], "rot_mat": rot, "trans_mat": trans,
            "focal_length": focal[0]}


def build_index(root: Path, cfg: DataConfig) -> LoaderIndex:
    path = root / JSON_NAME
    if not path.is_file():
        raise DataError(f"{JSON_NAME} not found under {root}; {option('dataset')} pix3d expects ROOT/{JSON_NAME} with "
                        "the img/, mask/ and model/ folders it names")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: not valid JSON ({err}); restore the original {JSON_NAME}") from None
    if not isinstance(data, list):
        raise DataError(f"{path}: expected a JSON list of entries, got {type(data).__name__}")

    by_cat: dict[str, list[tuple[int, Any]]] = {}
    skipped: list[Skip] = []
    for i, e in enumerate(data):
        cat = e.get("category") if isinstance(e, dict) else None
        if not isinstance(cat, str) or not cat:
            skipped.append(Skip(f"{JSON_NAME}[{i}]", "", "entry has no category"))
            continue
        by_cat.setdefault(cat, []).append((i, e))
    if cfg.categories:
        missing = [c for c in cfg.categories if c not in by_cat]
        if missing:
            raise DataError(f"categories {missing} not in {path} (found: {sorted(by_cat)}); pass one of those "
                            f"to {option('categories')}")
        categories = list(cfg.categories)
    else:
        categories = sorted(by_cat)

    objects: dict[str, ObjectRef] = {}
    entries: list[EntryRef] = []
    listed: dict[str, int] = {}
    fallback: list[str] = []
    for cat in categories:
        train, test = split_head_tail(by_cat[cat], cfg.train_fraction)
        listed[cat] = len(train)
        for split, members in (("train", train), ("test", test)):
            for rank, (i, e) in enumerate(members):
                source = e.get("img") if isinstance(e.get("img"), str) else f"{JSON_NAME}[{i}]"
                try:
                    fields = _check_entry(e, root)
                except DataError as err:
                    skipped.append(Skip(source, cat, str(err)))
                    continue
                if cfg.exclude_occluded and e.get("occluded"):
                    skipped.append(Skip(source, cat, "excluded: occluded (data.exclude_occluded)"))
                    continue
                if cfg.exclude_slightly_occluded and e.get("slightly_occluded"):
                    skipped.append(Skip(source, cat, "excluded: slightly occluded (data.exclude_slightly_occluded)"))
                    continue
                if cfg.exclude_truncated and e.get("truncated"):
                    skipped.append(Skip(source, cat, "excluded: truncated (data.exclude_truncated)"))
                    continue
                if _mask_size(root, fields["mask"]) not in (None, tuple(fields["img_size"])):
                    fields["mask_fallback"] = True
                    fallback.append(fields["img"])
                key = safe_name(Path(fields["model"]).with_suffix("").as_posix())
                objects.setdefault(key, ObjectRef(key, cat, fields["model"], {"model": fields["model"]}))
                stem = Path(fields["img"]).with_suffix("").as_posix()
                uid = safe_name(stem[4:] if stem.startswith("img/") else stem)
                entries.append(EntryRef(uid, cat, split, rank, key, fields["img"], 0, fields))
    # Two images that differ only by extension would collide: make uids unique deterministically.
    seen: dict[str, int] = {}
    for j, en in enumerate(entries):
        if en.uid in seen:
            seen[en.uid] += 1
            entries[j] = EntryRef(f"{en.uid}_{seen[en.uid]}", en.category, en.split, en.rank, en.object_key,
                                  en.source_id, en.view, en.info)
        else:
            seen[en.uid] = 0
    notes = {"split": f"first {cfg.train_fraction:.0%} of each category in json order",
             "axes": "normalised clouds rotated ShapeNet v2 -> v1, (x,y,z)->(-z,y,x), as the reference",
             "std_ddof": 0, "exclude_occluded": cfg.exclude_occluded, "exclude_truncated": cfg.exclude_truncated}
    if cfg.exclude_slightly_occluded:
        notes["exclude_slightly_occluded"] = True
    if fallback:
        notes["mask_fallback"] = f"{MASK_FALLBACK}: {', '.join(fallback)}"
    return LoaderIndex("pix3d", categories, list(objects.values()), entries, skipped, "shape", notes, listed)


def _mask_size(root: Path, rel: str) -> tuple[int, int] | None:
    """(w, h) of a mask file from its header, None when it cannot be read (load_view then says why)."""
    from PIL import Image

    try:
        with Image.open(resolve_inside(root, rel, "mask")) as im:
            return tuple(im.size)
    except Exception:  # missing / unreadable: reported by load_view with its own message
        return None


def model_silhouette(entry_fields: dict, root: Path, cam) -> np.ndarray:
    """(S, S) uint8 {0, 1}: where the entry's model, placed by its own pose, covers the crop (any coverage of a
    pixel). cam: the entry's crop camera (:func:`camera_from_pix3d`), in the model's own frame."""
    from .synth.render import render_mesh

    rel = entry_fields["model"]
    mesh = load_mesh(resolve_inside(root, rel, "model"), rel)
    return render_mesh(mesh, cam, supersample=1).mask.astype(np.uint8)


def load_geometry(obj: ObjectRef, root: Path, cfg: DataConfig) -> Geometry:
    rel = obj.info["model"]
    mesh = load_mesh(resolve_inside(root, rel, "model"), rel)
    pts = check_points(sample_surface(mesh, cfg.num_points, seed_for(cfg.seed, "points", obj.key)), rel)
    n, s, q = point_stats(pts)
    return Geometry(pts, n, s, q, PIX3D_V2_TO_V1)


def load_view(entry: EntryRef, root: Path, cfg: DataConfig) -> View:
    f = entry.info
    w, h = f["img_size"]
    image = load_image(resolve_inside(root, f["img"], "img"))
    if image.shape[:2] != (h, w):
        raise DataError(f"image {f['img']}: is {image.shape[1]}x{image.shape[0]} but {JSON_NAME} says img_size "
                        f"{w}x{h}; restore the original image")
    x0, y0, x1, y1 = f["bbox"]
    if not (x1 > x0 and y1 > y0):
        raise DataError(f"bbox {f['bbox']}: empty (needs x1 > x0 and y1 > y0)")
    if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
        raise DataError(f"bbox {f['bbox']}: lies entirely outside the {w}x{h} image")
    crop = pix3d_square_crop(f["bbox"], cfg.image_size)
    img_c = crop_square(image, crop)
    import torch

    cam = camera_from_pix3d(f, crop, dtype=torch.float64)
    if f.get("mask_fallback"):
        mask_c = model_silhouette(f, root, cam)
    else:
        mask = load_mask(resolve_inside(root, f["mask"], "mask"), (h, w))
        mask_c = (crop_square(mask * 255, crop) > 0).astype(np.uint8)  # any coverage
    if not mask_c.any():
        raise DataError(f"mask {f['mask']}: empty inside the bbox crop")
    return View(img_c, mask_c, cam.R[0].numpy(), cam.T[0].numpy(), cam.K[0].numpy())
