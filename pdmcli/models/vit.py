"""A plain Vision Transformer whose parameters carry timm's ``VisionTransformer`` names, and the reading of
ViT checkpoints (MSN's release files, timm state dicts) into those names.

Why our own ViT: the reference encoder is timm's ``VisionTransformer`` (ViT-S/16, MSN weights), but timm
imports torchvision, which does not install against every torch build (a CPU torch here). :class:`ViT` is the
same network -- pre-norm blocks ``x + attn(norm1(x))``, ``x + mlp(norm2(x))``, exact-erf GELU, LayerNorm eps
1e-6, a class token and learned absolute position embeddings -- with the same parameter names
(``patch_embed.proj``, ``cls_token``, ``pos_embed``, ``blocks.{i}.norm1`` / ``attn.qkv`` / ``attn.proj`` /
``norm2`` / ``mlp.fc1`` / ``mlp.fc2``, ``norm``), so one state dict loads into either;
:func:`build_vit` picks timm's when it imports.

Checkpoint layouts read by :func:`vit_state_dict`:

* MSN release (``vits16_800ep.pth.tar`` of facebookresearch/msn): the EMA target network under
  ``target_encoder``, keys prefixed ``module.`` (DistributedDataParallel), plus an ``fc.`` projection head
  that the features do not use -- dropped, as the reference PDM / PC^2 code drops it;
* MAE/DeiT release files (weights under ``model``), ``{"state_dict": ...}``, and timm's plain state dicts;
  a classifier ``head.`` / ``fc_norm.`` is dropped (the backbone has no head).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import torch
import torch.nn as nn
import torch.nn.functional as F

from pdmcli.errors import CheckpointError

#: ``model.encoder_size`` -> (embed_dim, depth, num_heads): the DeiT/timm ViT widths (MSN released S, B, L).
VIT_SIZES: dict[str, tuple[int, int, int]] = {
    "tiny": (192, 12, 3), "small": (384, 12, 6), "base": (768, 12, 12), "large": (1024, 24, 16)}

#: key prefixes of heads that the patch features never use (MSN's projection head, a classifier)
_HEAD_PREFIXES = ("fc.", "head.", "fc_norm.", "head_drop.")


@dataclass(frozen=True)
class ViTSpec:
    """Shape of a ViT. ``grid``: the (h, w) patch grid its ``pos_embed`` is stored for (14 x 14 for a
    224-pixel ViT-*/16); other image sizes resample it at run time (:func:`resample_pos_embed`)."""

    embed_dim: int
    depth: int
    num_heads: int
    patch_size: int = 16
    grid: tuple[int, int] = (14, 14)
    mlp_ratio: float = 4.0

    @classmethod
    def named(cls, size: str, patch_size: int = 16, grid: tuple[int, int] = (14, 14)) -> "ViTSpec":
        """The spec of ``model.encoder_size`` ``size`` (see :data:`VIT_SIZES`)."""
        if size not in VIT_SIZES:
            raise ValueError(f"ViTSpec: size {size!r} is not one of {', '.join(VIT_SIZES)}")
        dim, depth, heads = VIT_SIZES[size]
        return cls(dim, depth, heads, patch_size, tuple(grid))

    def __post_init__(self) -> None:
        if min(self.embed_dim, self.depth, self.num_heads, self.patch_size, *self.grid) <= 0:
            raise ValueError(f"ViTSpec: sizes must be positive, got {self}")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"ViTSpec: embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")


def resample_pos_embed(pos_embed: torch.Tensor, new_grid: tuple[int, int], old_grid: tuple[int, int] | None = None,
                       num_prefix_tokens: int = 1) -> torch.Tensor:
    """Position embedding (1, P + h*w, C) for an (h, w) grid -> (1, P + H*W, C) for ``new_grid`` (H, W).

    As timm's ``resample_abs_pos_embed`` (what timm's ViT does with ``dynamic_img_size``): the P prefix
    (class) tokens are kept, the grid part is resized as a (C, h, w) image, bicubic with antialias (PyTorch's
    PIL-style kernel, a = -0.5, weights renormalised at the borders; align_corners False), in fp32.
    ``old_grid`` None: a square grid. The input itself when the grids agree -- always for the reference,
    224-pixel images and a /16 ViT trained at 224. (The reference code calls timm's older
    ``resize_pos_embed``, bicubic without antialias, a = -0.75; the two differ only when a grid changes.)"""
    if pos_embed.ndim != 3 or pos_embed.shape[0] != 1:
        raise ValueError(f"resample_pos_embed: pos_embed must be (1, T, C), got {tuple(pos_embed.shape)}")
    n_grid = pos_embed.shape[1] - num_prefix_tokens
    if old_grid is None:
        side = math.isqrt(max(n_grid, 0))
        if side * side != n_grid:
            raise ValueError(f"resample_pos_embed: {n_grid} grid tokens are not a square grid; give old_grid")
        old_grid = (side, side)
    if old_grid[0] * old_grid[1] != n_grid:
        raise ValueError(f"resample_pos_embed: old_grid {tuple(old_grid)} does not hold {n_grid} tokens")
    if tuple(new_grid) == tuple(old_grid):
        return pos_embed
    prefix, grid = pos_embed[:, :num_prefix_tokens], pos_embed[:, num_prefix_tokens:]
    dim = pos_embed.shape[-1]
    grid = grid.float().reshape(1, old_grid[0], old_grid[1], dim).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=tuple(new_grid), mode="bicubic", align_corners=False, antialias=True)
    grid = grid.permute(0, 2, 3, 1).reshape(1, new_grid[0] * new_grid[1], dim).to(pos_embed.dtype)
    return torch.cat([prefix, grid], dim=1)


class PatchEmbed(nn.Module):
    """images (B, 3, H, W) -> patch tokens (B, h*w, C), h = H / p, w = W / p (``proj``: a p x p conv, stride p)."""

    def __init__(self, patch_size: int, embed_dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(3, embed_dim, patch_size, patch_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention, tokens (B, T, C) -> (B, T, C); one ``qkv`` projection (with bias)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C = x.shape
        q, k, v = self.qkv(x).reshape(B, T, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)                   # (B, heads, T, C / heads), scale 1/sqrt(d)
        return self.proj(out.transpose(1, 2).reshape(B, T, C))


class Mlp(nn.Module):
    """fc1 -> GELU (erf) -> fc2, (B, T, C) -> (B, T, C)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block, (B, T, C) -> (B, T, C)."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class ViT(nn.Module):
    """The ViT of ``spec``, without a head. :meth:`forward_features`: images (B, 3, H, W), H and W multiples
    of the patch size -> tokens (B, 1 + h*w, C) after the final ``norm``, the class token first."""

    num_prefix_tokens = 1

    def __init__(self, spec: ViTSpec) -> None:
        super().__init__()
        self.spec = spec
        C = spec.embed_dim
        self.patch_embed = PatchEmbed(spec.patch_size, C)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, C))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + spec.grid[0] * spec.grid[1], C))
        self.blocks = nn.Sequential(*(Block(C, spec.num_heads, spec.mlp_ratio) for _ in range(spec.depth)))
        self.norm = nn.LayerNorm(C, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    @property
    def embed_dim(self) -> int:
        return self.spec.embed_dim

    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        H, W = images.shape[-2:]
        p = self.spec.patch_size
        if images.ndim != 4 or H % p or W % p:
            raise ValueError(f"ViT: images must be (B, 3, H, W) with H, W multiples of {p}, got {tuple(images.shape)}")
        x = self.patch_embed(images)                                           # (B, h*w, C)
        pos = resample_pos_embed(self.pos_embed, (H // p, W // p), self.spec.grid)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + pos
        return self.norm(self.blocks(x))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.forward_features(images)


def build_vit(spec: ViTSpec, backend: str = "auto") -> nn.Module:
    """The ViT of ``spec``: timm's ``VisionTransformer`` (``backend`` "timm", or "auto" when timm imports) or
    :class:`ViT` ("ours", or "auto" without timm). Both have ``forward_features``, ``num_prefix_tokens``,
    ``embed_dim`` and the same parameter names; timm's is built with ``dynamic_img_size`` so that it
    resamples ``pos_embed`` to the image's grid exactly like :class:`ViT` does."""
    if backend not in ("auto", "timm", "ours"):
        raise ValueError(f"build_vit: backend {backend!r} is not one of auto, timm, ours")
    if backend != "ours":
        try:
            from timm.models.vision_transformer import VisionTransformer

            # dynamic_img_size needs timm >= 0.9.8 (a TypeError before)
            return VisionTransformer(img_size=(spec.grid[0] * spec.patch_size, spec.grid[1] * spec.patch_size),
                                     patch_size=spec.patch_size, embed_dim=spec.embed_dim, depth=spec.depth,
                                     num_heads=spec.num_heads, mlp_ratio=spec.mlp_ratio, qkv_bias=True,
                                     num_classes=0, global_pool="", dynamic_img_size=True)
        except Exception:  # noqa: BLE001 -- timm missing, too old, or its torchvision import failing here
            if backend == "timm":
                raise
    return ViT(spec)


# ---------------------------------------------------------------------------------------------- checkpoints
def vit_state_dict(checkpoint: Mapping[str, Any], source: str, require_vit: bool = True) -> dict[str, torch.Tensor]:
    """A loaded checkpoint (one of the layouts in the module docstring) -> the backbone's state dict in timm
    names. ``source`` names the file in errors (CheckpointError, one line). ``require_vit`` False: any timm
    model's (e.g. a hybrid ViT without ``patch_embed.proj``)."""
    state: Any = checkpoint
    for key in ("target_encoder", "model", "state_dict"):
        if isinstance(state, Mapping) and isinstance(state.get(key), Mapping):
            state = state[key]
            break
    if not isinstance(state, Mapping) or not state:
        raise CheckpointError(f"model.encoder_weights: {source} holds no ViT state dict; give MSN's release file "
                              f"(e.g. vits16_800ep.pth.tar) or a timm ViT state dict")
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        if not isinstance(key, str):
            continue
        name = key[len("module."):] if key.startswith("module.") else key
        if name.startswith(_HEAD_PREFIXES):
            continue
        if not torch.is_tensor(value):
            raise CheckpointError(f"model.encoder_weights: {source} entry {key!r} is not a tensor; give a ViT "
                                  f"state dict")
        out[name] = value
    if require_vit and ("patch_embed.proj.weight" not in out or "pos_embed" not in out):
        example = next(iter(state), "?")
        raise CheckpointError(f"model.encoder_weights: {source} is not a ViT checkpoint (no patch_embed.proj / "
                              f"pos_embed; keys like {example!r}); give MSN's vits16_800ep.pth.tar or a timm ViT "
                              f"state dict")
    return out


def spec_of_state_dict(state: Mapping[str, torch.Tensor], source: str,
                       num_heads: int | None = None) -> ViTSpec:
    """The :class:`ViTSpec` a timm-named state dict was saved from (num_heads is not in the weights: taken
    from ``num_heads``, else from the :data:`VIT_SIZES` entry of that width)."""
    proj = state["patch_embed.proj.weight"]
    pos = state["pos_embed"]
    if proj.ndim != 4 or proj.shape[1] != 3 or proj.shape[2] != proj.shape[3] or pos.ndim != 3:
        raise CheckpointError(f"model.encoder_weights: {source} has patch_embed.proj {tuple(proj.shape)} / "
                              f"pos_embed {tuple(pos.shape)}, not an RGB ViT's; give a ViT checkpoint")
    dim, patch = int(proj.shape[0]), int(proj.shape[-1])
    depth = len({k.split(".")[1] for k in state if k.startswith("blocks.")})
    n_grid = int(pos.shape[1]) - 1
    side = math.isqrt(max(n_grid, 0))
    if side * side != n_grid or side == 0:
        raise CheckpointError(f"model.encoder_weights: {source} pos_embed has {n_grid} patch positions, not a "
                              f"square grid; give a ViT checkpoint with a class token")
    fc1 = state.get("blocks.0.mlp.fc1.weight")
    mlp_ratio = float(fc1.shape[0]) / dim if fc1 is not None else 4.0
    if num_heads is None:
        num_heads = next((h for d, _, h in VIT_SIZES.values() if d == dim), 0)
        if not num_heads:
            raise CheckpointError(f"model.encoder_weights: {source} is a ViT of width {dim}, none of the sizes "
                                  f"{', '.join(VIT_SIZES)}; give a ViT-T/S/B/L checkpoint")
    try:
        return ViTSpec(dim, depth, num_heads, patch, (side, side), mlp_ratio)
    except ValueError as err:
        raise CheckpointError(f"model.encoder_weights: {source} holds a ViT of width {dim} and depth {depth}, "
                              f"which does not fit {num_heads} heads; give a ViT-T/S/B/L checkpoint") from err


def size_name(dim: int) -> str | None:
    """The :data:`VIT_SIZES` name of width ``dim`` (None if no such size)."""
    return next((name for name, (d, _, _) in VIT_SIZES.items() if d == dim), None)
