"""Classical object segmentation for photos that come without a mask: OpenCV's GrabCut, no downloaded weights.

:func:`segment_object` finds the one object of a photo as a binary mask:

1. the image is worked on at most ``max_side`` (384) pixels a side (GrabCut's cost grows with the pixel count;
   the mask only decides the model's 224-pixel square crop), the mask is scaled back at the end;
2. GrabCut is initialised from a rectangle: ``bbox`` when given (outside it is sure background, inside probable
   foreground, OpenCV's ``GC_INIT_WITH_RECT`` rule), else from a *border model*: a band ``border`` (3 %) of the
   shorter side wide along the frame's edges is sure background and the rest probable foreground, i.e. the
   photographer's assumption that the object sits inside the frame on a background that reaches the edges. A
   ``bbox`` that leaves no pixel outside it (the whole frame) gets the same band as *probable* background, so the
   background colour model has samples and the object may still reach the edges;
3. GrabCut runs ``iterations`` rounds (colour GMMs + a min cut), with OpenCV's RNG seeded (``cv2.setRNGSeed``)
   so that its k-means initialisation, hence the mask, is the same for the same input;
4. the foreground (sure + probable) keeps only its largest 8-connected component, and its small holes
   (background enclosed by the object, under ``HOLE_FRACTION`` of its area) are filled: a photo's stray
   background blobs and speckles inside a textured object are both GrabCut errors; larger holes are real (the
   gaps between a chair's back slats) and stay;
5. refused with a one-line :class:`~pdmcli.errors.UserError` naming ``--mask`` / ``--bbox`` when the result is
   *empty* (under ``min_fraction`` of the frame: a blank photo, an object GrabCut cannot tell from the
   background, or an object running off the edges, whose colours then make the background model) or *covers
   the frame* (at least ``max_fraction`` of what the border band leaves: the object fills the photo up to a thin
   margin, or the background model failed; either way the crop it would give is the whole image).

6. *doubtful* results are kept but flagged (:attr:`Segmentation.warnings`, one reason each; the caller prints one
   warning line naming ``--bbox`` / ``--mask``): a mask over ``SUSPICIOUS_FRACTION`` (50 %) of the frame (the
   background joined the object more often than an object fills half a photo), one that reaches the border
   band on two or more sides (the border model's mask is then bounded by the band, not by the object: it runs
   off the frame or swallowed the floor and walls), or other large foreground regions that step 4 dropped
   (GrabCut found several objects; the largest was kept).

Known limits (classical colour models, no learnt prior): background regions of a colour the border never shows
(a picture on the wall behind the object) can join the object when they touch it, and an object of the
background's colours loses those parts; ``--bbox`` helps with the first, ``--mask`` with both.

Deterministic for a given input and ``seed`` (step 3); OpenCV (``opencv-python-headless``) is imported only
inside :func:`segment_object`.
"""

from __future__ import annotations

import io
from typing import Any, NamedTuple, Sequence

from ..errors import UserError, option

#: Width of the border band (share of the shorter side) the border model takes as background.
BORDER = 0.03
#: Largest side, in pixels, GrabCut works at (step 1): its cost grows with the pixel count, and a larger photo is
#: segmented downscaled so that one photo takes seconds, not minutes, on one CPU core.
MAX_SIDE = 384
#: Below this share of the frame the foreground counts as empty (step 5).
MIN_FRACTION = 0.002
#: Holes (enclosed background) smaller than this share of the object's area are filled (step 4).
HOLE_FRACTION = 0.01
#: At or above this share of the area inside the border band the foreground covers the frame (step 5).
MAX_FRACTION = 0.9
#: Above this share of the frame a mask is flagged as doubtful (step 6).
SUSPICIOUS_FRACTION = 0.5
#: A dropped foreground region is "large" (step 6) from this share of the kept one's area (and 1 % of the frame).
LARGE_COMPONENT = 0.2


class Segmentation(NamedTuple):
    """The object found in a photo.

    mask: (H, W) bool, the object. bbox: (x0, y0, x1, y1) ints, the mask's bounding box in pixels (x1, y1
    exclusive, as ``--bbox``). method: how GrabCut was initialised, ``"grabcut-bbox"`` or ``"grabcut-border"``.
    foreground_fraction: the mask's share of the frame, in (0, 1). warnings: why the mask looks doubtful (step 6
    of the module docstring; empty when it does not), e.g. ``"57.5 % of the frame"``."""

    mask: Any
    bbox: tuple[int, int, int, int]
    method: str
    foreground_fraction: float
    warnings: tuple[str, ...] = ()

    def describe(self) -> str:
        """One line for the user: what was segmented, from what, how much of the frame."""
        init = f"the given {option('bbox')}" if self.method == "grabcut-bbox" else "a border background model"
        x0, y0, x1, y1 = self.bbox
        return (f"no mask given and no transparency: segmented the object with GrabCut from {init} "
                f"({100 * self.foreground_fraction:.1f} % of the frame, box {x0},{y0},{x1},{y1})")

    def doubt(self) -> str | None:
        """The reasons of :attr:`warnings` as one clause (``"57.5 % of the frame; it reaches 3 edges of the
        frame"``), or None when the mask does not look doubtful."""
        return "; ".join(self.warnings) if self.warnings else None


