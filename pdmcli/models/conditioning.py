"""Conditioning: the :class:`Condition` a caller passes to the model, and the per-point input built from it.

Per-point input X_f (B, N, 3 + F) = [xyz, projected image channels], the image channels being, in order:
RGB (3; ImageNet-normalised, or ``rgb_norm: pc2`` (x - 0.5) / 0.5 as PC^2 and the reference), encoder features
(C, none for ``encoder: none``), the mask (1, ``use_mask``) and the mask's distance transform (1,
``use_distance_transform``: Euclidean distance in pixels from each pixel to the nearest foreground pixel,
divided by max(H, W); 0 on the object). They are stacked into one image and projected with
:func:`pdmcli.geometry.projection.project_features` (PC^2's visible-point rule: hidden, off-image and
behind-camera points get zeros; ``feature_sampling`` picks its mode, ``bilinear`` or the reference's
``zbuffer``). With ``feature_resolution: native`` the encoder's features keep their own resolution: the
image channels are then three maps (RGB, features, mask channels), projected with one visibility test and
concatenated in the same order. The prior (``conditioning: none``) uses xyz only.
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple, Sequence

import torch

from pdmcli.geometry.cameras import Camera
from pdmcli.geometry.projection import geometry_dtype, project_features

from .config import ModelConfig
from .encoders import ImageNetNormalize


class Condition(NamedTuple):
    """What the denoiser is conditioned on.

    images: (B, 3, H, W) in [0, 1]. features: (B, C, H, W) from ``PDM.encode_image`` ((B, C, h, w) with
    ``feature_resolution: native``) or None (then the model encodes ``images`` itself). camera: B cameras of
    the (H, W) image. mask: (B, 1, H, W) in {0, 1} or None.
    category: (B,) int64 or None; a value of -1 withholds the category of that sample (its embedding is zero,
    as in training with ``train.category_drop``). distance: (B, 1, H, W) the mask's normalised distance
    transform from :func:`mask_distance`, or None (then it is computed from ``mask`` on every call; a sampler
    fills it once). keep_image: (B,) bool or None (all kept): False withholds that sample's image, i.e. every
    projected channel is zero, as in training with ``train.image_drop`` (the unconditional branch of image
    guidance, and the "image withheld" reference). The prior needs only ``category`` (or no Condition at all).
    """

    images: torch.Tensor | None = None
    features: torch.Tensor | None = None
    camera: Camera | None = None
    mask: torch.Tensor | None = None
    category: torch.Tensor | None = None
    distance: torch.Tensor | None = None
    keep_image: torch.Tensor | None = None


def condition_from_batch(batch: Mapping[str, Any], *, conditioning: str, use_category: bool,
                         features: torch.Tensor | None = None, drops: Any = None) -> "Condition | None":
    """The model's ``Condition`` for a collated batch (already on the model's device).

    conditioning ``image``: images (B,3,H,W), features (from ``model.encode_image``, or None to be filled),
    camera, mask (B,1,H,W), category (B,) when ``use_category``. ``none`` (the prior): None, or a Condition with
    only ``category`` when ``use_category``. drops: samples whose image (``keep_image`` False) or category
    (set to -1) is withheld (:func:`pdmcli.train.batches.draw_condition_drops`: ``keep_image``,
    ``keep_category`` (B,) bool).
    """
    category = batch.get("category") if use_category else None
    if category is not None and drops is not None:
        category = torch.where(drops.keep_category, category, torch.full_like(category, -1))
    if conditioning == "none" and category is None:
        return None
    if conditioning == "none":
        return Condition(images=None, features=None, camera=None, mask=None, category=category)
    return Condition(images=batch["image"], features=features, camera=batch["camera"], mask=batch.get("mask"),
                     category=category, keep_image=None if drops is None else drops.keep_image)


def image_channels(cfg: ModelConfig, encoder_channels: int) -> int:
    """Number of projected image channels F (0 for the prior)."""
    if cfg.conditioning == "none":
        return 0
    return 3 + encoder_channels + int(cfg.use_mask) + int(cfg.use_distance_transform)


def conditioning_image(cfg: ModelConfig, cond: Condition, features: torch.Tensor | None,
                       normalize: ImageNetNormalize | None = None) -> tuple[torch.Tensor, ...]:
    """The image channels described in the module docstring, as maps that each cover the image: one (B, F, H, W)
    stack, or with ``feature_resolution: native`` and features (B, C, h, w) three maps, RGB (B, 3, H, W), the
    features, the mask channels (B, F - 3 - C, H, W; absent without them), F channels in all. normalize: the
    model's :class:`~pdmcli.models.encoders.ImageNetNormalize` (its constants already on the device; a new
    one, uploaded at this call, when None)."""
    if cond.images is None or cond.camera is None:
        raise ValueError("conditioning: an image-conditioned model needs Condition.images and Condition.camera")
    images = cond.images
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"conditioning: images must be (B, 3, H, W), got {tuple(images.shape)}")
    size = tuple(images.shape[-2:])
    channels = [(normalize or ImageNetNormalize().to(images.device))(images) if cfg.rgb_norm == "imagenet"
                else (images - 0.5) / 0.5]
    native = cfg.feature_resolution == "native"
    if features is not None:
        if features.ndim != 4 or features.shape[0] != images.shape[0] or (
                not native and tuple(features.shape[-2:]) != size):
            want = "h, w" if native else f"{size[0]}, {size[1]}"
            raise ValueError(f"conditioning: features must be (B, C, {want}), got {tuple(features.shape)}")
        channels.append(features.to(images.dtype))
    if cfg.use_mask or cfg.use_distance_transform:
        if cond.mask is None or cond.mask.shape != (images.shape[0], 1, *size):
            raise ValueError(f"conditioning: use_mask/use_distance_transform need Condition.mask "
                             f"(B, 1, {size[0]}, {size[1]}), got {None if cond.mask is None else tuple(cond.mask.shape)}")
        mask = cond.mask.to(images.dtype)
        if cfg.use_mask:
            channels.append(mask)
        if cfg.use_distance_transform:
            channels.append(cond.distance.to(images.dtype) if cond.distance is not None else mask_distance(mask))
    if native and features is not None:
        # The features alone at their resolution; the full-size channels beside them (no (B, C, H, W) map).
        rest = channels[2:]
        return (channels[0], channels[1], *([torch.cat(rest, dim=1)] if rest else []))
    return (torch.cat(channels, dim=1),)


def mask_distance(mask: torch.Tensor) -> torch.Tensor:
    """The distance-transform channel: mask (B, 1, H, W) -> (B, 1, H, W), pixels to the nearest foreground
    pixel divided by max(H, W)."""
    return distance_transform(mask[:, 0] > 0.5)[:, None] / max(mask.shape[-2:])


def point_inputs(cfg: ModelConfig, points: torch.Tensor, image: torch.Tensor | Sequence[torch.Tensor] | None,
                 camera: Camera | None) -> torch.Tensor:
    """points (B, N, 3), the conditioning image (B, F, H, W) or the maps of :func:`conditioning_image` (the
    first at the camera's (H, W); F channels in all) | None -> X_f (B, N, 3 + F)."""
    if image is None:
        return points
    maps = [image] if isinstance(image, torch.Tensor) else list(image)
    if camera is None or tuple(camera.image_size) != tuple(maps[0].shape[-2:]):
        raise ValueError(f"conditioning: camera image_size {None if camera is None else camera.image_size} "
                         f"must match the image {tuple(maps[0].shape[-2:])}")
    # The camera stays in float32 (at least) even for half-precision points: project_features computes the
    # projection and its z-test in float32 under any autocast, and a bf16 camera would already have lost it.
    projected = project_features(points, camera.to(points.device, geometry_dtype(points.dtype)),
                                 [m.to(points.dtype) for m in maps], radius_ndc=cfg.splat_radius_ndc,
                                 mode=cfg.feature_sampling).features
    return torch.cat([points, projected.to(points.dtype)], dim=-1)


def distance_transform(foreground: torch.Tensor) -> torch.Tensor:
    """Exact Euclidean distance (pixels) from every pixel to the nearest foreground pixel.

    foreground: (B, H, W) bool -> (B, H, W) float32; 0 on the foreground; an image without foreground gets
    H + W everywhere. Separable: nearest foreground along each row (two running scans), then the exact
    minimum over rows, min_k (g(k, j)^2 + (i - k)^2).
    """
    if foreground.ndim != 3:
        raise ValueError(f"distance_transform: foreground must be (B, H, W), got {tuple(foreground.shape)}")
    batch, H, W = foreground.shape
    far = float(H + W)
    cols = torch.arange(W, device=foreground.device, dtype=torch.float32).expand(batch, H, W)
    left = torch.where(foreground, cols, torch.full_like(cols, -far)).cummax(dim=-1).values
    right = torch.where(foreground, cols, torch.full_like(cols, 2 * far)).flip(-1).cummin(dim=-1).values.flip(-1)
    row_dist = torch.minimum(cols - left, right - cols).clamp_max(far)            # (B, H, W)
    rows = torch.arange(H, device=foreground.device, dtype=torch.float32)
    offsets = (rows[:, None] - rows[None, :]).square()                           # (H_i, H_k)
    out = torch.empty(batch, H, W, device=foreground.device)
    for b in range(batch):  # (H, H, W) per image keeps the memory at H^2 W
        out[b] = (row_dist[b].square()[None] + offsets[:, :, None]).amin(dim=1)
    return out.sqrt().clamp_max(far)
