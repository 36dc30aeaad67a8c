"""A :class:`~pdmcli.train.trainer.Trainer` on a stub denoiser and a set of ring-shaped clouds: the training
loop's tests (resume, SIGINT, compile, sync-free, data parallel) without a real network."""

from __future__ import annotations

import math
import os
import signal

import torch
from torch import nn

from pdmcli.diffusion.schedulers import DDPMScheduler
from pdmcli.train.config import TrainConfig
from pdmcli.train.trainer import Trainer


class StubDenoiser(nn.Module):
    """A per-point MLP with a time embedding and a pooled global feature: enough to learn a tiny set."""

    def __init__(self, num_train_steps: int = 1000, width: int = 32, batchnorm: bool = False):
        super().__init__()
        self.t_embed = nn.Embedding(num_train_steps, 8)
        self.inp = nn.Linear(3 + 8, width)
        self.norm = nn.BatchNorm1d(width) if batchnorm else nn.LayerNorm(width)
        self.out = nn.Linear(2 * width, 3)

    def encode_image(self, images):
        return None

    def forward(self, x, t, cond):
        B, N, _ = x.shape
        h = self.inp(torch.cat([x, self.t_embed(t)[:, None].expand(B, N, 8)], -1))
        h = self.norm(h.transpose(1, 2)).transpose(1, 2) if isinstance(self.norm, nn.BatchNorm1d) else self.norm(h)
        h = torch.relu(h)
        return self.out(torch.cat([h, h.mean(1, keepdim=True).expand_as(h)], -1))


class CloudSet(torch.utils.data.Dataset):
    """n tiny clouds (rings of different radii); ``fail_at`` raises / ``signal_at`` SIGINTs the process on the
    k-th item read (simulating a crash / a Ctrl-C)."""

    def __init__(self, n: int = 12, points: int = 64, fail_at: int = -1, signal_at: int = -1):
        g = torch.Generator().manual_seed(0)
        ang = torch.rand(n, points, generator=g) * 2 * math.pi
        r = torch.linspace(0.5, 1.5, n)[:, None]
        self.clouds = torch.stack([r * ang.cos(), r * ang.sin(), 0.1 * torch.randn(n, points, generator=g)], -1)
        self.reads, self.fail_at, self.signal_at = 0, fail_at, signal_at

    def __len__(self):
        return len(self.clouds)

    def __getitem__(self, i):
        self.reads += 1
        if self.reads == self.fail_at:
            raise RuntimeError("simulated crash")
        if self.reads == self.signal_at:
            os.kill(os.getpid(), signal.SIGINT)
        return {"points": self.clouds[i], "category": torch.tensor(0), "uid": f"obj{i}"}


def collate(items):
    return {"points": torch.stack([it["points"] for it in items]),
            "category": torch.stack([it["category"] for it in items]), "uid": [it["uid"] for it in items]}


def make_trainer(out, dataset, total=12, **cfg):
    base = dict(lr=1e-2, warmup_steps=3, batch_size=4, val_fraction=0.2, val_every=4, log_every=1,
                checkpoint_every=4, keep_last=10)
    base.update(cfg)
    torch.manual_seed(0)
    model = StubDenoiser()
    return Trainer(model, dataset, collate, cfg=TrainConfig(**base), scheduler=DDPMScheduler(), total_steps=total,
                   seed=7, out_dir=out, conditioning="none", use_category=False, num_points=48,
                   checkpoint_state={"arch": {"kind": "stub"}})
