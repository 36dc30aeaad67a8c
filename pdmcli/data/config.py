"""Configuration of dataset preprocessing (the ``data:`` section of a run's config)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..errors import ConfigError, option

DATASETS = ("r2n2", "pix3d", "meshes")
VIEWS = ("first", "all", "train-all")
GT_SOURCES = ("pc15k", "mesh")
ON_ERROR = ("skip", "fail")
NORM_STATS = ("split", "train")
#: data.up_axis values: the axis that points up in the mesh files (meshes), with its sign; "y" means "+y".
UP_AXES = ("+y", "-y", "+z", "-z", "+x", "-x")


@dataclass
class DataConfig:
    """What ``pdm preprocess`` reads and how it turns it into ``RUN/data/``.

    dataset: which on-disk layout ``root`` holds (r2n2 | pix3d | meshes).
    root: the dataset folder ("" = not set; the CLI's ``--root`` fills it).
    categories: category names (r2n2 also accepts synset ids); empty = every category found.
    image_size: side of the stored square images.
    num_points: ground-truth points per object.
    gt_replacement: r2n2 pc15k: draw the ``num_points`` from the cloud with replacement (the reference's once-only
        ``np.random.choice``, about 12 % repeats) instead of without.
    views: r2n2 / meshes: "first" = view 00 only (the reference), "all" = every view (one sample each),
        "train-all" = every view of a training object, view 00 of a test object (train on all the renders,
        score one photo per object, so the test set and its metrics stay those of "first").
    gt_source: r2n2 ground truth: "pc15k" (ShapeNetCore.v2.PC15k clouds, the reference) or "mesh" (sampled
        from ShapeNetCore meshes with trimesh).
    split_file: r2n2 split JSON (``{"train": {synset: {id: ...}}, "test": {...}}``); "" = ROOT/R2N2_split.json
        when present, else the 80/20 rule per category in sorted id order (not the published split: a warning).
    pc15k_root: r2n2: the ShapeNetCore.v2.PC15k folder (relative to ``root`` or absolute); "" = ROOT/
        ShapeNetCore.v2.PC15k, else the folder of that name beside ROOT (the reference's layout).
    train_fraction: share of each category that is training data when no split file is given (0.8; 0: all of
        it is test data, to score models trained elsewhere: ``pdm sample --models``).
    norm_stats: r2n2 split-wide normalisation: "split" = each split normalised by its own mean / std (the
        reference), "train" = every split uses the training split's statistics.
    exclude_occluded / exclude_slightly_occluded / exclude_truncated: pix3d: drop entries flagged occluded /
        slightly_occluded / truncated (after the split; the reference drops none).
    on_error: "skip" a bad entry and record why, or "fail" on the first one.
    workers: processes for preprocessing (results do not depend on it).
    val_fraction: share of each category's training objects (the last ones in the fixed order) served as the
        "val" split by PointCloudDataset; 0 = no validation split.
    mesh_views: meshes: camera views rendered per mesh when views="all" (one when views="first"; with
        "train-all", per training mesh).
    up_axis: meshes: the axis pointing up in the mesh files, with its sign (``+y`` default, the ShapeNet / glTF
        convention; ``+z`` for Blender / CAD / many scanned collections; ``y`` = ``+y``); every mesh is turned so
        that this axis points up (+y) before it is rendered and sampled (:mod:`pdmcli.data.meshes`).
    seed: seed of point sampling and of the meshes dataset's random cameras.
    """

    dataset: str = "r2n2"
    root: str = ""
    categories: list[str] = field(default_factory=list)
    image_size: int = 224
    num_points: int = 4096
    gt_replacement: bool = False
    views: str = "first"
    gt_source: str = "pc15k"
    split_file: str = ""
    pc15k_root: str = ""
    train_fraction: float = 0.8
    norm_stats: str = "split"
    exclude_occluded: bool = False
    exclude_slightly_occluded: bool = False
    exclude_truncated: bool = False
    on_error: str = "skip"
    workers: int = 1
    val_fraction: float = 0.0
    mesh_views: int = 4
    up_axis: str = "+y"
    seed: int = 0

    def __post_init__(self) -> None:
        # "y" / "z" / "x" are the positive axes (the spelling people use); stored signed, so one value has one
        # hash.
        if isinstance(self.up_axis, str) and self.up_axis.strip().lower() in ("x", "y", "z"):
            self.up_axis = "+" + self.up_axis.strip().lower()

    def views_of(self, split: str) -> str:
        """``"first"`` or ``"all"``: which views of an object in ``split`` ("train" / "test") become entries."""
        if self.views == "train-all":
            return "all" if split == "train" else "first"
        return self.views

    def validate(self) -> None:
        """Raise ConfigError (one line naming the key) for a value outside its allowed set."""
        for key, allowed in (("dataset", DATASETS), ("views", VIEWS), ("gt_source", GT_SOURCES),
                             ("on_error", ON_ERROR), ("norm_stats", NORM_STATS)):
            value = getattr(self, key)
            if value not in allowed:
                raise ConfigError(f"data.{key}: {value!r} is not one of {', '.join(allowed)}")
        if not 8 <= self.image_size <= 4096:
            raise ConfigError(f"data.image_size: {self.image_size} is outside 8..4096")
        if self.num_points < 1:
            raise ConfigError(f"data.num_points: {self.num_points} must be >= 1")
        if not 0.0 <= self.train_fraction < 1.0:
            raise ConfigError(f"data.train_fraction: {self.train_fraction} must be in [0, 1) (0: every object is a "
                              "test object, to score models trained elsewhere)")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"data.val_fraction: {self.val_fraction} must be in [0, 1)")
        if self.workers < 1:
            raise ConfigError(f"data.workers: {self.workers} must be >= 1")
        if self.mesh_views < 1:
            raise ConfigError(f"data.mesh_views: {self.mesh_views} must be >= 1")
        if self.up_axis not in UP_AXES:
            from ..errors import clip

            raise ConfigError(f"data.up_axis: {clip(self.up_axis)!r} is not one of y, z, x with an optional sign "
                              f"({', '.join(UP_AXES)}), e.g. {option('set')} data.up_axis=z for z-up meshes")
        if self.up_axis != "+y" and self.dataset != "meshes":
            raise ConfigError(f"data.up_axis: {self.up_axis} applies to {option('dataset')} meshes only "
                              f"({self.dataset} has its own axes); remove the setting")
        if not all(isinstance(c, str) and c for c in self.categories):
            raise ConfigError(f"data.categories: {self.categories!r} must be a list of non-empty names")
