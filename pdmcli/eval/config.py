"""The config section of the ``eval`` stage (a plain dataclass; no torch import).

``EvalConfig`` fixes the metric convention (docs/design.md §5): both clouds mean-centred, CD x1000 with squared
distances, F1 with the threshold on the *squared* nearest-neighbour distance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal


@dataclass
class EvalConfig:
    """Settings of ``pdm eval``.

    threshold: F1 threshold on the squared NN distance (reference: 0.01).
    center: mean-centre both clouds before scoring (reference: True).
    cd_scale: CD is reported multiplied by this (reference: 1000).
    backend: nearest-neighbour backend of :mod:`pdmcli.ops` ("auto" picks the fastest available).
    min_points: a cloud with fewer finite points than this is reported as failed, not scored.
    baseline: also score the "mean shape" baseline (the per-category training medoid, see
        :mod:`pdmcli.eval.baseline`) on the same test objects.
    baseline_max_shapes: the medoid is chosen among at most this many training shapes per category.
    baseline_points: training clouds are subsampled to this many points to choose the medoid (the chosen
        medoid is then scored with all its points).
    instance: also compute the instance metrics (:mod:`pdmcli.eval.instance`: identification, own/other CD,
        the between-instances CD) of every set, and of the mean-shape row.
    instance_max_objects: at most this many test objects per category (the first in sample order) enter
        them: the cross matrix costs n^2 Chamfer distances.
    """

    threshold: float = 0.01
    center: bool = True
    cd_scale: float = 1000.0
    backend: Literal["auto", "torch", "kdtree"] = "auto"
    min_points: int = 1
    baseline: bool = True
    baseline_max_shapes: int = 32
    baseline_points: int = 1024
    instance: bool = True
    instance_max_objects: int = 50

    def __post_init__(self) -> None:
        if not self.threshold > 0:
            raise ValueError(f"threshold must be > 0, got {self.threshold}")
        if not self.cd_scale > 0:
            raise ValueError(f"cd_scale must be > 0, got {self.cd_scale}")
        if self.min_points < 1:
            raise ValueError(f"min_points must be >= 1, got {self.min_points}")
        if self.baseline_max_shapes < 1:
            raise ValueError(f"baseline_max_shapes must be >= 1, got {self.baseline_max_shapes}")
        if self.baseline_points < 1:
            raise ValueError(f"baseline_points must be >= 1, got {self.baseline_points}")
        if self.instance_max_objects < 2:
            raise ValueError(f"instance_max_objects must be >= 2, got {self.instance_max_objects}")


def metric_settings(cfg: EvalConfig) -> dict[str, Any]:
    """The ``settings`` of a metrics.json: the eval config values a score depends on (and the NN backend)."""
    return {"threshold": cfg.threshold, "center": cfg.center, "cd_scale": cfg.cd_scale,
            "min_points": cfg.min_points, "backend": cfg.backend}
