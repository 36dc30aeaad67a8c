"""The camera of a reconstruction's 224 crop (``pdm reconstruct --camera``).

Given as a JSON file (or its dict) with ``R``, ``T``, ``K`` for the *original* image (OpenCV convention, as in
:mod:`pdmcli.geometry.cameras`), or an R2N2 metadata row ``{"azimuth", "elevation", "distance_ratio"}`` for an
R2N2-style render (taken as given for the cropped frame), or a :class:`~pdmcli.geometry.cameras.Camera` of the
original image; else a canonical R2N2 camera (azimuth 0, elevation 30°, distance ratio 0.8). A photo's azimuth
is unknown, so with the canonical camera the reconstruction is expressed in that camera's object frame: its
pose relative to the camera is what the model inferred, the absolute orientation is the canonical camera's.
The model's normalisation is folded in later, by the reconstructor (it lives in the checkpoint).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from .framing import IMAGE_SIZE

#: The camera used when none is given (an R2N2 metadata row).
CANONICAL_VIEW = {"azimuth": 0.0, "elevation": 30.0, "distance_ratio": 0.8}
#: Keys a camera file may hold besides the camera's (batch mode's ``<stem>.json``: the photo's category).
NON_CAMERA_KEYS = frozenset({"category"})


def read_camera_file(path: str | Path) -> Any:
    """The parsed JSON of a ``--camera`` file; DataError (one line) when missing or not JSON."""
    from pdmcli.errors import DataError

    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"--camera {path}: not found; pass a JSON file with R, T, K or azimuth/elevation/"
                        "distance_ratio") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"--camera {path}: not valid JSON ({type(err).__name__}); fix the file") from None


def crop_camera(camera: str | Path | dict | Any | None, crop, image_hw: tuple[int, int]):
    """The :class:`~pdmcli.geometry.cameras.Camera` (batch 1) of the 224 crop ``crop`` (a SquareCrop of an image
    of ``image_hw`` = (H, W) pixels), before folding the normalisation in. ``camera``: None (canonical view), a
    JSON file, its dict, or a Camera of the original image. DataError (one line) for a bad file or values."""
    import numpy as np

    from pdmcli.errors import DataError
    from pdmcli.geometry.cameras import Camera, camera_from_r2n2

    if camera is None:
        v = CANONICAL_VIEW
        return camera_from_r2n2(v["azimuth"], v["elevation"], v["distance_ratio"], image_size=IMAGE_SIZE)
    if isinstance(camera, Camera):
        return camera.crop_resize(crop.x0, crop.y0, crop.side, IMAGE_SIZE)
    label = f"--camera {camera}" if isinstance(camera, (str, Path)) else "camera"
    data = read_camera_file(camera) if isinstance(camera, (str, Path)) else camera
    try:
        if isinstance(data, dict) and {"R", "T", "K"} <= set(data):
            R, T, K = (np.asarray(data[k], dtype=np.float32) for k in ("R", "T", "K"))
            cam = Camera.from_numpy(R.reshape(3, 3), T.reshape(3), K.reshape(3, 3), image_hw)
            return cam.crop_resize(crop.x0, crop.y0, crop.side, IMAGE_SIZE)
        if isinstance(data, dict) and {"azimuth", "elevation", "distance_ratio"} <= set(data):
            return camera_from_r2n2(float(data["azimuth"]), float(data["elevation"]), float(data["distance_ratio"]),
                                    image_size=IMAGE_SIZE)
    except (TypeError, ValueError) as err:
        raise DataError(f"{label}: bad values ({str(err).splitlines()[0][:100]}); R and K must be 3x3, "
                        "T 3 numbers") from None
    if isinstance(data, dict) and set(data) <= NON_CAMERA_KEYS and data:
        # Batch mode's <stem>.json may hold only the photo's category: the canonical view then.
        return crop_camera(None, crop, image_hw)
    raise DataError(f"{label}: needs keys R, T, K (OpenCV, for the original image) or azimuth, "
                    "elevation, distance_ratio (an R2N2 metadata row)")
