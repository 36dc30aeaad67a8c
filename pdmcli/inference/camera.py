"""The camera of a reconstruction's 224 crop (``pdm reconstruct --camera``).

Given as a JSON file (or its dict) with ``R``, ``T``, ``K`` for the *original* image (OpenCV convention, as in
:mod:`pdmcli.geometry.cameras`), or an R2N2 metadata row ``{"azimuth", "elevation", "distance_ratio"}`` for an
R2N2-style render (the camera of the original image, a square render; cropped like the image), or a
:class:`~pdmcli.geometry.cameras.Camera` of the original image; else (a ShapeNet render's own row aside:
:func:`render_row`) a canonical R2N2 camera (azimuth 0, elevation 30°, distance ratio 0.8). A photo's azimuth
is unknown, so with the canonical camera the reconstruction is expressed in that camera's object frame: its
pose relative to the camera is what the model inferred, the absolute orientation is the canonical camera's.
The model's normalisation is folded in later, by the reconstructor (it lives in the checkpoint).

Every number is checked where it enters, a file's or a render's row alike (one DataError line): finite, numbers
and not true/false, R a rotation, T and K within +-``MAX_CAMERA_VALUE``, the object in front of the camera, the
elevation within +-90 and the azimuth within +-360 degrees, the distance ratio in (0, ``MAX_DISTANCE_RATIO``]. A
render's metadata row that is there but unusable is refused, not replaced by the canonical view.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from ..errors import DataError, clip, option

#: Side in pixels of the crop the model sees (and the image size of its camera).
IMAGE_SIZE = 224

#: The camera used when none is given (an R2N2 metadata row).
CANONICAL_VIEW = {"azimuth": 0.0, "elevation": 30.0, "distance_ratio": 0.8}
#: The largest distance ratio and T / K entry a camera may hold: beyond any real camera (R2N2 rows hold
#: 0.65-0.95, focal lengths are thousands of pixels), and past float32's range a NaN camera.
MAX_DISTANCE_RATIO, MAX_CAMERA_VALUE = 100.0, 1e7
#: Keys a camera file may hold besides the camera's (batch mode's ``<stem>.json``: the photo's category).
NON_CAMERA_KEYS = frozenset({"category"})


def read_camera_file(path: str | Path) -> Any:
    """The parsed JSON of a ``--camera`` file; DataError (one line) when missing or not JSON."""

    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(f"{option('camera')} {path}: not found; pass a JSON file with R, T, K or azimuth/elevation/"
                        "distance_ratio") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"{option('camera')} {path}: not valid JSON ({type(err).__name__}); fix the file") from None


def _check_row(azimuth: float, elevation: float, ratio: float, label: str) -> None:
    """DataError unless an R2N2 row is usable: finite angles, elevation within +-90 degrees, and a positive
    finite distance ratio (the camera in front of the object)."""

    if any(isinstance(v, bool) for v in (azimuth, elevation, ratio)):
        raise DataError(f"{label}: azimuth, elevation and distance_ratio must be numbers, not true/false; fix the "
                        "file")
    if not all(math.isfinite(v) for v in (azimuth, elevation, ratio)):
        raise DataError(f"{label}: azimuth, elevation and distance_ratio must be finite numbers (got "
                        f"{azimuth:g}, {elevation:g}, {ratio:g}); fix the file")
    if ratio <= 0:
        raise DataError(f"{label}: distance_ratio {ratio:g} must be positive (the camera's distance from the "
                        "object; R2N2 rows hold 0.65-0.95); fix the file")
    if abs(elevation) > 90:
        raise DataError(f"{label}: elevation {elevation:g} must be within -90..90 degrees; fix the file")
    if abs(azimuth) > 360 or ratio > MAX_DISTANCE_RATIO:
        raise DataError(f"{label}: azimuth {azimuth:g} must be within -360..360 degrees and distance_ratio "
                        f"{ratio:g} at most {MAX_DISTANCE_RATIO:g}; fix the file")


def _check_matrices(R, T, K, label: str) -> None:
    """DataError unless R, T, K make a camera that sees the object: finite, R a rotation, K with positive
    focal lengths and last row (0, 0, 1), and the object's centre at a positive depth (T_z > 0)."""
    import numpy as np

    if not (np.isfinite(R).all() and np.isfinite(T).all() and np.isfinite(K).all()):
        raise DataError(f"{label}: R, T and K must hold finite numbers (no NaN or inf); fix the file")
    if max(np.abs(T).max(), np.abs(K).max()) > MAX_CAMERA_VALUE:
        raise DataError(f"{label}: T and K must hold values within +-{MAX_CAMERA_VALUE:g} (got up to "
                        f"{max(np.abs(T).max(), np.abs(K).max()):.3g}); fix the file")
    if not (np.allclose(R @ R.T, np.eye(3), atol=1e-3) and np.linalg.det(R) > 0):
        raise DataError(f"{label}: R is not a rotation matrix (orthonormal, determinant +1); fix the file")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1])):
        raise DataError(f"{label}: K must have positive focal lengths fx, fy and last row 0 0 1; fix the file")
    if not T[2] > 0:
        raise DataError(f"{label}: T puts the object at depth {T[2]:g}, not in front of the camera (T_z must be "
                        "positive: the distance along the camera's axis); fix the file")


def _holds_bool(value: Any) -> bool:
    """Whether a JSON value (a number or nested lists) holds a true/false, which numpy would take for 1/0."""
    return isinstance(value, bool) or (isinstance(value, list) and any(_holds_bool(v) for v in value))


