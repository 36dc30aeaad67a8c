"""The preprocessed samples of ``RUN/data/`` as a torch Dataset, and the collate function that batches them.

Subsets: ``fraction="10pct"`` keeps, per category, the training entries whose position in the split's own
list (``listed``, written by ``pdm preprocess`` for R2N2 and Pix3D) is below ``int(0.10 L)``, L the number of
entries that list holds, those without ground truth included: the reference's rule, so the subsets are the
published ones (:func:`pdmcli.data.splits.reference_subset_count`). An index without ``listed`` (a folder of
meshes) keeps the objects whose ``order`` (the fixed order of the index) is below ``ceil(0.10 n)`` (at least
one), n the training objects of that category. All views of a kept object are kept. The test split is always
whole. With ``index["val_fraction"] > 0`` the last ``ceil(val_fraction n)`` training objects of each category
form the "val" split and are left out of "train" (and of every subset).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
from torch.utils.data import Dataset

from ..errors import DataError, option
from ..rundir import DataDir, parse_fraction
from ..runstate import check_data_index
from .splits import reference_subset_count, subset_count
from ..geometry.cameras import Camera

SPLITS = ("train", "val", "test")

__all__ = ["PointCloudDataset", "collate", "parse_fraction", "load_index"]


def load_index(data_dir: str | Path) -> dict:
    """``DATA/index.json``; DataError if the folder was not (completely) preprocessed."""

    path = DataDir(Path(data_dir)).index_path
    if not path.is_file():
        raise DataError(f"{path}: not found; run `pdm preprocess` for this run first (an interrupted preprocess "
                        "resumes when rerun)")
    try:
        index = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: unreadable ({err}); rerun `pdm preprocess --force`") from None
    if not isinstance(index, dict) or "objects" not in index or "categories" not in index:
        raise DataError(f"{path}: not a pdm data index; rerun `pdm preprocess --force`")
    return check_data_index(index, path, "rerun `pdm preprocess --force` (pdm writes it, it is not edited by hand)")


def select_rows(index: dict, split: str, fraction: float, categories: Sequence[str] | None) -> list[dict]:
    """The index rows of ``split`` (subset ``fraction`` of training objects per category), in index order."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    rows = index["objects"]
    if categories is not None:
        unknown = [c for c in categories if c not in index["categories"]]
        if unknown:
            raise DataError(f"categories {unknown} are not in the preprocessed data (it has "
                            f"{index['categories']}); preprocess them or drop them from {option('categories')}")
        wanted = set(categories)
        rows = [r for r in rows if r["category"] in wanted]
    if split == "test":
        return [r for r in rows if r["split"] == "test"]
    train = [r for r in rows if r["split"] == "train"]
    n_per_cat: dict[str, int] = {}
    for r in train:
        n_per_cat[r["category"]] = max(n_per_cat.get(r["category"], 0), r["order"] + 1)
    val_fraction = float(index.get("val_fraction", 0.0) or 0.0)
    # At least one validation object when asked for, and always at least one training object left.
    n_val = {c: (min(subset_count(n, val_fraction), n - 1) if val_fraction > 0 else 0) for c, n in n_per_cat.items()}
    if split == "val":
        return [r for r in train if r["order"] >= n_per_cat[r["category"]] - n_val[r["category"]]]
    listed = index.get("listed")
    if isinstance(listed, dict) and all("listed" in r for r in train):
        cut = {c: reference_subset_count(int(listed.get(c, 0)), fraction) for c in n_per_cat}
        return [r for r in train if r["listed"] < cut[r["category"]]
                and r["order"] < n_per_cat[r["category"]] - n_val[r["category"]]]
    keep = {c: subset_count(n - n_val[c], fraction) for c, n in n_per_cat.items()}
    return [r for r in train if r["order"] < keep[r["category"]]]


