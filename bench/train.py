"""Training throughput (optimiser steps per second) of the tiny and the default (PDM-B) model.

B = 16, N = 4096, image-conditioned (tiny: CNN encoder; default: the reference ViT-S/16, untrained), the
trainer's step (:class:`pdmcli.train.step.TrainStep` with the default ``train:`` section: AdamW, clipping, the LR
schedule; fp32 on CPU / bf16 autocast on CUDA).
Random clouds, images and R2N2 cameras (throughput does not depend on the data). The default model runs only
``--default-steps`` steps on CPU. Prints it/s and the ratio tiny / default measured in this process.

    python -m bench.train [--steps 5] [--default-steps 2] [--device cpu|cuda] [--quick]

``--quick`` (``make bench``): 3 timed tiny steps, 1 timed default step without a warm-up step on the CPU.
"""

from __future__ import annotations

import argparse
import time


def presets():
    import dataclasses

    from pdmcli.config import resolve_config
    from pdmcli.models.config import ModelConfig

    return {
        # the tiny preset's network at 4096 points (CNN encoder)
        "tiny": dataclasses.replace(resolve_config(["tiny"]).model, num_points=4096),
        "default": ModelConfig(encoder_weights="random"),    # the reference network, ViT untrained
    }


def bench(cfg, steps: int, device, batch: int = 16, warmup: bool = True) -> float:
    import torch

    from pdmcli.diffusion.config import DiffusionConfig
    from pdmcli.diffusion.schedulers import make_scheduler
    from pdmcli.geometry.cameras import Camera, camera_from_r2n2
    from pdmcli.models.pdm import build_model
    from pdmcli.train.batches import NoisedBatch
    from pdmcli.train.config import TrainConfig
    from pdmcli.train.step import TrainStep
    from pdmcli.train.trainer import DenoisingObjective

    torch.manual_seed(0)
    model = build_model(cfg).to(device)
    obj = DenoisingObjective(model, make_scheduler(DiffusionConfig()), "image", False)
    # The trainer's step with the default train: section (AdamW groups, clipping, schedule, precision auto).
    train_step = TrainStep(model, obj, TrainConfig(), 100_000, device)
    cam = camera_from_r2n2(30.0, 25.0, 0.8)
    cam = Camera(cam.R.expand(batch, 3, 3), cam.T.expand(batch, 3), cam.K.expand(batch, 3, 3), cam.image_size)
    b = {"image": torch.rand(batch, 3, 224, 224), "mask": torch.ones(batch, 1, 224, 224), "camera": cam}
    b = {k: v.to(device) for k, v in b.items()}
    x0 = (0.3 * torch.randn(batch, cfg.num_points, 3)).to(device)

    def step():
        t = torch.randint(0, 1000, (batch,), device=device)
        noise = torch.randn_like(x0)
        train_step.step(NoisedBatch(x0, t, noise), b)

    if warmup:
        step()                               # warm-up (allocations, lazy init)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    import torch

    from bench._machine import add_common_args, describe, resolve

    ap = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--steps", type=int, default=None, help="timed steps of the tiny preset (default 5; quick 3)")
    ap.add_argument("--default-steps", type=int, default=None,
                    help="timed steps of the default preset on the CPU (default 2; quick 1)")
    args = ap.parse_args()
    args.steps = args.steps or (3 if args.quick else 5)
    args.default_steps = args.default_steps or (1 if args.quick else 2)
    device = resolve(args.device)
    print(describe(args.device))
    rates = {}
    for name, cfg in presets().items():
        n = args.steps if (name == "tiny" or device.type == "cuda") else args.default_steps
        # Quick mode on the CPU: the default preset's single timed step is also its first (no warm-up step: a
        # PDM-B step at B=16 is slow on a small CPU), so its it/s is a slight underestimate.
        warm = not (args.quick and name == "default" and device.type == "cpu")
        rates[name] = bench(cfg, n, device, warmup=warm)
        from pdmcli.models.pdm import build_model

        params = sum(p.numel() for p in build_model(cfg).parameters())
        print(f"{name:8s} dim {cfg.dim:4d} depth {cfg.depth:2d} params {params / 1e6:6.2f} M  B=16 N={cfg.num_points}: "
              f"{rates[name]:.3f} it/s ({1 / rates[name]:.2f} s/step, {n} timed steps{'' if warm else ', no warm-up'})")
    print(f"ratio tiny/default: {rates['tiny'] / rates['default']:.1f}x")


if __name__ == "__main__":
    main()
