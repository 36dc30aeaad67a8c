"""One training step: the optimiser, its schedule, the EMA, the precision and the update, in one place.

:class:`TrainStep` is what :class:`pdmcli.train.trainer.Trainer` runs per optimiser step and what every bench
script that trains or times training calls (bench/train.py, bench/cpu_step.py, bench/release/gpu.py,
bench/experiments/learn.py), so a setting of ``train:`` (the optimiser's groups, clipping, schedule, EMA,
precision) means the same everywhere. A step is:

1. :meth:`TrainStep.accumulate` per micro-batch: gradients zeroed on the first, the objective's forward under
   the precision's autocast, ``loss / grad_accum`` backward (through the fp16 loss scaler when there is one;
   without the data-parallel all-reduce except on the last micro-batch);
2. :meth:`TrainStep.update` once: unscale, clip the global gradient norm, AdamW (or the scaler's) step, the
   LR schedule, the EMA.

``step(noised, batch, drops)`` runs both for a step of one micro-batch. Nothing is read back from the device:
the loss and the gradient norm come back as tensors (the trainer reads them only when it logs).
"""

from __future__ import annotations

import contextlib
from typing import Any, NamedTuple

import torch
from torch import nn

from .batches import ConditionDrops, NoisedBatch
from .config import TrainConfig
from .ema import EMA
from .optim import WarmupCosine, build_optimizer, clip_grad_norm


def resolve_precision(name: str, device: torch.device) -> torch.dtype | None:
    """Autocast dtype for ``train.precision`` on ``device`` (None = fp32). On a CPU only ``bf16`` autocasts
    (bfloat16; native on CPUs with AVX512-BF16 or AMX, where it is faster: bench/cpu_step.py measures it);
    ``auto`` and ``fp16`` stay fp32 there (no loss scaling on the CPU)."""
    if device.type == "cpu":
        return torch.bfloat16 if name == "bf16" else None
    if device.type != "cuda":
        return None
    if name == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[name]


def configure_device_math(precision: str, device: torch.device) -> None:
    """On CUDA let the float32 matmuls and convolutions left outside autocast use TF32 unless ``precision``
    is ``fp32`` (which asks for true float32). Process-wide flags; nothing on other devices. The camera
    projection does not depend on them (it avoids the matmul on CUDA)."""
    if device.type != "cuda":
        return
    tf32 = precision != "fp32"
    torch.backends.cuda.matmul.allow_tf32 = tf32
    torch.backends.cudnn.allow_tf32 = tf32


class StepStats(NamedTuple):
    """grad_norm: the global gradient norm before clipping (0-d tensor on the gradients' device); lr: the rate
    this step used."""

    grad_norm: torch.Tensor
    lr: float


class TrainStep:
    """The optimiser step of ``train:`` for ``model``, whose loss ``objective(x0, t, noise, batch, drops)``
    computes (:class:`pdmcli.train.trainer.DenoisingObjective`, possibly wrapped for data parallel; then
    ``distributed`` is true and its ``no_sync`` skips the all-reduce of all but the last micro-batch).

    Builds, from ``cfg``: AdamW with the ``no_decay`` groups, the warm-up + cosine schedule over
    ``total_steps``, the EMA (``ema_decay > 0``), the autocast dtype of ``precision`` on ``device`` (and its
    TF32 setting), and the fp16 loss scaler. Attributes ``optimizer``, ``lr_schedule``, ``ema``, ``scaler``,
    ``amp_dtype`` are what a checkpoint saves and restores.
    """

    def __init__(self, model: nn.Module, objective: nn.Module, cfg: TrainConfig, total_steps: int,
                 device: torch.device | str = "cpu", *, distributed: bool = False):
        self.model, self.objective, self.cfg = model, objective, cfg
        self.device = torch.device(device)
        self.distributed = distributed
        self.optimizer = build_optimizer(model, cfg.lr, cfg.betas, cfg.weight_decay, cfg.no_decay)
        self.lr_schedule = WarmupCosine(self.optimizer, cfg.warmup_steps, int(total_steps), cfg.min_lr_ratio)
        self.ema = EMA(model, cfg.ema_decay) if cfg.ema_decay > 0 else None
        self.amp_dtype = resolve_precision(cfg.precision, self.device)
        configure_device_math(cfg.precision, self.device)
        self.scaler = torch.amp.GradScaler("cuda") if self.amp_dtype == torch.float16 else None

    def autocast(self):
        """The precision's autocast context (a no-op context for fp32)."""
        return torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32,
                              enabled=self.amp_dtype is not None)

    def accumulate(self, noised: NoisedBatch, batch: dict[str, Any], drops: ConditionDrops | None = None, *,
                   first: bool = True, last: bool = True) -> torch.Tensor:
        """Forward and backward of one micro-batch (``first``: gradients zeroed before it; ``last``: the one
        whose backward all-reduces under data parallel). Returns the micro-batch's loss, detached."""
        if first:
            self.optimizer.zero_grad(set_to_none=True)
        sync = contextlib.nullcontext() if last or not self.distributed else self.objective.no_sync()
        with sync:
            with self.autocast():
                loss = self.objective(noised.x0, noised.t, noised.noise, batch, drops)
            scaled = loss / self.cfg.grad_accum
            (self.scaler.scale(scaled) if self.scaler is not None else scaled).backward()
        return loss.detach()

    def update(self) -> StepStats:
        """The optimiser step on the accumulated gradients: unscale, clip (``grad_clip``), step, schedule, EMA."""
        if self.scaler is not None:
            self.scaler.unscale_(self.optimizer)
        grad_norm = clip_grad_norm(self.model.parameters(), self.cfg.grad_clip, as_tensor=True)
        lr = self.optimizer.param_groups[0]["lr"]
        if self.scaler is not None:
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            self.optimizer.step()
        self.lr_schedule.step()
        if self.ema is not None:
            self.ema.update(self.model)
        return StepStats(grad_norm, lr)

    def step(self, noised: NoisedBatch, batch: dict[str, Any],
             drops: ConditionDrops | None = None) -> tuple[torch.Tensor, StepStats]:
        """A whole optimiser step of one micro-batch (``train.grad_accum`` 1): (its loss, detached; the step's
        stats)."""
        if self.cfg.grad_accum != 1:
            raise ValueError(f"TrainStep.step takes one micro-batch; train.grad_accum is {self.cfg.grad_accum}: "
                             "call accumulate per micro-batch, then update")
        loss = self.accumulate(noised, batch, drops, first=True, last=True)
        return loss, self.update()
