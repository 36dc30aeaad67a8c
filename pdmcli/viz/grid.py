"""The comparison grid: one row per object, columns input image | reconstruction x views | ground truth x views.

Both clouds of a row share one framing, taken from the ground truth (:func:`pdmcli.viz.splat.framing`): the
same centre and extent, so size and placement compare directly and a reconstruction that is too large runs
off the cell instead of shrinking the ground truth. Reconstructions are blue, ground truths orange. A band
above each row names the object (and its scores when given); a header names the columns.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from .splat import BACKGROUND, BLUE, ORANGE, framing, splat
from ..atomic import write_bytes

HEADER_PX = 22
CAPTION_PX = 18
GAP_PX = 4
TEXT = (40, 40, 40)


class GridItem(NamedTuple):
    """One row. image: (H, W, 3) uint8 input view or None; pred, gt: (N, 3) clouds or None."""

    label: str
    image: np.ndarray | None
    pred: np.ndarray | None
    gt: np.ndarray | None


def font(size: int = 13):
    """Pillow's bundled font at ``size`` (a scalable one when FreeType is available, else the bitmap one)."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except (TypeError, OSError):  # Pillow < 10.1 or no FreeType
        return ImageFont.load_default()


def _fit_image(image: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    arr = arr[..., :3]
    if arr.dtype != np.uint8:
        arr = np.clip(arr * (255.0 if arr.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return np.asarray(Image.fromarray(arr).resize((size, size), Image.BILINEAR))


def render_grid(items: Sequence[GridItem], *, azimuths: Sequence[float] = (30.0, 120.0, 210.0),
                elevation: float = 20.0, cell: int = 192, point_radius: int = 1,
                projection: str = "orthographic") -> np.ndarray:
    """The grid as an (H, W, 3) uint8 array. Columns: input, reconstruction at each azimuth, ground truth at
    each azimuth."""
    from PIL import Image, ImageDraw

    if not items:
        raise ValueError("render_grid needs at least one item")
    n_cols = 1 + 2 * len(azimuths)
    width = n_cols * cell + (n_cols + 1) * GAP_PX
    row_h = CAPTION_PX + cell + GAP_PX
    height = HEADER_PX + len(items) * row_h + GAP_PX
    canvas = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    f_head, f_cap = font(14), font(12)
    titles = ["input image"] + [f"reconstruction {a:g}°" for a in azimuths] + [f"ground truth {a:g}°" for a in azimuths]
    for j, title in enumerate(titles):
        x = GAP_PX + j * (cell + GAP_PX)
        draw.text((x + cell / 2, HEADER_PX / 2 + 1), title, fill=TEXT, font=f_head, anchor="mm")
    for i, item in enumerate(items):
        y0 = HEADER_PX + i * row_h
        draw.text((GAP_PX + 2, y0 + CAPTION_PX / 2), item.label, fill=TEXT, font=f_cap, anchor="lm")
        y = y0 + CAPTION_PX
        cells: list[np.ndarray] = []
        blank = np.empty((cell, cell, 3), dtype=np.uint8)
        blank[:] = BACKGROUND
        cells.append(_fit_image(item.image, cell) if item.image is not None else blank)
        center, extent = framing(item.gt if item.gt is not None else item.pred)
        for cloud, color in ((item.pred, BLUE), (item.gt, ORANGE)):
            for az in azimuths:
                if cloud is None:
                    cells.append(blank)
                    continue
                cells.append(splat(cloud, azimuth=az, elevation=elevation, image_size=cell, extent=extent,
                                   center=center, projection=projection, point_radius=point_radius,
                                   color=color).image)
        for j, arr in enumerate(cells):
            canvas.paste(Image.fromarray(arr), (GAP_PX + j * (cell + GAP_PX), y))
    return np.asarray(canvas)


def png_bytes(image: np.ndarray) -> bytes:
    """(H, W, 3) uint8 -> PNG file bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 image as PNG, atomically."""

    write_bytes(path, png_bytes(image))
    return Path(path)
