"""Safe image loading: every way an image file can be wrong becomes one :class:`~pdmcli.errors.DataError` line.

What is checked, in order, for :func:`load_image`:

1. the path exists and is a file;
2. the file's *content* is an image format Pillow recognises (a text file is refused). The extension is not
   trusted either way: a JPEG named ``.png`` decodes (by content) and is accepted, because the pixels are what
   matters and photo collections often carry wrong extensions;
3. the header's pixel count is at most ``max_pixels`` (a per-call decompression-bomb guard, checked *before*
   any pixel is decoded; Pillow's global ``Image.MAX_IMAGE_PIXELS`` is never changed, and its own hard limit
   is reported as the same error);
4. both sides are at least ``min_side`` pixels (a 1x1 "image" is an export mistake, not a photo);
5. the pixels decode completely (a truncated file is refused; ``ImageFile.LOAD_TRUNCATED_IMAGES`` is not
   touched, so Pillow raises);
6. the mode is converted to the requested one: 16-bit grayscale is scaled to 8 bits by its high byte (the
   same rule Pillow applies to 16-bit RGB PNGs), grayscale / palette / CMYK / bilevel are converted with
   Pillow's conversions, a palette image with a transparent index keeps that transparency in ``"RGBA"``.

EXIF orientation is deliberately *not* applied by :func:`load_image`: dataset annotations (Pix3D's bbox,
img_size) refer to the stored pixel grid. :func:`load_photo` (a user's photo, for ``pdm reconstruct``) runs the
same checks, then applies it (``PIL.ImageOps.exif_transpose``: the pixels as a viewer shows them; an unreadable
EXIF block counts as no orientation) and reports whether the file has an alpha channel.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..errors import DataError

#: Default per-call limit on width x height (64 megapixels: larger than any dataset photo, far below what a
#: crafted PNG can claim).
DEFAULT_MAX_PIXELS = 64_000_000
#: Smallest accepted side, in pixels.
DEFAULT_MIN_SIDE = 8

_MODES = ("RGB", "RGBA", "L")


def _open_checked(path: str | os.PathLike, max_pixels: int, min_side: int, what: str = "image"):
    """Open ``path`` lazily (header only) and run checks 1-4. Returns the unloaded PIL image."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.exists():
        raise DataError(f"{what} {path}: file not found; check the path")
    if not path.is_file():
        raise DataError(f"{what} {path}: not a regular file; pass an image file")
    try:
        with warnings.catch_warnings():
            # Pillow warns between MAX_IMAGE_PIXELS and 2x that; our own limit below is the one that decides.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
    except UnidentifiedImageError:
        raise DataError(f"{what} {path}: not an image file (unrecognised content); pass a PNG or JPEG") from None
    except Image.DecompressionBombError:
        raise DataError(f"{what} {path}: too many pixels (over Pillow's hard limit); "
                        "downscale the image before use") from None
    except (OSError, SyntaxError, ValueError) as err:
        raise DataError(f"{what} {path}: unreadable header ({err}); re-export the image") from None
    w, h = im.size
    if w * h > max_pixels:
        im.close()
        raise DataError(f"{what} {path}: {w}x{h} = {w * h} pixels exceeds the limit of {max_pixels} "
                        "(decompression-bomb guard); downscale the image or raise max_pixels")
    if min(w, h) < min_side:
        im.close()
        raise DataError(f"{what} {path}: {w}x{h} is too small (each side must be >= {min_side} px); "
                        "pass the full-resolution image")
    return im


def _decode(im, path: Path, what: str = "image") -> None:
    """Check 5: decode all pixels now so truncation surfaces here, as a DataError."""
    try:
        im.load()
    except (OSError, SyntaxError, ValueError, EOFError) as err:
        raise DataError(f"{what} {path}: truncated or corrupt pixel data ({err}); re-export or re-download "
                        "the file") from None


