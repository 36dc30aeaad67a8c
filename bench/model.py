"""Speed of the PDM network's parts, with ratios against baselines measured in this process.

    .venv/bin/python -m bench.model [--device cpu|cuda] [--quick] [--repeat 3] [--batch B]

1. Selective scan, L=128, d_inner=768, d_state=16, B=16, forward+backward: the chunked parallel scan vs the
   sequential reference (target >= 5x), vs mambapy's pscan when importable (``PYTHONPATH`` to an unpacked
   mambapy wheel; pure Python), and vs the fused mamba_ssm kernel on CUDA when installed.
2. Full denoiser forward+backward, PDM-B and PDM-S, N=4096 (encoder: cnn), B=16 on CUDA, B=2 on CPU.
3. One PDM block, SSM vs ``mixer: attention``, at 128 and 1024 tokens (targets: <= 1.2x attention at 128,
   <= 0.5x at 1024), forward+backward.
4. PDM-S forward+backward at 4096 vs 16384 points, batch B/2 (target <= 4.5x).

Every figure is the best of ``--repeat`` runs (fewer for the big models); timings on a shared machine are noisy.
``--quick`` (what ``make bench`` runs): 1 repeat, B=1 for the full denoisers, PDM-S only in 2 and 4, the
1024-token mixer figure skipped. FLOP counts and the fraction of the machine's matmul rate: bench/flops.py.
"""

from __future__ import annotations

import argparse
import time


