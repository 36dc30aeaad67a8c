"""Physical reference: the machine's sustained fp32 matmul rate, the denoiser's FLOPs per training step, and
the fraction of that rate a training step achieves.

    .venv/bin/python -m bench.flops [--device cpu|cuda] [--quick] [--batch B] [--points N]

1. Sustained matmul FLOP/s: large square fp32 matmuls (n = 2048 on the CPU, 4096 in full mode; 8192 on CUDA,
   TF32 off), 2 n^3 FLOPs each, best of a few timed runs after a warm-up. This is the baseline of the ratios.
2. For PDM-S, PDM-B (the paper's sizes, encoder cnn) and the demo preset (configs/demo.yaml's model): the
   FLOPs of one forward and of one forward+backward counted by ``torch.utils.flop_counter.FlopCounterMode``
   (it counts matmuls / convolutions / attention only: element-wise work such as the selective scan's
   recurrence is *not* counted, so the achieved fraction is a lower bound of the useful work), the wall time
   of the same forward+backward, and achieved FLOP/s as a fraction of 1.
"""

from __future__ import annotations

import argparse
import time


def matmul_rate(n: int, device, repeat: int = 3) -> float:
    """Best-of-``repeat`` fp32 FLOP/s of an (n,n) @ (n,n) matmul."""
    import torch

    from bench._machine import sync

    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    a @ b
    sync(device)
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        a @ b
        sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best


def step_flops(model, batch: int, points: int, device) -> tuple[int, int, float]:
    """(forward FLOPs, forward+backward FLOPs, seconds of one forward+backward after a warm-up) for a random
    noisy cloud, timestep and R2N2 camera/image condition."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from bench._machine import sync
    from pdmcli.geometry.cameras import Camera, camera_from_r2n2
    from pdmcli.models.conditioning import Condition

    g = torch.Generator().manual_seed(0)
    x = (torch.randn(batch, points, 3, generator=g) * 0.3).to(device)
    t = torch.randint(0, 1000, (batch,), generator=g).to(device)
    cam = Camera.stack([camera_from_r2n2(30.0 * i, 20.0, 1.0, image_size=224) for i in range(batch)]).to(device)
    # A preset with a category embedding (the demo's) needs a category per sample; its value does not change
    # the cost.
    category = (torch.arange(batch, device=device) % model.cfg.num_categories
                if model.cfg.num_categories > 0 else None)
    cond = Condition(images=torch.rand(batch, 3, 224, 224, generator=g).to(device), camera=cam,
                     mask=torch.ones(batch, 1, 224, 224, device=device), category=category)

    def fwd():
        return model(x, t, cond).square().mean()

    with FlopCounterMode(display=False) as fc:
        fwd()
    f_fwd = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc:
        fwd().backward()
    f_step = fc.get_total_flops()
    fwd().backward()                                  # warm-up
    sync(device)
    t0 = time.perf_counter()
    fwd().backward()
    sync(device)
    return f_fwd, f_step, time.perf_counter() - t0


def main() -> None:
    from bench._machine import add_common_args, describe, resolve

    ap = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--batch", type=int, default=None, help="default 16 on CUDA, 1 on the CPU")
    ap.add_argument("--points", type=int, default=4096, help="points of PDM-S/B (the demo preset uses its own)")
    args = ap.parse_args()

    import torch

    from pdmcli.config import resolve_config
    from pdmcli.models.config import ModelConfig
    from pdmcli.models.pdm import build_model

    dev = resolve(args.device)
    if dev.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    print(describe(args.device))
    n = 8192 if dev.type == "cuda" else (2048 if args.quick else 4096)
    peak = matmul_rate(n, dev)
    print(f"[matmul] fp32 {n}x{n} @ {n}x{n}: {peak / 1e9:.1f} GFLOP/s sustained (best of 3) = the baseline")
    batch = args.batch or (16 if dev.type == "cuda" else 1)
    # the reference network with its ViT-S/16 (untrained weights: FLOPs and time do not depend on them)
    presets = {"PDM-S": ModelConfig(preset="S", num_points=args.points, encoder_weights="random"),
               "PDM-B": ModelConfig(preset="B", num_points=args.points, encoder_weights="random"),
               "demo": resolve_config(["demo"]).model}
    if args.quick and dev.type == "cpu":
        presets.pop("PDM-B")                           # a PDM-B step takes tens of seconds on 2 cores
    print(f"[denoiser] one training step (forward+backward), B={batch}; FLOPs counted by FlopCounterMode")
    print(f"  {'model':6s} {'params':>8s} {'points':>6s} {'fwd GFLOP':>10s} {'step GFLOP':>11s} {'step s':>8s} "
          f"{'GFLOP/s':>8s} {'of matmul':>9s}")
    for name, cfg in presets.items():
        torch.manual_seed(0)
        model = build_model(cfg).to(dev).train()
        params = sum(p.numel() for p in model.parameters())
        f_fwd, f_step, secs = step_flops(model, batch, cfg.num_points, dev)
        rate = f_step / secs
        print(f"  {name:6s} {params / 1e6:7.2f}M {cfg.num_points:6d} {f_fwd / 1e9:10.2f} {f_step / 1e9:11.2f} "
              f"{secs:8.3f} {rate / 1e9:8.2f} {rate / peak:8.1%}")
        del model


if __name__ == "__main__":
    main()
