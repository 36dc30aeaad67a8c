"""Framing one photo for the model: the object's mask and the square crop around it.

1. the image (PNG/JPEG/..., RGB, RGBA, grey, 16-bit, CMYK, any size) via :func:`pdmcli.imaging.images.load_photo`:
   upright (its EXIF orientation applied, so a ``--mask`` must match the photo as a viewer shows it), with its
   alpha channel if the file has one;
2. the object's mask, the first that applies: a mask (file or array); the alpha channel (foreground where
   alpha > 0) when it is *real* (some pixel below 255; an all-opaque alpha counts as none), or a box
   ``x0,y0,x1,y1`` as a rectangle on such a photo; for a photo without real alpha, the object segmented
   automatically (:func:`pdmcli.imaging.segmentation.segment_object`: GrabCut from the box when one is given, else from
   a border background model; a one-line refusal when it finds nothing or the whole frame), kept in
   :attr:`FramedImage.segmentation` so the caller can say so and save the mask; with ``segment=False``
   (``--no-segment``) the box as a rectangle, else the whole image (with a warning);
3. only the object reaches the model: with ``fill="black"`` (the default) every pixel outside the mask is set
   to black *before* cropping and resizing, which is what the model saw in training on R2N2 renders and mesh
   folders (their transparent background is dropped, not composited, and holds black: docs/design.md §2.1), so
   the same object with the same mask gives the same crop, bit for bit, on any background; ``fill="photo"``
   keeps the photo's pixels (a model trained on Pix3D photos saw their backgrounds);
4. a square crop centred on the mask's bounding box, of side ``max(w, h) / FILL`` (FILL = 0.7: in the R2N2
   renders the object spans about 0.5-0.8 of the frame, so the crop shows it at the size the model was trained
   on), padded with black where it leaves the image, resized to 224 (as preprocessing does for Pix3D); a
   render given with its R2N2 row (``--camera`` azimuth/elevation/distance_ratio) is not reframed: the whole
   image (padded to a square) is resized to 224, as the R2N2 loader does, so the model sees the intrinsics it
   was trained with.

Bad input is a one-line :class:`~pdmcli.errors.UserError` (the messages name ``pdm reconstruct``'s options).
"""

from __future__ import annotations

import math

from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

from ..errors import DataError, UserError, Worded, option
from .camera import IMAGE_SIZE, crop_camera, is_r2n2_row, read_camera_file, render_row

#: Share of the crop's side the object's bounding box spans (see step 3).
FILL = 0.7
#: What fills the pixels outside the mask (step 3): ``black`` (the R2N2 / meshes training renders) or ``photo``.
FILLS = ("black", "photo")


class FramedImage(NamedTuple):
    """One photo framed for the model.

    rgba: (H, W, 4) uint8, the input image. mask: (H, W) uint8 {0, 1}, the object in it. crop: the
    :class:`~pdmcli.geometry.cameras.SquareCrop` of the image the model sees. crop_rgb: (224, 224, 3) uint8, the
    crop the model sees (outside the mask filled, step 3), and crop_mask: (224, 224) bool, the crop of the mask
    (every pixel the object covers at all, as the training masks). camera: the float64 camera of the 224 crop
    (batch 1), before the model's normalisation is folded in (:mod:`pdmcli.inference.camera`). segmentation:
    the :class:`~pdmcli.imaging.segmentation.Segmentation` the mask came from when it was segmented automatically
    (step 2), else None. fill: what filled the pixels outside the mask (:data:`FILLS`). camera_note: a line for the
    user when the camera was not given but found (a render's own R2N2 row), else None. known: the
    :class:`~pdmcli.inference.known_renders.KnownRender` when the image is one of the run's own renders (set by
    :meth:`~pdmcli.inference.reconstructor.Reconstructor.identify`), else None."""

    rgba: Any
    mask: Any
    crop: Any
    crop_rgb: Any
    crop_mask: Any
    camera: Any
    segmentation: Any = None
    fill: str = "black"
    camera_note: str | None = None
    known: Any = None


