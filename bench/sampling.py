"""Per-sample wall time and network evaluations (NFE) of the samplers, with and without DWS.

Configurations: ddpm-1000 and ddim-{25,50,100}, each plain and with DWS (reference schedule: milestones
936/872/128/64/32, 16-step windows mapped onto the grid). Batch 1, one image-conditioned model and one prior
of the same size. By default both are the *tiny* architecture (dim 32, depth 2) with random weights: wall
time and NFE do not depend on the weights; ``--checkpoint RUN/10pct/recon`` and ``--prior RUN/prior`` time
trained ones instead. The baseline of the printed ratios is ddpm-1000 without DWS, measured in this process.

    python bench/sampling.py [--points 1024] [--configs ddpm-1000,ddim-25,ddim-50,ddim-100] [--device auto]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> None:
    import torch

    from _machine import describe
    from pdmcli.diffusion.config import DiffusionConfig, SampleConfig
    from pdmcli.diffusion.dws import DWS
    from pdmcli.diffusion.sampling import sample, scheduler_for
    from pdmcli.geometry.cameras import camera_from_r2n2
    from pdmcli.models.conditioning import Condition
    from pdmcli.models.config import ModelConfig
    from pdmcli.models.pdm import build_model
    from pdmcli.runner import resolve_device

    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--configs", default="ddpm-1000,ddim-25,ddim-50,ddim-100")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--checkpoint", default="")
    ap.add_argument("--prior", default="")
    args = ap.parse_args()
    device = resolve_device(args.device)
    print(describe())

    diffusion = DiffusionConfig()
    if args.checkpoint:
        from pdmcli.train.loading import load_trained

        rec = load_trained(args.checkpoint, device)
        model, n_points, diffusion = rec.model, rec.arch.num_points, rec.diffusion
        prior = load_trained(args.prior, device).model if args.prior else None
        what = f"trained checkpoint {rec.path}"
    else:
        kw = dict(preset="custom", dim=32, depth=2, num_points=args.points, num_groups=16, group_size=16,
                  encoder_channels=8, lga_k=4)
        torch.manual_seed(0)
        model = build_model(ModelConfig(**kw)).to(device)
        prior = build_model(ModelConfig(**kw, conditioning="none")).to(device)
        n_points = args.points
        what = "tiny models (dim 32, depth 2, 16 groups of 16), random weights"
    print(f"models: {what}; N = {n_points}, batch 1")
    cam = camera_from_r2n2(30.0, 25.0, 0.8).to(device)
    cond = Condition(images=torch.rand(1, 3, 224, 224, device=device), camera=cam)

    rows = []
    for spec in args.configs.split(","):
        kind, steps = spec.split("-")
        sched = scheduler_for(diffusion, SampleConfig(sampler=kind, steps=int(steps)))
        for use_dws in (False, True):
            if use_dws and prior is None:
                continue
            g = [torch.Generator().manual_seed(0)]
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            res = sample(model, sched, cond, n_points, prior=prior if use_dws else None,
                         dws=DWS.reference() if use_dws else None, generator=g)
            if device.type == "cuda":
                torch.cuda.synchronize()
            rows.append((f"{spec}{' +DWS' if use_dws else ''}", res.nfe, time.perf_counter() - t0))
            print(f"{rows[-1][0]:16s} nfe {rows[-1][1]:5d}  {rows[-1][2]:8.2f} s/sample  "
                  f"{rows[-1][2] / rows[-1][1] * 1000:6.1f} ms/nfe", flush=True)
    base = rows[0][2]
    print("speed-up vs " + rows[0][0] + ": " + ", ".join(f"{n} {base / s:.1f}x" for n, _, s in rows[1:]))


if __name__ == "__main__":
    main()