def render_row(image: str | Path) -> dict | None:
    """The camera of a ShapeNet-R2N2 render ``.../rendering/NN.png`` given without one: row NN of the
    ``rendering_metadata.txt`` beside it, as an R2N2 row dict (azimuth, elevation, distance_ratio); None for
    any other image (no such file beside it, a stem that is not a view number, a row that cannot be read).
    With it the cloud is in the object's frame (the canonical camera's azimuth 0 is not the render's), and the
    render is shown whole (:func:`is_r2n2_row`)."""
    from pdmcli.data.r2n2 import read_metadata_row

    path = Path(image)
    meta = path.parent / "rendering_metadata.txt"
    if not path.stem.isdigit() or not meta.is_file():
        return None
    # A row that is there but unusable is refused (one line), not replaced by the canonical view.
    try:
        az, el, ratio = read_metadata_row(path.parent, int(path.stem), str(path.parent.parent))
    except DataError as err:
        raise DataError(f"{err.message}; fix the row, or pass {option('camera')}") from None
    _check_row(az, el, ratio, f"{meta} row {int(path.stem)}")
    return {"azimuth": az, "elevation": el, "distance_ratio": ratio}


def is_r2n2_row(camera: dict | Any | None) -> bool:
    """Whether ``camera`` (a camera file's parsed JSON, a Camera or None) is an R2N2 metadata row: azimuth,
    elevation and distance_ratio, no R/T/K."""
    return (isinstance(camera, dict) and {"azimuth", "elevation", "distance_ratio"} <= set(camera)
            and not {"R", "T", "K"} <= set(camera))


def _row_camera(azimuth: float, elevation: float, ratio: float, crop, image_hw: tuple[int, int]):
    """The crop's camera for an R2N2 row of the *original* image: the row's camera for a square frame of side
    max(H, W) centred on the image (the image itself for a render, which is square), then cropped and resized
    like the image (framing shows such a render whole, so this is the row's camera at 224). Taking the row as
    the crop's own camera would be right only for the whole render: a reframed object would be projected at
    the render's scale, its cloud shrunk or grown."""
    import torch

    from pdmcli.geometry.cameras import camera_from_r2n2

    H, W = image_hw
    side = max(H, W)
    x0, y0 = crop.x0 - (side - W) / 2.0, crop.y0 - (side - H) / 2.0
    if x0 == 0 and y0 == 0 and crop.side == side:
        # The whole frame (a render shown whole): the row's camera built at 224 directly, in float64, as the
        # R2N2 loader builds it, so a render and its preprocessed record have the same camera to the last bit.
        return camera_from_r2n2(azimuth, elevation, ratio, image_size=IMAGE_SIZE, dtype=torch.float64)
    cam = camera_from_r2n2(azimuth, elevation, ratio, image_size=side, dtype=torch.float64)
    return cam.crop_resize(x0, y0, crop.side, IMAGE_SIZE)


def crop_camera(camera: str | Path | dict | Any | None, crop, image_hw: tuple[int, int], *,
                label: str | None = None):
    """The :class:`~pdmcli.geometry.cameras.Camera` (batch 1, float64: the normalisation is folded in at that
    precision, as preprocessing does) of the 224 crop ``crop`` (a SquareCrop of an image of ``image_hw`` = (H, W)
    pixels), before folding the normalisation in. ``camera``: None (canonical view), a
    JSON file, its dict, or a Camera of the original image; label: how errors name it (default: the file).
    DataError (one line) for a bad file or values."""
    import numpy as np
    import torch

    from pdmcli.geometry.cameras import Camera, camera_from_r2n2

    if camera is None:
        v = CANONICAL_VIEW
        return camera_from_r2n2(v["azimuth"], v["elevation"], v["distance_ratio"], image_size=IMAGE_SIZE,
                                dtype=torch.float64)
    if isinstance(camera, Camera):
        return camera.to(dtype=torch.float64).crop_resize(crop.x0, crop.y0, crop.side, IMAGE_SIZE)
    label = label or (f"{option('camera')} {camera}" if isinstance(camera, (str, Path)) else "camera")
    data = read_camera_file(camera) if isinstance(camera, (str, Path)) else camera
    try:
        if isinstance(data, dict) and any(_holds_bool(data.get(k)) for k in ("R", "T", "K")):
            raise DataError(f"{label}: R, T and K must hold numbers, not true/false; fix the file")
        if isinstance(data, dict) and {"R", "T", "K"} <= set(data):
            R, T, K = (np.asarray(data[k], dtype=np.float64) for k in ("R", "T", "K"))
            R, T, K = R.reshape(3, 3), T.reshape(3), K.reshape(3, 3)
            _check_matrices(R, T, K, label)
            cam = Camera.from_numpy(R, T, K, image_hw, dtype=torch.float64)
            return cam.crop_resize(crop.x0, crop.y0, crop.side, IMAGE_SIZE)
        if isinstance(data, dict) and {"azimuth", "elevation", "distance_ratio"} <= set(data):
            az, el, ratio = (data[k] if isinstance(data[k], bool) else float(data[k])
                             for k in ("azimuth", "elevation", "distance_ratio"))
            _check_row(az, el, ratio, label)
            return _row_camera(az, el, ratio, crop, image_hw)
    except (TypeError, ValueError, OverflowError) as err:
        raise DataError(f"{label}: bad values ({clip(str(err).splitlines()[0] if str(err) else type(err).__name__)}); "
                        "R and K must be 3x3, T 3 numbers, azimuth / elevation / distance_ratio numbers") from None
    if isinstance(data, dict) and set(data) <= NON_CAMERA_KEYS and data:
        # Batch mode's <stem>.json may hold only the photo's category: the canonical view then.
        return crop_camera(None, crop, image_hw)
    raise DataError(f"{label}: needs keys R, T, K (OpenCV, for the original image) or azimuth, "
                    "elevation, distance_ratio (an R2N2 metadata row)")