def parse_bbox(text: str, width: int, height: int) -> tuple[int, int, int, int]:
    """``"x0,y0,x1,y1"`` (pixels, x1/y1 exclusive) -> ints clipped to the image; UserError when malformed or
    empty."""

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 4:
        raise UserError(f"{option('bbox')} {text!r}: expected four numbers x0,y0,x1,y1 in pixels, e.g. "
                        f"{option('bbox')} 10,20,200,220")
    if not all(math.isfinite(v) for v in vals):
        raise UserError(f"{option('bbox')} {text!r}: the numbers must be finite pixels (no nan or inf), e.g. "
                        f"{option('bbox')} 10,20,200,220")
    vals = [min(max(v, -1e9), 1e9) for v in vals]   # far outside any image: clipped to it below
    x0, y0 = max(0, int(round(vals[0]))), max(0, int(round(vals[1])))
    x1, y1 = min(width, int(round(vals[2]))), min(height, int(round(vals[3])))
    if x1 <= x0 or y1 <= y0:
        raise UserError(f"{option('bbox')} {text!r}: empty inside the {width}x{height} image; give x0 < x1 and y0 < y1 "
                        "within the image")
    return x0, y0, x1, y1


def object_mask(rgba, mask: str | Path | Any | None = None, bbox: str | Sequence[float] | None = None,
                warn: Callable[[str], None] | None = None, *, segment: bool = True) -> tuple[Any, Any]:
    """``(mask, segmentation)``: the (H, W) uint8 {0, 1} mask of the object (step 2 of the module docstring)
    and the :class:`~pdmcli.imaging.segmentation.Segmentation` it came from (None unless segmented automatically).

    rgba: (H, W, 4) uint8 (alpha 255 everywhere = no transparency). mask: a mask image file (foreground where
    gray >= 128) or an (H, W) array (foreground where non-zero). bbox: ``"x0,y0,x1,y1"`` or four numbers, in
    pixels, x1/y1 exclusive. segment: segment a photo without real alpha automatically (False: the box as a
    rectangle, else the whole image)."""
    import numpy as np

    from pdmcli.imaging.images import load_mask

    H, W = rgba.shape[:2]
    if isinstance(mask, (str, Path)):
        return load_mask(mask, size=(H, W)), None
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != (H, W):
            raise ValueError(f"mask of shape {m.shape} for an image of {H}x{W}: expected (H, W) = ({H}, {W})")
        if not m.any():
            raise DataError("the mask is empty (no foreground pixel); use a mask that covers the object")
        return (m != 0).astype(np.uint8), None
    alpha = rgba[..., 3]
    has_alpha = bool(alpha.min() < 255)
    box = None
    if bbox is not None:
        # Parsed first, whatever comes next: a malformed or empty box is refused with --bbox's own message.
        text = bbox if isinstance(bbox, str) else ",".join(f"{float(v):g}" for v in bbox)
        box = parse_bbox(text, W, H)
    if box is not None and (has_alpha or not segment):
        x0, y0, x1, y1 = box
        m = np.zeros((H, W), dtype=np.uint8)
        m[y0:y1, x0:x1] = 1
        return m, None
    if has_alpha:
        m = (alpha > 0).astype(np.uint8)
        if not m.any():
            raise DataError(f"the image's alpha channel is empty (fully transparent); pass {option('mask')} or "
                            f"{option('bbox')}")
        return m, None
    if segment:
        from pdmcli.imaging.segmentation import segment_object

        from pdmcli.errors import UserError

        # The photo's pixels only: its (all-opaque) alpha says nothing. UserError (one line) when GrabCut finds
        # no object or the whole frame; it names --mask / --bbox, and here also the way back to the old framing.
        try:
            seg = segment_object(np.ascontiguousarray(rgba[..., :3]), bbox=box)
        except UserError as err:
            old = f"the {option('bbox')} rectangle" if box is not None else "the whole image"
            raise UserError(f"{err.message} (or {option('no_segment')} to frame {old})") from None
        return seg.mask.astype(np.uint8), seg
    if warn is not None:
        warn(Worded(f"no mask (no {option('mask')}, no {option('bbox')}, no transparency, {option('no_segment')}): "
                    "using the whole image as the object's box"))
    return np.ones((H, W), dtype=np.uint8), None


def fill_background(rgb, mask, fill: str = "black"):
    """(H, W, 3) uint8 with the pixels outside ``mask`` ((H, W), non-zero = object) set as ``fill`` says (step 3
    of the module docstring): ``black`` -> 0, ``photo`` -> kept. A new array; ``rgb`` is not changed."""
    import numpy as np

    if fill not in FILLS:
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    rgb = np.asarray(rgb, dtype=np.uint8)
    if fill == "photo":
        return rgb.copy()
    return np.where(np.asarray(mask)[..., None] != 0, rgb, np.uint8(0)).astype(np.uint8)