def _to_mode(im, mode: str, path: Path, what: str = "image"):
    """Check 6: convert any Pillow mode to ``mode`` ("RGB" | "RGBA" | "L") with 8 bits per channel."""
    from PIL import Image

    src = im.mode
    if src in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
        # 16-bit grayscale (PNG/TIFF); Pillow's own convert("L") would clip at 255 instead of rescaling.
        a = np.asarray(im)
        if src == "I" and (a.min() < 0 or a.max() > 65535):
            raise DataError(f"{what} {path}: 32-bit integer pixels outside the 16-bit range; save it as an "
                            "8- or 16-bit image")
        im = Image.fromarray((a.astype(np.uint32) >> 8).astype(np.uint8), mode="L")
        src = "L"
    elif src == "F":
        raise DataError(f"{what} {path}: floating-point pixels (mode F) have no defined 8-bit range; save it as "
                        "an 8- or 16-bit image")
    if src == mode:
        return im
    if src == "P" and mode == "RGBA":
        return im.convert("RGBA")  # keeps a transparent palette index as alpha
    if src == "P":
        im = im.convert("RGBA" if "transparency" in im.info else "RGB")
        src = im.mode
        if src == mode:
            return im
    if src in ("RGBA", "LA", "PA", "RGBa", "La") and mode == "RGB":
        # Alpha is dropped, not composited: that is what the reference does for R2N2 (docs/design.md §2); callers
        # that need the silhouette ask for "RGBA".
        return (im if src == "RGBA" else im.convert("RGBA")).convert("RGB")
    try:
        return im.convert(mode)
    except (ValueError, OSError) as err:
        raise DataError(f"{what} {path}: cannot convert mode {im.mode} to {mode} ({err}); save it as RGB") from None


