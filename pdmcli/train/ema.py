"""Exponential moving average of a model's weights (optional; ``train.ema_decay > 0``)."""

from __future__ import annotations

import torch
from torch import nn


class EMA:
    """Shadow copies of every floating-point parameter and buffer, updated as
    ``shadow = d·shadow + (1 - d)·param`` with a warm-up ``d = min(decay, (1 + n) / (10 + n))`` over the
    ``n`` updates so far (so early averages are not dominated by the random init). Integer buffers (e.g.
    BatchNorm's counter) are copied."""

    def __init__(self, model: nn.Module, decay: float):
        if not 0 < decay < 1:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = float(decay)
        self.num_updates = 0
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.num_updates += 1
        d = min(self.decay, (1 + self.num_updates) / (10 + self.num_updates))
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if v.dtype.is_floating_point:
                s.mul_(d).add_(v.detach().to(s.dtype), alpha=1 - d)
            else:
                s.copy_(v)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "num_updates": self.num_updates, "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        self.decay = float(state["decay"])
        self.num_updates = int(state["num_updates"])
        self.shadow = {k: v.clone() for k, v in state["shadow"].items()}