def square_crop(mask) -> Any:
    """The :class:`~pdmcli.geometry.cameras.SquareCrop` around the bounding box of ``mask`` ((H, W), non-zero =
    object; step 4), of side ``max(w, h) / FILL``, output size 224."""
    import numpy as np

    from pdmcli.geometry.cameras import SquareCrop

    ys, xs = np.nonzero(mask)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x1 - x0, y1 - y0) / FILL
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    return SquareCrop(float(cx - side / 2), float(cy - side / 2), float(side), IMAGE_SIZE)


def whole_square(image_hw: tuple[int, int]) -> Any:
    """The :class:`~pdmcli.geometry.cameras.SquareCrop` of the whole image: a square of side max(H, W) centred on
    it (padded on the short side; a square render is itself), output size 224."""
    from pdmcli.geometry.cameras import SquareCrop

    H, W = image_hw
    side = float(max(H, W))
    return SquareCrop((W - side) / 2.0, (H - side) / 2.0, side, IMAGE_SIZE)


def frame_image(image: str | Path | Any, *, mask: str | Path | Any | None = None,
                bbox: str | Sequence[float] | None = None, camera: str | Path | dict | Any | None = None,
                warn: Callable[[str], None] | None = None, segment: bool = True,
                fill: str = "black") -> FramedImage:
    """Steps 1-4 and the crop's camera: everything about the input that can be refused, without a model.

    image: a file (PNG/JPEG/..., any mode, read safely, EXIF orientation applied) or an (H, W, 3|4) uint8
    array (taken as upright). mask, bbox, segment: see :func:`object_mask`. fill: what the model sees outside
    the mask (:func:`fill_background`; the Reconstructor passes its model's). camera: see
    :func:`pdmcli.inference.camera.crop_camera` (a JSON file, its dict, a
    :class:`~pdmcli.geometry.cameras.Camera` of the upright image, or None: a ShapeNet render's own row
    (:func:`~pdmcli.inference.camera.render_row`), else the canonical view)."""
    import numpy as np

    from pdmcli.imaging.images import crop_square, load_photo

    if isinstance(image, (str, Path)):
        rgba = load_photo(image).rgba
    else:
        rgba = np.asarray(image, dtype=np.uint8)
        if rgba.ndim != 3 or rgba.shape[2] not in (3, 4):
            raise ValueError(f"image of shape {rgba.shape}: expected (H, W, 3) RGB or (H, W, 4) RGBA uint8")
        if rgba.shape[2] == 3:
            rgba = np.concatenate([rgba, np.full(rgba.shape[:2] + (1,), 255, np.uint8)], axis=2)
    if fill not in FILLS:
        raise ValueError(f"fill must be one of {FILLS}, got {fill!r}")
    m, seg = object_mask(rgba, mask, bbox, warn, segment=segment)
    note = None
    if camera is None and isinstance(image, (str, Path)) and (camera := render_row(image)) is not None:
        note = Worded(f"camera: the render's own R2N2 row ({Path(image).parent / 'rendering_metadata.txt'} row "
                f"{int(Path(image).stem)}: azimuth {camera['azimuth']:g}, elevation {camera['elevation']:g}, "
                f"distance ratio {camera['distance_ratio']:g}); {option('camera')} to give another")
    # A render with its R2N2 row is shown whole, as in training: the model learned the R2N2 intrinsics, and a
    # reframed crop (step 4) changes them.
    label = None
    if isinstance(camera, (str, Path)):        # read once: its kind decides the crop, its values the camera
        label, camera = f"{option('camera')} {camera}", read_camera_file(camera)
    crop = whole_square(rgba.shape[:2]) if is_r2n2_row(camera) else square_crop(m)
    cam = crop_camera(camera, crop, rgba.shape[:2], label=label)
    # Filled at the photo's resolution, before the resize mixes neighbouring pixels: the crop then holds no
    # trace of the background (step 3).
    shown = crop_square(fill_background(rgba[..., :3], m, fill), crop)
    # The crop's mask is every pixel the object covers at all, its alpha resized like the image: the rule of
    # the R2N2 loader (the training masks), so a render's crop and its record's mask agree pixel for pixel.
    coverage = np.where(m != 0, rgba[..., 3], np.uint8(0)).astype(np.uint8)
    return FramedImage(rgba, m, crop, shown, crop_square(coverage, crop) > 0, cam, seg, fill, note)
