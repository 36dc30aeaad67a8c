"""Config sections of the ``eval`` and ``visualize`` stages (plain dataclasses; no torch import).

``EvalConfig`` fixes the metric convention (docs/design.md §5): both clouds mean-centred, CD x1000 with squared
distances, F1 with the threshold on the *squared* nearest-neighbour distance. ``VizConfig`` fixes what
``pdm visualize`` draws and how large.
"""

from __future__ import annotations

from dataclasses import dataclass, field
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


@dataclass
class VizConfig:
    """Settings of ``pdm visualize``.

    n_objects: objects shown in the grid (picked round-robin over categories, in sample order).
    azimuths / elevation: the viewpoints (degrees) each cloud is drawn from in the grid.
    image_size: side of one rendered cloud cell, pixels.
    point_radius: splat radius in pixels.
    projection: "orthographic" or "perspective".
    gif_frames / gif_fps / gif_elevation: the turntable animation.
    turntables: how many objects get a turntable GIF (the first ones of the grid).
    """

    n_objects: int = 8
    azimuths: list[float] = field(default_factory=lambda: [30.0, 120.0, 210.0])
    elevation: float = 20.0
    image_size: int = 192
    point_radius: int = 1
    projection: Literal["orthographic", "perspective"] = "orthographic"
    gif_frames: int = 36
    gif_fps: int = 12
    gif_elevation: float = 20.0
    turntables: int = 4

    def __post_init__(self) -> None:
        if self.n_objects < 1:
            raise ValueError(f"n_objects must be >= 1, got {self.n_objects}")
        if not self.azimuths:
            raise ValueError("azimuths must list at least one viewpoint")
        if not 32 <= self.image_size <= 2048:
            raise ValueError(f"image_size must be in [32, 2048], got {self.image_size}")
        if not 0 <= self.point_radius <= 16:
            raise ValueError(f"point_radius must be in [0, 16] pixels, got {self.point_radius}")
        if self.gif_frames < 2:
            raise ValueError(f"gif_frames must be >= 2 (a turntable needs several frames), got {self.gif_frames}")
        if not 1 <= self.gif_fps <= 60:
            raise ValueError(f"gif_fps must be in [1, 60], got {self.gif_fps}")
        if self.turntables < 0:
            raise ValueError(f"turntables must be >= 0, got {self.turntables}")


def metric_settings(cfg: EvalConfig) -> dict[str, Any]:
    """The ``settings`` of a metrics.json: the eval config values a score depends on (and the NN backend)."""
    return {"threshold": cfg.threshold, "center": cfg.center, "cd_scale": cfg.cd_scale,
            "min_points": cfg.min_points, "backend": cfg.backend}