def load_image(path: str | os.PathLike, *, mode: str = "RGB", max_pixels: int = DEFAULT_MAX_PIXELS,
               min_side: int = DEFAULT_MIN_SIDE) -> np.ndarray:
    """Load an image file as uint8 pixels.

    Returns (H, W, 3) for ``mode="RGB"``, (H, W, 4) for ``"RGBA"``, (H, W) for ``"L"``.
    Raises :class:`DataError` (one line naming the file and the fix) for every malformed input listed in the
    module docstring; ``ValueError`` for a bad ``mode`` argument.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
    if max_pixels <= 0 or min_side <= 0:
        raise ValueError(f"max_pixels and min_side must be > 0, got {max_pixels}, {min_side}")
    return _load(Path(path), mode, max_pixels, min_side, "image")


def _load(path: Path, mode: str, max_pixels: int, min_side: int, what: str) -> np.ndarray:
    return _load_full(path, mode, max_pixels, min_side, what)[0]


def _load_full(path: Path, mode: str, max_pixels: int, min_side: int, what: str,
               orient: bool = False) -> tuple[np.ndarray, bool, int]:
    """Checks 1-6 (+ the EXIF orientation when ``orient``) -> (pixels, source has alpha, EXIF orientation)."""
    im = _open_checked(path, max_pixels, min_side, what)
    try:
        _decode(im, path, what)
        # Alpha as a channel, or as a transparent palette index / colour key (PNG tRNS), which "RGBA" turns into
        # alpha; 16-bit grey's colour key is not kept (the rescaling above goes through a new image).
        has_alpha = im.mode in ("RGBA", "LA", "PA", "RGBa", "La") or (
            "transparency" in im.info and im.mode in ("P", "L", "RGB"))
        orientation = 1
        src = im
        if orient:
            orientation, src = _exif_oriented(im)
        try:
            out = _to_mode(src, mode, path, what)
            arr = np.asarray(out, dtype=np.uint8).copy()
        finally:
            if src is not im:
                src.close()
    finally:
        im.close()
    return arr, has_alpha, orientation


def _exif_oriented(im) -> tuple[int, Any]:
    """(EXIF orientation 1-8, the image turned upright). An unreadable or out-of-range tag counts as 1."""
    from PIL import ImageOps

    try:
        orientation = int(im.getexif().get(0x0112, 1))
    except Exception:  # a malformed EXIF block: metadata, not pixels; the photo stays as stored
        return 1, im
    if orientation not in range(2, 9):
        return 1, im
    return orientation, ImageOps.exif_transpose(im)


class Photo(NamedTuple):
    """A user's photo as :func:`load_photo` reads it.

    rgb: (H, W, 3) uint8, upright (EXIF orientation applied). alpha: (H, W) uint8, or None when the file has
    no alpha channel (nor a transparent palette index / colour key). orientation: the EXIF orientation tag that
    was applied (1 = none; 6 and 8 swap H and W)."""

    rgb: np.ndarray
    alpha: np.ndarray | None
    orientation: int

    @property
    def rgba(self) -> np.ndarray:
        """(H, W, 4) uint8, alpha 255 where the file has none."""
        a = self.alpha if self.alpha is not None else np.full(self.rgb.shape[:2], 255, np.uint8)
        return np.concatenate([self.rgb, a[..., None]], axis=2)


def load_photo(path: str | os.PathLike, *, max_pixels: int = DEFAULT_MAX_PIXELS,
               min_side: int = DEFAULT_MIN_SIDE) -> Photo:
    """Load a photo (JPEG, PNG, ..., any mode: 16-bit, grey, palette, CMYK) upright, with its alpha if any.

    The checks and conversions of :func:`load_image` (``mode="RGBA"``), then the EXIF orientation (the module
    docstring). Raises :class:`DataError` (one line) for every malformed input."""
    if max_pixels <= 0 or min_side <= 0:
        raise ValueError(f"max_pixels and min_side must be > 0, got {max_pixels}, {min_side}")
    rgba, has_alpha, orientation = _load_full(Path(path), "RGBA", max_pixels, min_side, "image", orient=True)
    alpha = np.ascontiguousarray(rgba[..., 3]) if has_alpha else None
    return Photo(np.ascontiguousarray(rgba[..., :3]), alpha, orientation)


def image_size(path: str | os.PathLike, *, max_pixels: int = DEFAULT_MAX_PIXELS,
               min_side: int = DEFAULT_MIN_SIDE) -> tuple[int, int]:
    """(W, H) from the header only (runs checks 1-4, decodes nothing)."""
    im = _open_checked(Path(path), max_pixels, min_side)
    try:
        return im.size
    finally:
        im.close()


def load_mask(path: str | os.PathLike, size: tuple[int, int] | None = None, *, threshold: int = 128,
              max_pixels: int = DEFAULT_MAX_PIXELS) -> np.ndarray:
    """Load a binary mask as uint8 (H, W) in {0, 1}: a pixel is foreground when its gray value >= threshold.

    size: the expected (H, W) (that of the image the mask belongs to), or None to skip the check.
    Raises DataError for an unreadable file, a size other than ``size`` (naming both, as W x H), or an empty
    mask (no foreground pixel).
    """
    path = Path(path)
    gray = _load(path, "L", max_pixels, DEFAULT_MIN_SIDE, "mask")
    if size is not None:
        h, w = int(size[0]), int(size[1])
        if gray.shape != (h, w):
            raise DataError(f"mask {path}: size {gray.shape[1]}x{gray.shape[0]} (WxH) does not match the image's "
                            f"{w}x{h}; use the mask made for this image")
    mask = (gray >= threshold).astype(np.uint8)
    if not mask.any():
        raise DataError(f"mask {path}: empty (no pixel >= {threshold}); use a mask that covers the object")
    return mask


def crop_square(channels: np.ndarray, crop: Any, fill: int = 0) -> np.ndarray:
    """Crop the square ``crop`` (sub-pixel corner and side, may leave the image: padded with ``fill``) out of
    an (H, W) or (H, W, C) uint8 array and resize it to (out, out) with Pillow's antialiased bilinear filter.
    crop: a :class:`~pdmcli.geometry.cameras.SquareCrop` (x0, y0, side, out_size).
    Output pixel j covers input [x0 + j s, x0 + (j + 1) s), s = side / out, matching ``Camera.crop_resize``."""
    H, W = channels.shape[:2]
    ix0, iy0 = math.floor(crop.x0), math.floor(crop.y0)
    ix1, iy1 = math.ceil(crop.x0 + crop.side), math.ceil(crop.y0 + crop.side)
    canvas = np.full((iy1 - iy0, ix1 - ix0) + channels.shape[2:], fill, dtype=np.uint8)
    # overlap of the canvas with the image, in image coordinates
    sx0, sy0, sx1, sy1 = max(ix0, 0), max(iy0, 0), min(ix1, W), min(iy1, H)
    if sx1 > sx0 and sy1 > sy0:
        canvas[sy0 - iy0:sy1 - iy0, sx0 - ix0:sx1 - ix0] = channels[sy0:sy1, sx0:sx1]
    from PIL import Image

    im = Image.fromarray(canvas)
    box = (crop.x0 - ix0, crop.y0 - iy0, crop.x0 - ix0 + crop.side, crop.y0 - iy0 + crop.side)
    out = im.resize((crop.out_size, crop.out_size), Image.BILINEAR, box=box)
    return np.asarray(out)
