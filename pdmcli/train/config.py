"""The ``train:`` config section. Defaults are the reference hyper-parameters (docs/design.md §4).

No torch import here. The random seed is the run's top-level ``seed`` (42 by default).

Steps: ``steps: 0`` (the default) means ``steps_per_percent x`` the split's percentage, i.e. 10k / 50k / 100k
steps for 10pct / 50pct / 100pct as in the reference (1pct -> 1k); the prior, trained on all training shapes by
default, gets the 100pct figure. Any ``steps > 0`` is used as is.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass
class TrainConfig:
    """Optimisation, schedule, precision, validation and checkpointing of ``pdm train``.

    batch_size: the *global* batch (split over ranks under torchrun and over ``grad_accum`` micro-batches).
    precision: ``auto`` = bf16 autocast on CUDA when supported (else fp16 with loss scaling), fp32 on CPU;
    ``bf16`` autocasts on the CPU too (fast where the CPU has AVX512-BF16 or AMX).
    val_fraction: share of the training items held out for the validation loss (0 = none).
    val_cd_every: every this many steps (and at the end), sample up to ``val_cd_objects`` held-out objects with
    DDIM-``val_cd_steps`` (eta 1) and log their mean CD/F1 (``val_cd``, ``val_f1``) next to the loss; 0 = off.
    The ε-loss plateaus long before the clouds stop improving; this curve shows when a model is done. Only the
    image-conditioned model has it (the prior's samples have no target to compare with).
    ema_decay: 0 disables the EMA of the weights; > 0 keeps one (sampling then uses it).
    no_decay: which parameters AdamW does not decay: ``kind`` (biases, norms, embeddings, the SSM's A_log and D:
    pdmcli/train/optim.py) or ``name`` (the reference's rule: names containing "bias" or "LayerNorm.weight",
    which in both codes' module names leaves only the biases undecayed).
    On CUDA, ``precision`` other than ``fp32`` also enables TF32 for the float32 matmuls left outside autocast.
    num_workers: data-loader worker processes; ``auto`` = none on CPU (workers compete with the step for the
    cores, which a small CPU run needs all of), min(8, CPUs / 2) on CUDA, kept alive (``persistent_workers``)
    there.
    compile: ``torch.compile`` the model's forward (off by default: the first steps pay the compilation).
    feature_cache_mb: memory (MB, on the training device) for a frozen image encoder's per-image features,
    computed once per image and reused (:mod:`pdmcli.train.feature_cache`; ~0.3 MB per image for ViT-S/16 at
    224, so 1024 MB hold ~3,400 images; size it to the training set). 0 disables; unused without a frozen
    encoder. It changes speed and memory, never the numbers.
    """

    lr: float = 1e-3
    betas: list[float] = field(default_factory=lambda: [0.95, 0.999])
    weight_decay: float = 0.05
    no_decay: Literal["kind", "name"] = "kind"
    warmup_steps: int = 2000
    min_lr_ratio: float = 0.0
    grad_clip: float = 5.0
    batch_size: int = 16
    grad_accum: int = 1
    steps: int = 0
    steps_per_percent: int = 1000
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"
    ema_decay: float = 0.0
    val_fraction: float = 0.0        # the reference holds nothing out; the tiny / demo presets hold 10 %
    val_every: int = 500
    val_batches: int = 8
    val_cd_every: int = 0
    val_cd_objects: int = 6
    val_cd_steps: int = 25
    log_every: int = 10
    checkpoint_every: int = 1000
    keep_last: int = 3
    num_workers: int | Literal["auto"] = "auto"
    # Conditioning dropout of the image-conditioned model (per sample, independent, seeded like the noise):
    # image_drop withholds the image (every projected channel zero), which trains the unconditional branch
    # that image guidance (sample.guidance) needs; category_drop withholds the category embedding, so the
    # model must be able to tell the category from the photo. 0 = never (the reference).
    image_drop: float = 0.0
    category_drop: float = 0.0
    compile: bool = False
    feature_cache_mb: int = 1024

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"train.lr must be > 0, got {self.lr}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"train.betas must be two numbers in [0, 1), got {self.betas}")
        if self.no_decay not in ("kind", "name"):
            raise ValueError(f"train.no_decay must be kind or name, got {self.no_decay!r}")
        if self.weight_decay < 0:
            raise ValueError(f"train.weight_decay must be >= 0, got {self.weight_decay}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"train.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")
        if self.grad_clip < 0:
            raise ValueError(f"train.grad_clip must be >= 0 (0 = off), got {self.grad_clip}")
        for name in ("batch_size", "grad_accum", "steps_per_percent", "val_every", "val_batches", "log_every",
                     "checkpoint_every", "val_cd_objects", "val_cd_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be >= 1, got {getattr(self, name)}")
        if self.num_workers != "auto" and (isinstance(self.num_workers, bool) or not isinstance(self.num_workers, int)
                                           or self.num_workers < 0):
            raise ValueError(f"train.num_workers must be 'auto' or an integer >= 0, got {self.num_workers!r}")
        for name in ("warmup_steps", "steps", "keep_last", "val_cd_every", "feature_cache_mb"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name} must be >= 0, got {getattr(self, name)}")
        if self.batch_size % self.grad_accum:
            raise ValueError(f"train.batch_size {self.batch_size} must be divisible by train.grad_accum "
                             f"{self.grad_accum}")
        if self.precision not in ("auto", "fp32", "bf16", "fp16"):
            raise ValueError(f"train.precision must be auto, fp32, bf16 or fp16, got {self.precision!r}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"train.ema_decay must be in [0, 1) (0 = no EMA), got {self.ema_decay}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"train.val_fraction must be in [0, 1), got {self.val_fraction}")
        for name in ("image_drop", "category_drop"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value < 1:
                raise ValueError(f"train.{name} must be a rate in [0, 1) (0 = never), got {value!r}")

    def resolved_steps(self, percent: float) -> int:
        """Total optimiser steps for a split of ``percent`` % of the training set (see the module docstring)."""
        if self.steps:
            return self.steps
        return max(1, round(self.steps_per_percent * percent))
