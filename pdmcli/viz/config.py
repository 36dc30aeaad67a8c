"""The config section of the ``visualize`` stage (a plain dataclass; no torch import): what ``pdm visualize``
draws and how large."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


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

