"""The preview ``pdm reconstruct`` writes beside its cloud: the crop | the reconstruction from two views."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from ..atomic import write_bytes

#: Azimuths (degrees) of the two views of the cloud, at 20 degrees elevation.
VIEWS = (30.0, 120.0)


def preview_image(crop_rgb, points) -> Any:
    """(S, 3 S, 3) uint8: ``crop_rgb`` ((S, S, 3) uint8, the crop the model saw) beside two splatted views of
    ``points`` ((N, 3), framed on the cloud itself)."""
    import numpy as np

    from .splat import framing, splat

    crop = np.asarray(crop_rgb, dtype=np.uint8)
    pts = np.asarray(points, dtype=np.float32)
    center, extent = framing(pts)
    views = [splat(pts, azimuth=az, elevation=20.0, image_size=crop.shape[0], extent=extent, center=center).image
             for az in VIEWS]
    return np.concatenate([crop] + views, axis=1)


def write_preview(path: str | Path, crop_rgb, points) -> None:
    """:func:`preview_image` as a PNG at ``path`` (atomic write)."""

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(preview_image(crop_rgb, points)).save(buf, format="PNG")
    write_bytes(Path(path), buf.getvalue())
