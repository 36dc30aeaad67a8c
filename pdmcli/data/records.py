"""The records a dataset loader hands to :mod:`pdmcli.data.preprocess`, and the helpers all loaders share.

A loader (``r2n2``, ``pix3d``, ``meshes``) exposes three functions:

* ``build_index(root, cfg) -> LoaderIndex``: enumerate objects and samples, decide the split and the order;
  entries that cannot even be enumerated (a path leaving the root, a missing metadata file) are ``Skip``s.
* ``load_geometry(obj, root, cfg) -> Geometry``: the object's ground-truth points (un-normalised) and the sums
  its normalisation statistics need.
* ``load_view(entry, root, cfg) -> View``: the image, mask and camera of one sample (camera in the frame of the
  points ``Geometry`` returns).

Both loaders raise :class:`~pdmcli.errors.DataError` for a bad input; preprocessing records it as the reason of
a skipped entry (or re-raises it with ``on_error="fail"``).

The stored records (the end of this module) are the one place that writes and opens the ``.npz`` files of a
data folder (``DATA/objects/<uid>.npz``, see docs/architecture.md "Preprocessed data", and preprocessing's
ground-truth cache): :func:`npz_bytes` / :func:`write_record` write them byte-reproducibly, :func:`read_record`
opens one for the dataset, eval, visualize and train (a one-line :class:`RecordError` naming the file when it
is missing, unreadable or lacks an array), :func:`read_npz` for preprocessing's validation (None when damaged).
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Sequence

import numpy as np

from ..errors import DataError
from ..atomic import write_bytes

#: Normalisation scopes: "split" = one mean / std per (category, split) (R2N2), "shape" = per object.
SCOPES = ("split", "shape")


@dataclass(frozen=True)
class ObjectRef:
    """One 3D object (several samples may show it). key: unique, file-name safe. source: path relative to the
    root (for messages). info: loader-specific, picklable (paths relative to the root)."""

    key: str
    category: str
    source: str
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EntryRef:
    """One sample (an object seen in one image). uid: unique, file-name safe. rank: the loader's order of the
    object within (category, split), re-ranked densely over the surviving objects at the end."""

    uid: str
    category: str
    split: str
    rank: int
    object_key: str
    source_id: str
    view: int
    info: dict[str, Any] = field(default_factory=dict)


class Skip(NamedTuple):
    """An entry left out of the preprocessed data: its source (path or id), category, and the reason."""

    source: str
    category: str
    reason: str


class LoaderIndex(NamedTuple):
    """What a loader found. categories: in index order. scope: "split" | "shape" normalisation.

    listed: per category, how many training entries the split lists (skipped ones too), with the entries'
    ``rank`` their positions in that list: the ``Npct`` subsets are then the reference's, the first
    ``int(listed x N/100)`` positions (:func:`pdmcli.data.splits.reference_subset_count`), whatever was skipped
    among them; None: the subsets count the surviving objects (:func:`~pdmcli.data.splits.subset_count`).
    warnings: lines the user should see (e.g. an R2N2 folder without the published split file).
    """

    dataset: str
    categories: list[str]
    objects: list[ObjectRef]
    entries: list[EntryRef]
    skipped: list[Skip]
    scope: str
    notes: dict[str, Any]
    listed: dict[str, int] | None = None
    warnings: Sequence[str] = ()


class Geometry(NamedTuple):
    """Ground truth of one object.

    points: (num_points, 3) float64 in the object frame the cameras of ``load_view`` use (un-normalised).
    stat_count: number of points the statistics cover (the full source cloud, e.g. 15000 for PC15k).
    stat_sum: (3,) sum of those points. stat_sumsq: sum of the squares of all their coordinates.
    canonical: (3, 3) rotation applied *after* normalisation (Pix3D: ShapeNet v2 -> v1 axes, as the reference;
        identity otherwise); it is folded into the camera too.
    """

    points: np.ndarray
    stat_count: int
    stat_sum: np.ndarray
    stat_sumsq: float
    canonical: np.ndarray


class View(NamedTuple):
    """One sample's pixels and camera. image: (S, S, 3) uint8 RGB. mask: (S, S) uint8 {0, 1}.
    R (3,3), T (3,), K (3,3) float64: maps the un-normalised ``Geometry.points`` to pixels of the S x S image."""

    image: np.ndarray
    mask: np.ndarray
    R: np.ndarray
    T: np.ndarray
    K: np.ndarray


class NormStats(NamedTuple):
    """mean: (3,) float64; scale: scalar std over all coordinates (see :func:`combine_stats`)."""

    mean: np.ndarray
    scale: float


def point_stats(points: np.ndarray) -> tuple[int, np.ndarray, float]:
    """The sums :func:`combine_stats` needs, for points (N, 3): (N, sum (3,), sum of squared coordinates)."""
    p = np.asarray(points, dtype=np.float64)
    return int(p.shape[0]), p.sum(axis=0), float(np.square(p).sum())


def combine_stats(parts: list[tuple[int, np.ndarray, float]], ddof: int) -> NormStats:
    """Mean (3,) over all points and the *scalar* std of all their coordinates flattened, around the grand
    scalar mean of the coordinates, exactly as the reference computes it (``points.reshape(-1).std()``).

    parts: (count, sum (3,), sum of squares) per object, combined in the given order (callers sort them, so
    the result does not depend on how work was split across processes). ddof: 1 for R2N2 (torch's default),
    0 for Pix3D (numpy's default).
    """
    n = sum(p[0] for p in parts)
    if n == 0:
        raise ValueError("combine_stats needs at least one point")
    total = np.zeros(3, dtype=np.float64)
    sumsq = 0.0
    for _, s, q in parts:
        total += s
        sumsq += q
    m = 3 * n  # number of coordinates
    grand = total.sum() / m
    var = (sumsq - m * grand * grand) / (m - ddof)
    return NormStats(total / n, float(np.sqrt(max(var, 0.0))))


def seed_for(*parts: str | int) -> int:
    """A 63-bit seed from strings / ints (stable across processes and Python runs, unlike ``hash``)."""
    digest = hashlib.sha256("\x1f".join(str(p) for p in parts).encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def resolve_inside(root: Path, relative: str, what: str) -> Path:
    """``root / relative`` resolved (symlinks followed); DataError "path leaves the dataset root" when the
    result is outside ``root`` (``../``, an absolute path, or a symlink pointing out)."""
    if not isinstance(relative, str) or not relative:
        raise DataError(f"{what}: missing path")
    root_r = root.resolve()
    p = (root_r / relative).resolve()
    if p != root_r and root_r not in p.parents:
        raise DataError(f"{what} {relative!r}: path leaves the dataset root")
    return p


def check_points(points: np.ndarray, source: str) -> np.ndarray:
    """points (N, 3) finite and not degenerate, else DataError naming ``source``."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise DataError(f"{source}: ground truth has shape {tuple(p.shape)}, expected (N, 3) with N > 0")
    if not np.isfinite(p).all():
        raise DataError(f"{source}: ground truth contains NaN or inf")
    if float(np.ptp(p, axis=0).max()) <= 1e-9:
        raise DataError(f"{source}: ground truth is a single point (zero extent)")
    return p


def choose_points(points: np.ndarray, n: int, seed: int, replace: bool = False) -> np.ndarray:
    """n of the given points (M, 3), seeded: without replacement when M >= n (with replacement otherwise),
    or with ``replace`` always with replacement, as the reference draws its 4096 once when it builds the
    dataset (about 12 % of them repeats for 15k-point clouds: ``data.gt_replacement``)."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(points.shape[0], size=n, replace=replace or points.shape[0] < n)
    return np.asarray(points[np.sort(idx)], dtype=np.float64)




# ------------------------------------------------------------------------------------------ stored records
#: The arrays of a sample's record ``DATA/objects/<uid>.npz`` (docs/architecture.md, "Preprocessed data").
RECORD_KEYS = ("image", "mask", "points", "R", "T", "K", "norm_mean", "norm_scale", "category", "uid", "source_id")
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


class RecordError(DataError):
    """A stored record that cannot be read. missing: the file is absent (rather than damaged or incomplete)."""

    def __init__(self, message: str, *, missing: bool = False):
        super().__init__(message)
        self.missing = missing


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An uncompressed .npz (readable by ``np.load``) with fixed zip timestamps, so equal arrays give equal
    bytes (``np.savez`` stamps the current time). Uncompressed: loading is a memcpy."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
    return buf.getvalue()


def write_record(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` as the npz ``path``, atomically and byte-reproducibly (:func:`npz_bytes`)."""

    write_bytes(path, npz_bytes(arrays))


def read_npz(path: Path) -> dict[str, np.ndarray] | None:
    """All arrays of an npz, or None if it is missing or unreadable (never unpickles: object arrays fail)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception:  # zipfile / format errors of a damaged file: treated as absent
        return None


def read_record(path: Path, keys: Sequence[str], *, optional: Sequence[str] = (),
                fix: str = "rerun `pdm preprocess --force`") -> dict[str, np.ndarray]:
    """The arrays ``keys`` (required) and those of ``optional`` present in the record ``path``.

    RecordError (one line naming the file, ending with ``fix``) when it is missing (``missing`` set), unreadable
    or lacks a required array. Never unpickles.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            absent = [k for k in keys if k not in z.files]
            if absent:
                raise RecordError(f"{path}: has no array {absent[0]!r} (not a pdm record); {fix}")
            return {k: np.asarray(z[k]) for k in (*keys, *optional) if k in z.files}
    except FileNotFoundError:
        raise RecordError(f"{path}: missing although index.json lists it; {fix}", missing=True) from None
    except RecordError:
        raise
    except Exception as err:  # zip / npy format errors, a pickled array, a folder in its place
        raise RecordError(f"{path}: unreadable ({type(err).__name__}: {' '.join(str(err).split())[:120]}); "
                          f"{fix}") from None
