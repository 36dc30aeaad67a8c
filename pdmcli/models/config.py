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

from dataclasses import dataclass, field
from typing import Literal

from pdmcli.errors import ConfigError

#: preset name -> (dim, depth); the paper's PDM-S / PDM-B / PDM-L.
PRESETS: dict[str, tuple[int, int]] = {"S": (192, 9), "B": (384, 12), "L": (768, 18)}
_DEFAULT_DIM, _DEFAULT_DEPTH = PRESETS["B"]


@dataclass
class ModelConfig:
    """Every architectural switch of PDM. Defaults are PDM-B as in the reference implementation, except the
    image encoder (``cnn``: the reference's frozen timm ViT-S/16 MSN needs the optional ``timm`` extra and a
    local weights file)."""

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
    lga_k: int = 8                  # n neighbouring tokens (including the token itself)
    # --- token mixer
    mixer: Literal["mamba", "attention"] = "mamba"
    directions: Literal[1, 2] = 2   # 2: DDSM forward + reversed branch; 1: forward only ("One-SSM")
    reverse: Literal["sequence", "channel"] = "sequence"  # "channel": the reference code's flip, for comparison
    d_state: int = 16
    d_conv: int = 4
    expand: int = 2
    scan_impl: Literal["auto", "parallel", "sequential", "fused"] = "auto"
    # --- HFINet decoder
    hfinet: bool = True
    hfinet_layers: list[int] = field(default_factory=list)  # empty: scaled reference choice (3, 7, 11 at 12)
    hfinet_fp_channels: list[int] = field(default_factory=lambda: [512, 256])   # tau: feature propagation MLP
    hfinet_head_channels: list[int] = field(default_factory=lambda: [256, 128])  # phi: the noise head
    hfinet_offsets: bool = False    # tau also sees each point's offsets to its 3 nearest centres (not in the paper)
    # normalisation of the per-point layers (patch encoder, HFINet): batch (the reference) | group (per cloud)
    point_norm: Literal["batch", "group"] = "batch"
    # --- conditioning
    conditioning: Literal["image", "none"] = "image"       # "none": the unconditional prior (xyz only)
    encoder: Literal["none", "cnn", "timm", "efficientnet"] = "cnn"
    encoder_name: str = "vit_small_patch16_224_msn"         # timm model name (encoder: timm)
    encoder_weights: str = ""                               # local weights file (timm; required there)
    encoder_channels: int = 64                              # output channels of the small CNN (encoder: cnn)
    cnn_width: int = 32                                     # the small CNN's first width (then 2x, 4x)
    use_mask: bool = False
    use_distance_transform: bool = False
    splat_radius_ndc: float = 0.0075
    num_categories: int = 0         # > 0: a learned category embedding added to the time embedding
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
                     "expand", "encoder_channels", "cnn_width", "image_embedding_width"):
            positive(name)
        choices = {
            "token_order": ("fps", "hilbert", "zorder"), "mixer": ("mamba", "attention"),
            "reverse": ("sequence", "channel"), "scan_impl": ("auto", "parallel", "sequential", "fused"),
            "conditioning": ("image", "none"), "encoder": ("none", "cnn", "timm", "efficientnet"),
            "point_norm": ("batch", "group"),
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
        if not isinstance(self.num_categories, int) or self.num_categories < 0:
            raise ConfigError(f"model.num_categories: {self.num_categories!r} must be >= 0 (0 = no category "
                              f"embedding)")
        if self.conditioning == "image" and self.encoder == "timm" and not self.encoder_weights:
            raise ConfigError("model.encoder_weights: the frozen timm encoder needs a local weights file; "
                              "set its path or use encoder: cnn / efficientnet / none")


def attention_head_dim(dim: int) -> int:
    """Head width for ``mixer: attention``: 64 like ViT/DiT where it divides dim, else the largest of 32,
    16, 8 that does (tiny test sizes), else one head of width dim."""
    for width in (64, 32, 16, 8):
        if dim % width == 0:
            return width
    return dim
