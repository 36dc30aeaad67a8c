"""Turntable GIFs: the reconstruction and the ground truth side by side, turning once around the up axis.

Both halves share the ground truth's framing (as in the grid), so the two turn in step and at one scale.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .grid import TEXT, font
from .splat import BACKGROUND, BLUE, ORANGE, framing, splat
from ..atomic import write_bytes


def turntable_frames(pred: np.ndarray | None, gt: np.ndarray | None, *, n_frames: int = 36,
                     elevation: float = 20.0, size: int = 192, point_radius: int = 1,
                     projection: str = "orthographic", labels: tuple[str, str] = ("reconstruction",
                                                                                   "ground truth")) -> list[np.ndarray]:
    """``n_frames`` images (size, 2*size, 3) uint8 at azimuths 0, 360/n, ... (one full turn, no repeated
    frame). A missing cloud leaves its half blank."""
    from PIL import Image, ImageDraw

    if n_frames < 2:
        raise ValueError(f"turntable needs n_frames >= 2, got {n_frames}")
    center, extent = framing(gt if gt is not None else pred)
    f = font(12)
    frames = []
    for k in range(n_frames):
        az = 360.0 * k / n_frames
        halves = []
        for cloud, color in ((pred, BLUE), (gt, ORANGE)):
            if cloud is None:
                half = np.empty((size, size, 3), dtype=np.uint8)
                half[:] = BACKGROUND
            else:
                half = splat(cloud, azimuth=az, elevation=elevation, image_size=size, extent=extent,
                             center=center, projection=projection, point_radius=point_radius, color=color).image
            halves.append(half)
        im = Image.fromarray(np.concatenate(halves, axis=1))
        draw = ImageDraw.Draw(im)
        for j, text in enumerate(labels):
            draw.text((j * size + 4, 3), text, fill=TEXT, font=f)
        frames.append(np.asarray(im))
    return frames


def gif_bytes(frames: list[np.ndarray], fps: int = 12) -> bytes:
    """Encode frames (each (H, W, 3) uint8) as a looping GIF. One palette is built from the first frame and
    used for all of them, so colours do not flicker between frames."""
    from PIL import Image

    if not frames:
        raise ValueError("gif_bytes needs at least one frame")
    first = Image.fromarray(frames[0]).quantize(colors=128, method=Image.Quantize.MEDIANCUT)
    rest = [Image.fromarray(f).quantize(palette=first, dither=Image.Dither.NONE) for f in frames[1:]]
    buf = io.BytesIO()
    first.save(buf, format="GIF", save_all=True, append_images=rest, duration=int(round(1000 / fps)), loop=0,
               disposal=1)
    return buf.getvalue()


def save_turntable(path: str | Path, pred: np.ndarray | None, gt: np.ndarray | None, *, fps: int = 12,
                   **kwargs) -> Path:
    """Render and write a turntable GIF atomically (kwargs go to :func:`turntable_frames`)."""

    write_bytes(path, gif_bytes(turntable_frames(pred, gt, **kwargs), fps=fps))
    return Path(path)
