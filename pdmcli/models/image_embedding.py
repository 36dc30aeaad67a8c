"""A global image embedding (``model.image_embedding``, not in the paper): image (+ mask) -> one vector per
image, added to the timestep embedding like the category embedding, so every block's adaLN sees it.

Projection conditioning (:mod:`pdmcli.models.conditioning`) tells a point what the pixel under it shows; at
large t the points are spread at random, so that says little about *which* shape the image shows. This code
gives each block the whole silhouette at once: ImageNet-normalised RGB and the mask, average-pooled to 64 x 64,
four stride-2 conv + GroupNorm + SiLU stages (width w, 2w, 4w, 4w), a 4 x 4 average pool that keeps the
layout, then a linear layer to the model width.

images (B, 3, H, W) in [0, 1], mask (B, 1, H, W) | None -> (B, dim).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .encoders import ImageNetNormalize


class GlobalImageEmbedding(nn.Module):
    """See the module docstring. in_channels: 3 (RGB) or 4 (RGB + mask); width: w; dim: output width."""

    def __init__(self, in_channels: int, dim: int, width: int = 32) -> None:
        super().__init__()
        if in_channels not in (3, 4):
            raise ValueError(f"GlobalImageEmbedding: in_channels must be 3 or 4, got {in_channels}")
        self.in_channels = in_channels
        widths = [in_channels, width, 2 * width, 4 * width, 4 * width]
        layers: list[nn.Module] = []
        for c_in, c_out in zip(widths[:-1], widths[1:]):
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(min(8, c_out), c_out), nn.SiLU()]
        self.convs = nn.Sequential(*layers)
        self.normalize = ImageNetNormalize()
        self.out = nn.Linear(4 * width * 16, dim)
        nn.init.normal_(self.out.weight, std=0.02)
        nn.init.zeros_(self.out.bias)

    def forward(self, images: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"GlobalImageEmbedding: images must be (B, 3, H, W), got {tuple(images.shape)}")
        x = self.normalize(images)
        if self.in_channels == 4:
            if mask is None or mask.shape != (images.shape[0], 1, *images.shape[-2:]):
                raise ValueError("GlobalImageEmbedding: a mask (B, 1, H, W) is needed with in_channels=4")
            x = torch.cat([x, mask.to(x.dtype)], dim=1)
        x = F.adaptive_avg_pool2d(x, 64)
        x = F.adaptive_avg_pool2d(self.convs(x), 4)                     # (B, 4w, 4, 4)
        return self.out(x.flatten(1))
