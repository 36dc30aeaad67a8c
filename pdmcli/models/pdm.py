"""PDM, the Point Diffusion Mamba denoiser: one class, every variant a switch of :class:`ModelConfig`.

forward(x_t (B, N, 3), t (B,), cond) -> eps (B, N, 3):

1. time embedding (sinusoidal + MLP), plus a learned category embedding when ``num_categories > 0``;
2. per-point input X_f = [xyz, projected image channels] (:mod:`pdmcli.models.conditioning`; xyz only for
   the prior, ``conditioning: none``, which never looks at an image);
3. tokeniser: FPS centres, KNN patches, mini-PointNet tokens + centre-position embedding;
4. ``depth`` blocks: LGA (residual) then adaLN-gated DDSM; the token-neighbour indices for LGA (KNN over the
   centres) are computed once per call and used by every block that runs LGA: all of them, or with
   ``lga_placement: first-call`` block 0 of the model's first call only (the reference's flag, set on the
   first call and never reset: a model built or loaded afresh runs LGA once more, in its first call);
5. HFINet over the selected blocks' outputs (or the plain token decoder with ``hfinet: false``).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from pdmcli.ops import knn

from .blocks import PDMBlock, TimestepEmbedder, drop_path_rate
from .conditioning import Condition, conditioning_image, image_channels, point_inputs
from .config import ModelConfig
from .encoders import build_encoder
from .hfinet import HFINet, TokenDecoder
from .image_embedding import GlobalImageEmbedding
from .tokenizer import PointTokenizer


class PDM(nn.Module):
    """The denoiser. ``encoder`` is the image encoder (a frozen one is excluded from training by
    ``requires_grad=False``); ``blocks`` the PDM blocks; ``decoder`` HFINet or TokenDecoder."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = build_encoder(cfg)
        self.image_channels = image_channels(cfg, self.encoder.out_channels)
        self.time_embed = TimestepEmbedder(cfg.dim)
        self.category_embed = nn.Embedding(cfg.num_categories, cfg.dim) if cfg.num_categories > 0 else None
        if self.category_embed is not None:
            nn.init.normal_(self.category_embed.weight, std=0.02)
        self.image_embed = (GlobalImageEmbedding(3 + int(cfg.use_mask), cfg.dim, cfg.image_embedding_width)
                            if cfg.image_embedding and cfg.conditioning == "image" else None)
        self.tokenizer = PointTokenizer(self.image_channels, cfg.dim, num_groups=cfg.num_groups,
                                        group_size=cfg.group_size, token_order=cfg.token_order,
                                        patch_channels=cfg.patch_channels, norm=cfg.point_norm)
        self.blocks = nn.ModuleList(PDMBlock(cfg, drop_path_rate(cfg.drop_path, i, cfg.depth))
                                    for i in range(cfg.depth))
        # lga_placement "first-call": whether the next call is this instance's first (not in the state dict)
        self.lga_first_call_pending = True
        self.hfinet_layers = cfg.resolved_hfinet_layers() if cfg.hfinet else [cfg.depth - 1]
        if cfg.hfinet:
            point_channels = 3 + (self.image_channels if cfg.hfinet_point_input == "all" else 0)
            self.decoder: nn.Module = HFINet(cfg.dim, len(self.hfinet_layers), point_channels,
                                             fp_channels=cfg.hfinet_fp_channels,
                                             head_channels=cfg.hfinet_head_channels,
                                             norm=cfg.point_norm,
                                             dropout=cfg.hfinet_dropout, shared_norm=cfg.hfinet_norm == "shared",
                                             conv_bias=cfg.point_conv_bias)
        else:
            self.decoder = TokenDecoder(cfg.dim)

    @property
    def conditional(self) -> bool:
        return self.cfg.conditioning == "image"

    def encode_image(self, images: torch.Tensor) -> torch.Tensor | None:
        """images (B, 3, H, W) in [0, 1] -> encoder features (B, C, H, W), with ``feature_resolution: native``
        (B, C, h, w) at the encoder's resolution; None without an encoder (or for the prior). A frozen encoder
        runs under no_grad: call this once per image, not per denoising step."""
        if not self.conditional:
            return None
        encode = self.encoder.native if self.cfg.feature_resolution == "native" else self.encoder
        if self.encoder.frozen:
            with torch.no_grad():
                return encode(images)
        return encode(images)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, cond: Condition | None = None) -> torch.Tensor:
        """x_t (B, N, 3) noisy points, t (B,) int64 timesteps, cond -> predicted noise eps (B, N, 3).

        For an image-conditioned model ``cond`` needs images and camera (and mask when the config uses it);
        ``cond.features`` from :meth:`encode_image` is used when given, else the images are encoded here;
        ``cond.keep_image`` False and ``cond.category`` -1 withhold a sample's image / category.
        The prior ignores everything in ``cond`` but ``category``.
        """
        if x_t.ndim != 3 or x_t.shape[-1] != 3:
            raise ValueError(f"PDM: x_t must be (B, N, 3), got {tuple(x_t.shape)}")
        batch = x_t.shape[0]
        if t.shape != (batch,):
            raise ValueError(f"PDM: t must be (B,) = ({batch},), got {tuple(t.shape)}")
        temb = self.time_embed(t.to(x_t.device))
        if self.category_embed is not None:
            if cond is None or cond.category is None:
                raise ValueError("PDM: num_categories > 0 needs Condition.category (B,)")
            category = cond.category.to(x_t.device)
            # -1 withholds a sample's category (train.category_drop): a zero embedding, the "no label" input.
            known = (category >= 0).to(temb.dtype)[:, None]
            temb = temb + self.category_embed(category.clamp_min(0)) * known

        if self.conditional:
            if cond is None or cond.images is None or cond.camera is None:
                raise ValueError("PDM: an image-conditioned model needs a Condition with images and camera")
            keep = None if cond.keep_image is None else cond.keep_image.to(x_t.device, torch.bool)
            if keep is not None and keep.shape != (batch,):
                raise ValueError(f"PDM: Condition.keep_image must be (B,) = ({batch},), got {tuple(keep.shape)}")
            if self.image_embed is not None:
                code = self.image_embed(cond.images, cond.mask if self.cfg.use_mask else None)
                temb = temb + (code if keep is None else code * keep[:, None].to(code.dtype))
            features = cond.features
            if features is None and self.encoder.out_channels > 0:
                features = self.encode_image(cond.images)
            x_f = point_inputs(self.cfg, x_t, conditioning_image(self.cfg, cond, features, self.encoder.normalize),
                               cond.camera)
            if keep is not None:
                # A withheld image: every projected channel zero, as if no point were visible.
                x_f = torch.cat([x_f[..., :3], x_f[..., 3:] * keep[:, None, None].to(x_f.dtype)], dim=-1)
        else:
            x_f = x_t

        tok = self.tokenizer(x_t, x_f[..., 3:] if self.image_channels else None)
        h = tok.tokens + tok.pos
        use_lga = self.lga_blocks()
        neighbour_idx = None
        if any(use_lga):
            neighbour_idx = knn(tok.centers, tok.centers, min(self.cfg.lga_k, tok.centers.shape[1])).idx
        levels = []
        for i, block in enumerate(self.blocks):
            h = block(h, temb, neighbour_idx, use_lga=use_lga[i])
            if i in self.hfinet_layers:
                levels.append(h)
        if self.cfg.hfinet:
            return self.decoder(levels, tok.centers, x_t, x_f if self.cfg.hfinet_point_input == "all" else x_t)
        return self.decoder(levels[-1], tok.centers, x_t)


    def lga_blocks(self) -> list[bool]:
        """Which blocks run LGA in this call (``lga_placement``); a ``first-call`` model marks its first call
        as done here."""
        if not self.cfg.lga:
            return [False] * len(self.blocks)
        if self.cfg.lga_placement == "every":
            return [True] * len(self.blocks)
        first, self.lga_first_call_pending = self.lga_first_call_pending, False
        return [first and i == 0 for i in range(len(self.blocks))]


def build_model(cfg: ModelConfig) -> PDM:
    """The PDM of ``cfg``."""
    return PDM(cfg)


def count_parameters(model: nn.Module, include_encoder: bool = True) -> int:
    """Number of parameters (trainable and frozen); without the image encoder's when include_encoder=False."""
    total = sum(p.numel() for p in model.parameters())
    if not include_encoder and hasattr(model, "encoder"):
        total -= sum(p.numel() for p in model.encoder.parameters())
    return total
