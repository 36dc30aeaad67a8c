"""The network's configuration (``model:`` section of a run config).

One dataclass holds every switch of the one model class :class:`pdmcli.models.pdm.PDM`; all variants of the
paper (sizes S/B/L, the ablations "no LGA", "no HFINet", "self-attention", "one SSM", the prior) are values
of these fields, never copies of the model.

Presets and explicit sizes
--------------------------
``preset`` is one of ``"S"``, ``"B"``, ``"L"`` or ``"custom"``. A named preset *fixes* ``dim`` and ``depth``
(S: 192 x 9, B: 384 x 12, L: 768 x 18, the paper's Table 5). ``dim``/``depth`` left at their defaults (the
B values) are replaced by the preset's; any other value that disagrees with the preset is refused with a
:class:`~pdmcli.errors.ConfigError`, because silently ignoring it (or silently overriding the preset) would
train a network other than the one named. To choose free sizes set ``preset: custom``. After construction
``dim`` and ``depth`` always hold the sizes actually built, so a resolved config written back to YAML reloads
to the same network.

``hfinet_layers`` empty (the default) means "the reference's choice scaled to the depth": blocks
``round(depth*k/3) - 1`` for k = 1, 2, 3, i.e. [3, 7, 11] at depth 12, [2, 5, 8] at 9, [5, 11, 17] at 18
(see :meth:`ModelConfig.resolved_hfinet_layers`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from pdmcli.errors import ConfigError

#: preset name -> (dim, depth); the paper's PDM-S / PDM-B / PDM-L.
PRESETS: dict[str, tuple[int, int]] = {"S": (192, 9), "B": (384, 12), "L": (768, 18)}
_DEFAULT_DIM, _DEFAULT_DEPTH = PRESETS["B"]


@dataclass
class ModelConfig:
    """Every architectural switch of PDM. Defaults are PDM-B as in the reference implementation, including
    its frozen ViT-S/16 with MSN weights (``encoder: vit``; building it needs the local weights file, MSN's
    ``vits16_800ep.pth.tar``, in ``encoder_weights``). docs/fidelity.md lists where pdm differs and why.

    Encoders: ``none``, ``cnn`` (trainable), ``vit`` (the reference: frozen ViT of ``encoder_size`` tiny /
    small / base / large = 192 / 384 / 768 / 1024 channels, patch ``encoder_patch_size``, weights
    ``encoder_weights``), ``timm`` (any frozen timm ViT by ``encoder_name``; needs timm), ``efficientnet``."""

    # --- size
    preset: Literal["S", "B", "L", "custom"] = "B"
    dim: int = _DEFAULT_DIM
    depth: int = _DEFAULT_DEPTH
    # --- grouping (tokeniser)
    num_groups: int = 128           # FPS centres = tokens
    group_size: int = 32            # KNN points per patch
    num_points: int = 4096          # cloud size the model is trained and sampled with
    token_order: Literal["fps", "hilbert", "zorder"] = "fps"
    # mini-PointNet patch encoder widths (Point-BERT's 128 -> 256, then 512 after the pooled concat)
    patch_channels: list[int] = field(default_factory=lambda: [128, 256, 512])
    # --- LGA (K-Norm + K-Pool over neighbouring tokens)
    lga: bool = True
    lga_k: int = 4                  # n neighbouring tokens (including the token itself); the reference: 4
    # K-Norm / K-Pool as the paper writes them ("paper": per-token mean and std, max + mean, MLP phi) or as the
    # reference computes them ("reference": one std over the whole tensor, an affine, exp-weighted pooling,
    # LayerNorm, one 1x1 conv, SiLU): pdmcli.models.lga
    lga_form: Literal["paper", "reference"] = "paper"
    # where LGA runs: "every" block of every call (the paper's Fig. 3), or "first-call": block 0 of the model's
    # first forward call only, every other block and call adding the gated, modulated norm output instead (the
    # reference's flag that is set once and never reset; needs adaln_outputs: 6): pdmcli.models.blocks
    lga_placement: Literal["every", "first-call"] = "every"
    # --- the block (pdmcli.models.blocks)
    # adaLN outputs: 3 (shift, scale, gate of the DDSM branch; LGA an ungated residual on the raw tokens) or 6
    # (the reference: shift, scale, gate for the LGA branch and for the mixer branch, each on its own LayerNorm)
    adaln_outputs: Literal[3, 6] = 3
    # "zero": adaLN's output layer and LGA phi's last layer start at zero (a fresh block is the identity, DiT);
    # "torch": PyTorch's default initialisation everywhere (the reference, whose _init_weights is never called)
    block_init: Literal["zero", "torch"] = "zero"
    norm_affine: bool = False       # the blocks' LayerNorms with a learned scale and shift (eps 1e-5; reference)
    ddsm_residual: bool = True      # DDSM(H) = H + zeta + eta (the paper); False: zeta + eta only (the reference)
    # --- token mixer
    mixer: Literal["mamba", "attention"] = "mamba"
    directions: Literal[1, 2] = 2   # 2: DDSM forward + reversed branch; 1: forward only ("One-SSM")
    # what DDSM's eta sees: "sequence" (ours) the reversed token order; "reference" the reference code's flip
    # (shared in_proj, eta scans zeta's gate: pdmcli.models.ddsm); "channel-input" flipped input channels
    # before eta's own in_proj (a second forward scan).
    reverse: Literal["sequence", "reference", "channel-input"] = "sequence"
    d_state: int = 16
    d_conv: int = 4
    expand: int = 2
    scan_impl: Literal["auto", "parallel", "sequential", "fused"] = "auto"
    # --- HFINet decoder
    hfinet: bool = True
    hfinet_layers: list[int] = field(default_factory=list)  # empty: scaled reference choice (3, 7, 11 at 12)
    hfinet_fp_channels: list[int] = field(default_factory=lambda: [1536, 1024])  # tau: feature propagation MLP
    hfinet_head_channels: list[int] = field(default_factory=lambda: [1024, 256])  # phi: the noise head
    # tau's per-point input next to the interpolated tokens: "xyz" (the reference) or "all" (xyz and the
    # projected image channels, X_f of the paper's HFINet figure)
    hfinet_point_input: Literal["xyz", "all"] = "xyz"
    hfinet_dropout: float = 0.5     # dropout after phi's first layer in training (the reference's)
    hfinet_norm: Literal["per-level", "shared"] = "per-level"  # psi: a LayerNorm per level | one for all (ref.)
    # a bias on the 1x1 convs followed by a norm (tau's MLP, phi's hidden layers): redundant under BatchNorm,
    # kept by the reference (it changes the parameter count, not the function)
    point_conv_bias: bool = False
    drop_path: float = 0.2          # stochastic depth: block i drops its LGA and DDSM branches per sample with
                                    # rate drop_path * i / (depth - 1) in training (the reference's)
    # normalisation of the per-point layers (patch encoder, HFINet): batch (the reference) | group (per cloud)
    point_norm: Literal["batch", "group"] = "batch"
    # --- conditioning
    conditioning: Literal["image", "none"] = "image"       # "none": the unconditional prior (xyz only)
    encoder: Literal["none", "cnn", "vit", "timm", "efficientnet"] = "vit"
    encoder_size: Literal["tiny", "small", "base", "large"] = "small"  # encoder: vit (small = the reference ViT-S)
    encoder_patch_size: int = 16                            # encoder: vit (MSN also released ViT-L/7)
    encoder_name: str = "vit_small_patch16_224"             # timm model name (encoder: timm)
    encoder_weights: str = ""                               # local weights file (vit, timm: required there)
    encoder_channels: int = 64                              # output channels of the small CNN (encoder: cnn)
    cnn_width: int = 32                                     # the small CNN's first width (then 2x, 4x)
    use_mask: bool = False
    use_distance_transform: bool = False
    splat_radius_ndc: float = 0.0075
    # how a visible point reads the image: "bilinear" at its projection (visible up to a small depth tolerance)
    # or "zbuffer": the feature of the one pixel it wins in the z-buffer (the reference's PyTorch3D rasteriser)
    feature_sampling: Literal["bilinear", "zbuffer"] = "bilinear"
    # where a point reads the encoder's map: "image" upsamples it to the photo's size first (PC^2 and the
    # reference); "native" samples it at its own resolution (28 x 28 for the CNN, 14 x 14 for ViT-S/16): the
    # same bilinear value at the image's pixel centres, without an upsampled (B, C, H, W) map to fill and read
    # back (cheaper to train: docs/benchmarks.md, "the demo training step"; for the ViT a 256x smaller map)
    feature_resolution: Literal["image", "native"] = "image"
    # the projected RGB channels: "imagenet" mean / std, or "pc2": (x - 0.5) / 0.5 (PC^2's and the reference's)
    rgb_norm: Literal["imagenet", "pc2"] = "imagenet"
    num_categories: int = 0         # > 0: a learned category embedding added to the time embedding
    # false: only the prior embeds the category; the reconstruction model gets none, so the photo alone must
    # decide the object (a label would be a shortcut past the image; a user's photo needs none)
    recon_categories: bool = True
    image_embedding: bool = False   # a global image (+ mask) code added to the time embedding (not in the paper)
    image_embedding_width: int = 32

    def __post_init__(self) -> None:
        if self.preset not in (*PRESETS, "custom"):
            raise ConfigError(f"model.preset: {self.preset!r} is not one of S, B, L, custom; pick one of them")
        if self.preset != "custom":
            want_dim, want_depth = PRESETS[self.preset]
            for name, value, want, default in (("dim", self.dim, want_dim, _DEFAULT_DIM),
                                               ("depth", self.depth, want_depth, _DEFAULT_DEPTH)):
                if value not in (want, default):
                    raise ConfigError(f"model.{name}: {value} conflicts with preset {self.preset} "
                                      f"({name} {want}); set model.preset: custom to choose sizes freely")
            self.dim, self.depth = want_dim, want_depth
        self._validate()

    # ------------------------------------------------------------------ derived values
    def resolved_hfinet_layers(self) -> list[int]:
        """Block indices (0-based) whose outputs HFINet fuses, sorted and unique."""
        if self.hfinet_layers:
            return sorted(set(int(i) for i in self.hfinet_layers))
        return sorted({max(0, round(self.depth * k / 3) - 1) for k in (1, 2, 3)})

    @property
    def d_inner(self) -> int:
        """Width of the SSM branch (expand x dim)."""
        return self.expand * self.dim

    # ------------------------------------------------------------------ validation
    def _validate(self) -> None:
        def positive(name: str) -> None:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ConfigError(f"model.{name}: {value!r} must be a positive integer; fix it in the config")

        for name in ("dim", "depth", "num_groups", "group_size", "num_points", "lga_k", "d_state", "d_conv",
                     "expand", "encoder_channels", "cnn_width", "image_embedding_width", "encoder_patch_size"):
            positive(name)
        choices = {
            "token_order": ("fps", "hilbert", "zorder"), "mixer": ("mamba", "attention"),
            "reverse": ("sequence", "reference", "channel-input"), "scan_impl": ("auto", "parallel", "sequential", "fused"),
            "conditioning": ("image", "none"), "encoder": ("none", "cnn", "vit", "timm", "efficientnet"),
            "encoder_size": ("tiny", "small", "base", "large"),
            "point_norm": ("batch", "group"), "hfinet_point_input": ("xyz", "all"),
            "lga_form": ("paper", "reference"), "lga_placement": ("every", "first-call"),
            "adaln_outputs": (3, 6), "block_init": ("zero", "torch"), "hfinet_norm": ("per-level", "shared"),
            "feature_sampling": ("bilinear", "zbuffer"), "rgb_norm": ("imagenet", "pc2"),
            "feature_resolution": ("image", "native"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"model.{name}: {getattr(self, name)!r} is not one of {', '.join(allowed)}; "
                                  f"pick one of them")
        for name, count in (("patch_channels", 3), ("hfinet_fp_channels", None), ("hfinet_head_channels", None)):
            widths = getattr(self, name)
            if (count is not None and len(widths) != count) or not widths or any(
                    not isinstance(w, int) or isinstance(w, bool) or w <= 0 for w in widths):
                need = f"{count} positive integers" if count else "a non-empty list of positive integers"
                raise ConfigError(f"model.{name}: {widths!r} must be {need}; fix it in the config")
        if self.directions not in (1, 2):
            raise ConfigError(f"model.directions: {self.directions!r} must be 1 or 2; fix it in the config")
        for name in ("norm_affine", "ddsm_residual", "point_conv_bias"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"model.{name}: {getattr(self, name)!r} must be true or false")
        if self.lga_placement == "first-call" and self.adaln_outputs != 6:
            raise ConfigError("model.lga_placement: 'first-call' replaces LGA by the gated, modulated norm output "
                              "of the 6-output adaLN; set model.adaln_outputs: 6 with it")
        if self.reverse == "reference" and self.mixer != "mamba" and self.directions == 2:
            raise ConfigError("model.reverse: 'reference' flips the Mamba in_proj's output and needs "
                              "mixer: mamba; use reverse: sequence with mixer: attention")
        if self.group_size > self.num_points or self.num_groups > self.num_points:
            raise ConfigError(f"model.num_groups/group_size: {self.num_groups}/{self.group_size} exceed "
                              f"num_points {self.num_points}; lower them")
        for i in self.hfinet_layers:
            if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < self.depth:
                raise ConfigError(f"model.hfinet_layers: {i!r} is not a block index in [0, {self.depth}); "
                                  f"fix the list or leave it empty")
        if self.hfinet_layers and max(self.hfinet_layers) != self.depth - 1:
            raise ConfigError(f"model.hfinet_layers: {self.hfinet_layers} must include the last block "
                              f"({self.depth - 1}), else the blocks after it are never used; add it")
        if not isinstance(self.splat_radius_ndc, (int, float)) or not 0.0 <= self.splat_radius_ndc < 1.0:
            raise ConfigError(f"model.splat_radius_ndc: {self.splat_radius_ndc!r} must be in [0, 1); "
                              f"the reference uses 0.0075")
        for name in ("hfinet_dropout", "drop_path"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < 1.0:
                raise ConfigError(f"model.{name}: {value!r} must be a rate in [0, 1); the reference uses "
                                  f"{0.5 if name == 'hfinet_dropout' else 0.2}")
        if not isinstance(self.num_categories, int) or self.num_categories < 0:
            raise ConfigError(f"model.num_categories: {self.num_categories!r} must be >= 0 (0 = no category "
                              f"embedding)")
        if self.feature_resolution == "native" and self.encoder == "efficientnet":
            raise ConfigError("model.feature_resolution: 'native' samples one feature map and EfficientNet's "
                              "maps differ in resolution; use feature_resolution: image with it")
        if self.conditioning == "image" and self.encoder == "timm" and not self.encoder_weights:
            raise ConfigError("model.encoder_weights: the frozen timm encoder needs a local weights file; "
                              "set its path or use encoder: cnn / efficientnet / none")


def for_role(cfg: ModelConfig, prior: bool) -> ModelConfig:
    """The network ``pdm train`` builds from ``cfg`` for the reconstruction model (``prior`` False) or the
    unconditional prior: the prior with ``conditioning: none``; the reconstruction model without a category
    embedding when ``recon_categories`` is false."""

    if prior:
        return dataclasses.replace(cfg, conditioning="none")
    if not cfg.recon_categories and cfg.num_categories:
        return dataclasses.replace(cfg, num_categories=0)
    return cfg


def attention_head_dim(dim: int) -> int:
    """Head width for ``mixer: attention``: 64 like ViT/DiT where it divides dim, else the largest of 32,
    16, 8 that does (tiny test sizes), else one head of width dim."""
    for width in (64, 32, 16, 8):
        if dim % width == 0:
            return width
    return dim