class PointCloudDataset(Dataset):
    """Samples of one split of a preprocessed data folder.

    Items: ``{"image": (3, S, S) float32 in [0, 1], "mask": (1, S, S) float32 {0, 1}, "points": (N, 3)
    float32, "R": (3, 3), "T": (3,), "K": (3, 3) float32, "category": int64 (index into
    index["categories"]), "uid": str}``. ``cache=True`` keeps loaded arrays in memory (per process).
    """

    def __init__(self, data_dir: str | Path, split: str = "train", fraction: str | float = "100pct",
                 categories: Sequence[str] | None = None, *, cache: bool = False):
        self.data_dir = Path(data_dir)
        self.index = load_index(self.data_dir)
        self.split = split
        self.fraction = parse_fraction(fraction)
        self.categories: list[str] = list(self.index["categories"])
        self.image_size = int(self.index.get("image_size", 224))
        self.rows = select_rows(self.index, split, self.fraction, categories)
        self._cat = {c: i for i, c in enumerate(self.categories)}
        self._cache: dict[int, dict[str, Any]] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def uids(self) -> list[str]:
        return [r["uid"] for r in self.rows]

    def _load(self, i: int) -> dict[str, Any]:
        from .records import read_record

        row = self.rows[i]
        arrays = read_record(DataDir(self.data_dir).entry_path(row), ("image", "mask", "points", "R", "T", "K"))
        return {
            "image": torch.from_numpy(arrays["image"]).permute(2, 0, 1).float().div_(255.0),
            "mask": torch.from_numpy(arrays["mask"]).float()[None],
            "points": torch.from_numpy(arrays["points"]).float(),
            "R": torch.from_numpy(arrays["R"]).float(),
            "T": torch.from_numpy(arrays["T"]).float(),
            "K": torch.from_numpy(arrays["K"]).float(),
            "category": torch.tensor(self._cat[row["category"]], dtype=torch.int64),
            "uid": row["uid"],
        }

    def __getitem__(self, i: int) -> dict[str, Any]:
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        if self._cache is None:
            return self._load(i)
        if i not in self._cache:
            self._cache[i] = self._load(i)
        item = self._cache[i]
        # Shallow copy: the caller may replace entries; tensors are shared (do not modify them in place).
        return dict(item)


def collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of items: tensors -> (B, ...), "uid" -> list[str], plus ``"camera"``: a batched
    :class:`~pdmcli.geometry.cameras.Camera` built from R (B,3,3), T (B,3), K (B,3,3) and the image size."""

    if not items:
        raise ValueError("collate needs at least one item")
    out: dict[str, Any] = {}
    for key in items[0]:
        values = [it[key] for it in items]
        out[key] = torch.stack(values) if torch.is_tensor(values[0]) else list(values)
    H, W = out["image"].shape[-2:]
    out["camera"] = Camera(out["R"], out["T"], out["K"], (int(H), int(W)))
    return out


#: the fields of a data item that make up its photo (the image, its mask and its camera)
PHOTO_KEYS = ("image", "mask", "R", "T", "K")


def swap_photos(categories: Sequence[Any]) -> list[int]:
    """For each test object (by position), the position whose photo it is sampled from in ``condition:
    swapped``: the next object of the same category, cyclically (a derangement within every category of at
    least two objects; an object alone in its category keeps its own)."""
    by_cat: dict[Any, list[int]] = {}
    for i, c in enumerate(categories):
        by_cat.setdefault(c, []).append(i)
    out = list(range(len(categories)))
    for idx in by_cat.values():
        for a, b in zip(idx, idx[1:] + idx[:1]):
            out[a] = b
    return out


def with_photo_of(item: dict, other: dict) -> dict:
    """``item`` (its uid, category and points) with ``other``'s photo, mask and camera."""
    if other is item:
        return item
    return {**item, **{k: other[k] for k in PHOTO_KEYS if k in other}}


def batch_to(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """Move a collated batch's tensors (and its Camera) to ``device``, queued (``non_blocking``): the trainer's
    DataLoader pins its batches on CUDA (``pin_memory=True``; the Camera has ``pin_memory`` too)."""
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v.to(device, non_blocking=True)
        elif hasattr(v, "to") and k == "camera":
            out[k] = v.to(device, non_blocking=True)
        else:
            out[k] = v
    return out