def best_of(fn, repeat: int, sync=lambda: None) -> float:
    fn()  # warm-up (allocations, lazy init)
    sync()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    from bench._machine import add_common_args, describe, resolve, sync as _sync

    ap = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--batch", type=int, default=None,
                    help="batch of the full-denoiser figures (default 16 on CUDA, 2 on CPU: B=16 of PDM-B takes "
                         "minutes per step on a 2-core CPU)")
    args = ap.parse_args()
    if args.quick:
        args.repeat = 1

    import torch

    from pdmcli.geometry.cameras import Camera, camera_from_r2n2
    from pdmcli.models.blocks import PDMBlock
    from pdmcli.models.conditioning import Condition
    from pdmcli.models.config import ModelConfig
    from pdmcli.models.pdm import build_model
    from pdmcli.models.selective_scan import selective_scan_parallel, selective_scan_ref

    dev = resolve(args.device)

    def sync():
        _sync(dev)

    print(describe(args.device))
    torch.manual_seed(0)

    # ------------------------------------------------------------------ 1. selective scan
    B, D, L, N = 16, 768, 128, 16
    u = torch.randn(B, D, L, device=dev, requires_grad=True)
    delta = (torch.randn(B, D, L, device=dev) * 0.5 - 3).requires_grad_()
    A = (-torch.arange(1, N + 1.0, device=dev).repeat(D, 1)).requires_grad_()
    Bm = torch.randn(B, N, L, device=dev, requires_grad=True)
    Cm = torch.randn(B, N, L, device=dev, requires_grad=True)
    Dv = torch.ones(D, device=dev, requires_grad=True)
    z = torch.randn(B, D, L, device=dev, requires_grad=True)

    def scan_step(fn):
        return lambda: fn(u, delta, A, Bm, Cm, Dv, z, None, True).sum().backward()

    t_par = best_of(scan_step(selective_scan_parallel), args.repeat, sync)
    t_seq = best_of(scan_step(selective_scan_ref), args.repeat, sync)
    print(f"[scan] B={B} d_inner={D} L={L} d_state={N}, forward+backward")
    print(f"  parallel (chunked)   {t_par * 1e3:9.1f} ms")
    print(f"  sequential reference {t_seq * 1e3:9.1f} ms   speed-up {t_seq / t_par:5.2f}x (target >= 5x)")
    try:
        from mambapy.pscan import pscan

        def mambapy_step():
            dt = torch.nn.functional.softplus(delta).transpose(1, 2)               # (B, L, D)
            dA = torch.exp(dt.unsqueeze(-1) * A)                                    # (B, L, D, N)
            BX = dt.unsqueeze(-1) * Bm.transpose(1, 2).unsqueeze(2) * u.transpose(1, 2).unsqueeze(-1)
            hs = pscan(dA, BX)
            y = (hs @ Cm.transpose(1, 2).unsqueeze(-1)).squeeze(-1) + Dv * u.transpose(1, 2)
            (y * torch.nn.functional.silu(z.transpose(1, 2))).sum().backward()

        t_mp = best_of(mambapy_step, args.repeat, sync)
        print(f"  mambapy pscan        {t_mp * 1e3:9.1f} ms   ours vs mambapy {t_mp / t_par:5.2f}x")
    except ImportError:
        print("  mambapy pscan        not installed (unpack the mambapy wheel and put it on PYTHONPATH)")
    if dev.type == "cuda":
        try:
            from pdmcli.models.selective_scan import selective_scan_fused

            t_fused = best_of(scan_step(selective_scan_fused), args.repeat, sync)
            print(f"  fused mamba_ssm      {t_fused * 1e3:9.1f} ms   parallel/fused {t_par / t_fused:5.2f}x")
        except Exception as err:  # ConfigError when mamba_ssm is missing
            print(f"  fused mamba_ssm      unavailable ({err})")
    del u, delta, A, Bm, Cm, Dv, z

    # ------------------------------------------------------------------ helpers for the model figures
    def inputs(batch, points):
        x = torch.randn(batch, points, 3, device=dev) * 0.3
        t = torch.randint(0, 1000, (batch,), device=dev)
        cam = Camera.stack([camera_from_r2n2(30.0 * i, 20.0, 1.0, image_size=224) for i in range(batch)]).to(dev)
        cond = Condition(images=torch.rand(batch, 3, 224, 224, device=dev), camera=cam)
        return x, t, cond

    def model_step(model, batch, points):
        x, t, cond = inputs(batch, points)
        return lambda: model(x, t, cond).square().mean().backward()

    big_reps = 1 if dev.type == "cpu" else args.repeat
    batch = args.batch or (16 if dev.type == "cuda" else (1 if args.quick else 2))
    presets = ("S",) if args.quick and dev.type == "cpu" else ("B", "S")

    # ------------------------------------------------------------------ 2. full denoiser
    print(f"[denoiser] forward+backward, B={batch}, N=4096, encoder cnn (best of {big_reps})")
    t_s4096 = None
    for preset in presets:
        model = build_model(ModelConfig(preset=preset, encoder="cnn")).to(dev).train()
        t_model = best_of(model_step(model, batch, 4096), big_reps, sync)
        print(f"  PDM-{preset}  {t_model:8.2f} s")
        del model

    # ------------------------------------------------------------------ 3. SSM vs attention, one block
    print("[mixer] one PDM-B block (dim 384, LGA on), forward+backward, B=4")
    for tokens in ((128,) if args.quick else (128, 1024)):
        times = {}
        for mixer in ("mamba", "attention"):
            cfg = ModelConfig(mixer=mixer, num_groups=tokens)
            block = PDMBlock(cfg).to(dev)
            with torch.no_grad():  # non-zero gates, as in a trained block
                block.modulation[-1].weight.normal_(0, 0.02)
            h = torch.randn(4, tokens, cfg.dim, device=dev, requires_grad=True)
            temb = torch.randn(4, cfg.dim, device=dev)
            idx = torch.randint(0, tokens, (4, tokens, cfg.lga_k), device=dev)
            times[mixer] = best_of(lambda: block(h, temb, idx).sum().backward(), args.repeat, sync)
        ratio = times["mamba"] / times["attention"]
        target = "<= 1.2x" if tokens == 128 else "<= 0.5x"
        print(f"  {tokens:5d} tokens: SSM {times['mamba'] * 1e3:8.1f} ms, attention {times['attention'] * 1e3:8.1f} ms"
              f", SSM/attention {ratio:5.2f}x (target {target})")

    # ------------------------------------------------------------------ 4. points scaling
    pb = max(1, batch // 2)
    print(f"[points] PDM-S forward+backward, B={pb} (best of {big_reps})")
    model = build_model(ModelConfig(preset="S", encoder="cnn")).to(dev).train()
    t4 = best_of(model_step(model, pb, 4096), big_reps, sync)
    t16 = best_of(model_step(model, pb, 16384), big_reps, sync)
    print(f"  4096 points {t4:7.2f} s, 16384 points {t16:7.2f} s, ratio {t16 / t4:5.2f}x (target <= 4.5x)")


if __name__ == "__main__":
    main()