def _band(H: int, W: int, border: float) -> int:
    """Width in pixels of the border band of an H x W frame (at least 1, leaving at least 1 pixel inside)."""
    return int(min(max(1, round(border * min(H, W))), (min(H, W) - 1) // 2))


def _largest_component_filled(fg, hole_fraction: float = HOLE_FRACTION) -> Any:
    """(H, W) bool -> its largest 8-connected component with its small holes filled (step 4).

    A hole is a 4-connected background region the object encloses; it is filled when its area is below
    ``hole_fraction`` of the component's (larger ones are real: the gaps of a chair's back, under a table's
    frame)."""
    import cv2
    import numpy as np

    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(fg, dtype=bool)
    # Label 0 is the background; ties go to the lowest label (np.argmax), so the choice is deterministic.
    keep = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    obj = labels == keep
    # Background regions (4-connected, the dual of the object's 8-connectivity) not touching the frame's edge.
    m, bl, bstats, _ = cv2.connectedComponentsWithStats((~obj).astype(np.uint8), connectivity=4)
    edge = np.unique(np.concatenate([bl[0], bl[-1], bl[:, 0], bl[:, -1]]))
    small = bstats[:, cv2.CC_STAT_AREA] < hole_fraction * stats[keep, cv2.CC_STAT_AREA]
    small[0] = False  # label 0 of the inverse is the object itself
    small[edge] = False
    return obj | small[bl]


def segment_object(image, bbox: Sequence[float] | None = None, *, iterations: int = 5, seed: int = 0,
                   border: float = BORDER, max_side: int = MAX_SIDE, min_fraction: float = MIN_FRACTION,
                   max_fraction: float = MAX_FRACTION) -> Segmentation:
    """Segment the one object of a photo with GrabCut (steps 1-5 of the module docstring).

    image: (H, W, 3) uint8 RGB. bbox: None (border model) or (x0, y0, x1, y1) pixels, x1/y1 exclusive, clipped to
    the image. iterations: GrabCut rounds (>= 1). seed: OpenCV's RNG seed. border, max_side, min_fraction,
    max_fraction: see the module constants.
    Raises UserError (one line) for an empty bbox, an empty or frame-filling result; ValueError for a bad array
    or argument.
    """
    import numpy as np

    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB, got {img.shape} {img.dtype}")
    if iterations < 1 or max_side < 8 or not 0.0 < border < 0.5 or not 0.0 <= min_fraction < max_fraction <= 1.0:
        raise ValueError(f"bad arguments: iterations={iterations}, max_side={max_side}, border={border}, "
                         f"min_fraction={min_fraction}, max_fraction={max_fraction}")
    H, W = img.shape[:2]
    if min(H, W) < 8:
        raise ValueError(f"image of {W}x{H} pixels is too small to segment (each side must be >= 8)")
    import cv2

    # Step 1: the working resolution.
    scale = min(1.0, max_side / max(H, W))
    h, w = max(8, int(round(H * scale))), max(8, int(round(W * scale)))
    work = img if (h, w) == (H, W) else cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    sx, sy = w / W, h / H

    # Step 2: the initial labels.
    band = _band(h, w, border)
    init = np.full((h, w), cv2.GC_BGD, np.uint8)
    if bbox is None:
        method = "grabcut-border"
        init[band:h - band, band:w - band] = cv2.GC_PR_FGD
    else:
        method = "grabcut-bbox"
        x0, y0, x1, y1 = (float(v) for v in bbox)
        X0, Y0 = max(0, int(round(x0))), max(0, int(round(y0)))
        X1, Y1 = min(W, int(round(x1))), min(H, int(round(y1)))
        if X1 <= X0 or Y1 <= Y0:
            raise UserError(f"{option('bbox')} {x0:g},{y0:g},{x1:g},{y1:g}: empty inside the {W}x{H} image; give x0 < "
                            "x1 and y0 < y1 within the image")
        c0, r0 = int(np.floor(X0 * sx)), int(np.floor(Y0 * sy))
        c1, r1 = max(c0 + 1, int(np.ceil(X1 * sx))), max(r0 + 1, int(np.ceil(Y1 * sy)))
        init[r0:r1, c0:c1] = cv2.GC_PR_FGD
        if (init == cv2.GC_BGD).sum() < 64:
            # (Almost) no pixel outside the box: GrabCut needs background samples; the border band becomes
            # *probable* background (learnt from, yet free to turn foreground).
            inner = np.zeros((h, w), bool)
            inner[band:h - band, band:w - band] = True
            init[(init == cv2.GC_PR_FGD) & ~inner] = cv2.GC_PR_BGD

    # Step 3: GrabCut, seeded.
    cv2.setRNGSeed(int(seed))
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    labels = init.copy()
    try:
        cv2.grabCut(np.ascontiguousarray(work[..., ::-1]), labels, None, bgd, fgd, int(iterations),
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error as err:
        # e.g. too few distinct colours for the GMMs' k-means: no object GrabCut could separate.
        detail = " ".join(str(err).split())[-120:]
        raise UserError(f"automatic segmentation failed (GrabCut: {detail}); pass {option('mask')} FILE or "
                        f"{option('bbox')} x0,y0,x1,y1") from None
    fg = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
    dropped = _large_others(fg)

    # Step 4 (at the working resolution, then once more after scaling back: resizing can split a thin part).
    fg = _largest_component_filled(fg)
    if (h, w) != (H, W) and fg.any():
        up = cv2.resize(fg.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
        fg = _largest_component_filled(up >= 0.5)

    # Step 5: refuse the empty and the frame-filling.
    frac = float(fg.mean())
    if frac < min_fraction:
        raise UserError(f"automatic segmentation found no object (foreground {100 * frac:.2f} % of the frame: a "
                        "blank image, an object indistinguishable from its background, or one that runs off the "
                        f"frame's edges); pass {option('mask')} FILE or {option('bbox')} x0,y0,x1,y1")
    B = _band(H, W, border)
    inside = (H - 2 * B) * (W - 2 * B)
    if fg.sum() >= max_fraction * inside:
        raise UserError(f"automatic segmentation covers the whole frame ({100 * frac:.1f} % of it: the object "
                        f"fills the photo or its background is not at the edges); pass {option('mask')} FILE or "
                        f"{option('bbox')} x0,y0,x1,y1")
    ys, xs = np.nonzero(fg)
    box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    # Reaching the band: within a pixel of it at the working resolution (scaled back to the photo's).
    reach = B + int(np.ceil(1.0 / scale)) + 1 if bbox is None else None
    return Segmentation(fg, box, method, frac, _doubts(fg, frac, reach, dropped))


def _large_others(fg) -> int:
    """How many 8-connected foreground regions besides the largest are large (step 6): at least
    ``LARGE_COMPONENT`` of the largest's area and 1 % of the frame."""
    import cv2
    import numpy as np

    n, _, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    if n <= 2:
        return 0
    areas = np.sort(stats[1:, cv2.CC_STAT_AREA])[::-1]
    floor = max(LARGE_COMPONENT * areas[0], 0.01 * fg.size)
    return int((areas[1:] >= floor).sum())


def _doubts(fg, fraction: float, reach: int | None, dropped: int) -> tuple[str, ...]:
    """The reasons the mask ``fg`` (H, W) bool looks doubtful (step 6). reach: with the border model, how many
    pixels from the frame's edge count as reaching the border band (on two or more sides: a reason); None for
    a ``--bbox`` (a tight box touches the object on every side)."""
    out = []
    if fraction > SUSPICIOUS_FRACTION:
        out.append(f"{100 * fraction:.1f} % of the frame")
    if reach is not None:
        H, W = fg.shape
        sides = sum(bool(part.any()) for part in (fg[:reach], fg[H - reach:], fg[:, :reach], fg[:, W - reach:]))
        if sides >= 2:
            out.append(f"it reaches {sides} edges of the frame")
    if dropped:
        out.append(f"{dropped} other large region{'s' if dropped > 1 else ''} left out")
    return tuple(out)


def mask_png_bytes(mask) -> bytes:
    """(H, W) bool / {0, 1} mask -> an 8-bit grey PNG (object 255, background 0) that ``--mask`` reads back."""

    import numpy as np
    from PIL import Image

    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got {m.shape}")
    buf = io.BytesIO()
    Image.fromarray(np.where(m != 0, 255, 0).astype(np.uint8), mode="L").save(buf, format="PNG")
    return buf.getvalue()
