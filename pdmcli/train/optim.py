"""Optimiser and learning-rate schedule of the reference: AdamW without decay on biases, norms and embeddings
(``train.no_decay: kind``; ``name``: the reference's own rule by parameter name), linear warm-up then cosine
decay, gradient-norm clipping."""

from __future__ import annotations

import math
from typing import Iterable

import torch
from torch import nn

#: Module types whose weights are never decayed (normalisation scales and lookup tables).
_NO_DECAY_MODULES = (nn.LayerNorm, nn.GroupNorm, nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d,
                     nn.InstanceNorm1d, nn.InstanceNorm2d, nn.Embedding)
#: Parameter names (the last dotted component) of learned tokens/embeddings not held in an nn.Embedding, and
#: of the SSM's A_log and D (Mamba does not decay them).
_NO_DECAY_NAMES = ("pos_embed", "cls_token", "mask_token", "A_log", "D")
#: The reference's rule (its get_optimizer): no decay where the parameter's dotted name contains one of these.
REFERENCE_NO_DECAY_SUBSTRINGS = ("bias", "LayerNorm.weight")


def split_decay_parameters(model: nn.Module, rule: str = "kind") -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """(decay, no_decay) trainable parameters.

    ``rule="kind"``: no decay for every parameter with ndim <= 1 (biases, norm scales, SSM D and per-channel
    vectors), every parameter of a norm or ``nn.Embedding`` module, and names marking embeddings or the SSM's
    A_log/D. ``rule="name"``: the reference's, no decay where the name contains "bias" or "LayerNorm.weight"
    (:data:`REFERENCE_NO_DECAY_SUBSTRINGS`): norms, A_log, D and embeddings are decayed.
    Frozen parameters (requires_grad False, e.g. a frozen image encoder) are left out entirely.
    """
    if rule == "name":
        named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
        keep = [any(s in n for s in REFERENCE_NO_DECAY_SUBSTRINGS) for n, _ in named]
        return [p for (_, p), k in zip(named, keep) if not k], [p for (_, p), k in zip(named, keep) if k]
    if rule != "kind":
        raise ValueError(f"split_decay_parameters: rule must be 'kind' or 'name', got {rule!r}")
    no_decay_ids: set[int] = set()
    for module in model.modules():
        if isinstance(module, _NO_DECAY_MODULES) or type(module).__name__.lower().endswith(("norm", "rmsnorm")):
            no_decay_ids.update(id(p) for p in module.parameters(recurse=False))
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if p.ndim <= 1 or id(p) in no_decay_ids or name.rsplit(".", 1)[-1] in _NO_DECAY_NAMES:
            no_decay.append(p)
        else:
            decay.append(p)
    return decay, no_decay


def build_optimizer(model: nn.Module, lr: float, betas: Iterable[float], weight_decay: float,
                    no_decay_rule: str = "kind") -> torch.optim.AdamW:
    """AdamW with two groups: ``weight_decay`` on matrices/kernels, 0 on the rest (see above)."""
    decay, no_decay = split_decay_parameters(model, no_decay_rule)
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr, betas=tuple(betas))


def warmup_cosine(step: int, warmup_steps: int, total_steps: int, min_ratio: float = 0.0) -> float:
    """LR multiplier at optimiser step ``step`` (0-based): linear from 1/warmup up to 1 over ``warmup_steps``,
    then cosine from 1 down to ``min_ratio`` at ``total_steps``."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


class WarmupCosine(torch.optim.lr_scheduler.LambdaLR):
    """``LambdaLR`` with :func:`warmup_cosine`; ``state_dict`` holds the step (the multiplier is rebuilt from
    the constructor arguments, so a resumed run continues the same curve)."""

    def __init__(self, optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int,
                 min_ratio: float = 0.0):
        self.warmup_steps, self.total_steps, self.min_ratio = int(warmup_steps), int(total_steps), float(min_ratio)
        super().__init__(optimizer, self._factor)

    def _factor(self, step: int) -> float:
        return warmup_cosine(step, self.warmup_steps, self.total_steps, self.min_ratio)

    def state_dict(self) -> dict:
        # LambdaLR would try to store the bound method; keep plain values only (weights_only checkpoints).
        return {"last_epoch": self.last_epoch, "base_lrs": list(self.base_lrs), "_last_lr": list(self._last_lr),
                "_step_count": self._step_count}

    def load_state_dict(self, state: dict) -> None:
        self.last_epoch = int(state["last_epoch"])
        self.base_lrs = list(state["base_lrs"])
        self._step_count = int(state.get("_step_count", self.last_epoch + 1))
        # The rate from this schedule's own curve, not the stored one: equal for a plain resume, and the
        # stretched curve's for a run continued to more steps (train.steps grown).
        self._last_lr = [base * self._factor(self.last_epoch) for base in self.base_lrs]
        for group, lr in zip(self.optimizer.param_groups, self._last_lr):
            group["lr"] = lr


def clip_grad_norm(parameters: Iterable[nn.Parameter], max_norm: float, *,
                   as_tensor: bool = False) -> float | torch.Tensor:
    """Clip the global gradient norm to ``max_norm`` (0 = off); returns the norm before clipping, as a float,
    or with ``as_tensor`` as a 0-d tensor on the gradients' device (no host sync: the training loop reads it
    only when it logs)."""
    params = [p for p in parameters if p.grad is not None]
    if not params:
        return torch.zeros(()) if as_tensor else 0.0
    if max_norm <= 0:
        norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in params]))
    else:
        norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    return norm if as_tensor else float(norm)
