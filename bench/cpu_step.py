"""Where a small model's CPU training step could go faster: alternatives measured side by side in one process.

Each comparison runs the project's code path and an alternative on the same inputs, checks that they agree, and
times them in alternating repeats (medians), so the ratios hold on a loaded machine:

* ``scan``    the selective scan (forward + backward) at the demo's shape: the CPU's data-sized cumsum form vs the
              fixed-chunk sync-free form that CUDA takes (:func:`pdmcli.ops.sync.forced`).
* ``linear``  HFINet-like per-point layers (1x1 Conv1d + BatchNorm + ReLU, as the model has them) vs the same
              weights applied with ``F.linear`` on channels-last tensors and BatchNorm over (B*N, C).
* ``step``    the demo preset's whole training step (forward, backward, AdamW): float32 vs bfloat16 autocast on
              the CPU, and per-sample time at batch 8 vs 16 vs 32 (what a larger batch buys on this CPU);
              ``--compile`` adds the step with the forward compiled (``train.compile``).
* ``encoder`` the same step with the photo read by the small CNN (``model.encoder: cnn``, widths 32 and 16, and
              width 32 sampled at its own resolution, ``model.feature_resolution: native``) instead of the raw
              pixels (``encoder: none``): what the CNN costs per step, and the CNN alone: its convolutions vs
              the whole encoder (its maps upsampled to the image).

    python -m bench.cpu_step [--repeats 5] [--quick]

``--quick`` (``make bench``): small shapes, 2 repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time


def _median_ms(fn, repeats: int, inner: int) -> float:
    fn()                                                    # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t0) / inner * 1e3)
    return statistics.median(times)


def side_by_side(fns: dict, repeats: int, inner: int) -> dict[str, float]:
    """Median ms per call of each function, the repeats interleaved (a, b, a, b, ...) so load drifts hit both."""
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            samples[name].append(_median_ms(fn, 1, inner))
    return {name: statistics.median(v) for name, v in samples.items()}


def scan_inputs(batch: int, channels: int, length: int, states: int, seed: int = 0):
    """u, delta (B, D, L), A (D, N), B, C (B, N, L), all requiring grad; A < 0 as a trained Mamba's."""
    import torch

    g = torch.Generator().manual_seed(seed)
    u = torch.randn(batch, channels, length, generator=g)
    delta = torch.randn(batch, channels, length, generator=g)
    A = -torch.rand(channels, states, generator=g) - 0.5
    B = torch.randn(batch, states, length, generator=g)
    C = torch.randn(batch, states, length, generator=g)
    return [t.requires_grad_() for t in (u, delta, A, B, C)]


def scan_grads(inputs, sync_free: bool):
    """(y, grads of sum(y^2)) of the pure-PyTorch scan with the CPU form or the sync-free form."""
    import torch

    from pdmcli.models.selective_scan import selective_scan_parallel
    from pdmcli.ops.sync import forced

    with forced(sync_free):
        y = selective_scan_parallel(*inputs, delta_softplus=True)
        return y.detach(), torch.autograd.grad(y.square().sum(), inputs)


def per_point_layers(channels: list[int], seed: int = 0):
    """The model's layer type: [(Conv1d 1x1 without bias, BatchNorm1d)] for consecutive widths."""
    import torch
    import torch.nn as nn

    torch.manual_seed(seed)
    return [(nn.Conv1d(a, b, 1, bias=False), nn.BatchNorm1d(b)) for a, b in zip(channels[:-1], channels[1:])]


def run_conv(layers, x):
    """x (B, C, N) through Conv1d + BN + ReLU -> (B, C', N), as the model computes it."""
    import torch.nn.functional as F

    for conv, bn in layers:
        x = F.relu(bn(conv(x)))
    return x


def run_linear(layers, x):
    """The same layers on channels-last: F.linear with the conv's weight, BN over (B*N, C) -> (B, C', N)."""
    import torch.nn.functional as F

    x = x.transpose(1, 2)
    for conv, bn in layers:
        x = F.linear(x, conv.weight[:, :, 0])
        x = F.relu(bn(x.reshape(-1, x.shape[-1])).reshape(x.shape))
    return x.transpose(1, 2)


def demo_step(batch: int, bf16: bool, seed: int = 0, overrides: tuple[str, ...] = (), compiled: bool = False):
    """A closure running one training step of the demo preset (random images, masks, R2N2 cameras, clouds):
    the trainer's step (:class:`pdmcli.train.step.TrainStep`: its objective, backward, clipping, AdamW, schedule);
    ``bf16``: ``train.precision: bf16`` (CPU bfloat16 autocast), else ``fp32``; ``overrides``: ``--set`` values
    on top of the preset; ``compiled``: the model's forward compiled as ``train.compile`` does
    (:func:`pdmcli.train.trainer.compile_model`)."""
    import dataclasses

    import torch

    from pdmcli.config import resolve_config
    from pdmcli.diffusion.schedulers import make_scheduler
    from pdmcli.geometry.cameras import Camera, camera_from_r2n2
    from pdmcli.models.pdm import build_model
    from pdmcli.train.batches import NoisedBatch
    from pdmcli.train.step import TrainStep
    from pdmcli.train.trainer import DenoisingObjective

    cfg = resolve_config(["demo"], list(overrides))
    torch.manual_seed(seed)
    model = build_model(cfg.model)
    if compiled:
        from pdmcli.train.trainer import compile_model

        compile_model(model)
    objective = DenoisingObjective(model, make_scheduler(cfg.diffusion), "image", cfg.model.num_categories > 0)
    train_cfg = dataclasses.replace(cfg.train, precision="bf16" if bf16 else "fp32", grad_accum=1)
    train_step = TrainStep(model, objective, train_cfg, max(1, train_cfg.resolved_steps(100)))
    g = torch.Generator().manual_seed(seed)
    n = cfg.model.num_points
    data = {"image": torch.rand(batch, 3, 224, 224, generator=g),
            "mask": (torch.rand(batch, 1, 224, 224, generator=g) > 0.5).float(),
            "camera": Camera.stack([camera_from_r2n2(30.0 * i, 25.0, 1.0) for i in range(batch)]),
            "category": torch.arange(batch) % 3}
    x0 = torch.randn(batch, n, 3, generator=g) * 0.5
    t = torch.randint(0, 1000, (batch,), generator=g)
    noise = torch.randn(batch, n, 3, generator=g)
    noised = NoisedBatch(x0, t, noise)

    def step():
        loss, _ = train_step.step(noised, data)
        return float(loss)

    return step


def main() -> None:
    import torch

    from bench._machine import add_common_args, describe

    ap = add_common_args(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--repeats", type=int, default=None, help="alternating repeats (default 5; quick 2)")
    ap.add_argument("--compile", action="store_true",
                    help="add the step with the forward compiled (train.compile; minutes of compilation first)")
    args = ap.parse_args()
    repeats = args.repeats or (2 if args.quick else 5)
    torch.set_num_threads(1)                      # small models run fastest on one thread here
    print(describe("cpu"))

    shape = (2, 32, 16, 8) if args.quick else (8, 128, 32, 8)          # the demo preset: B 8, D 128, L 32, N 8
    inputs = scan_inputs(*shape)
    (y_cpu, g_cpu), (y_free, g_free) = scan_grads(inputs, False), scan_grads(inputs, True)
    worst = max(float((a - b).abs().max() / b.abs().max().clamp_min(1e-30)) for a, b in
                zip([y_cpu, *g_cpu], [y_free, *g_free]))
    t = side_by_side({"cumsum (CPU)": lambda: scan_grads(inputs, False),
                      "sync-free (CUDA)": lambda: scan_grads(inputs, True)}, repeats, 5 if args.quick else 20)
    a, b = t.values()
    print(f"scan fwd+bwd B{shape[0]} D{shape[1]} L{shape[2]} N{shape[3]}: cumsum form {a:.2f} ms, sync-free form "
          f"{b:.2f} ms, cumsum is {b / a:.2f}x faster (forms agree to {worst:.1e} relative)")

    batch, points = (2, 128) if args.quick else (8, 512)
    widths = [67, 64, 64, 32] if args.quick else [199, 256, 256, 256, 128]   # the demo preset's HFINet widths
    layers = per_point_layers(widths)
    x = torch.randn(batch, widths[0], points, requires_grad=True)
    diff = float((run_conv(layers, x) - run_linear(layers, x)).detach().abs().max())
    t = side_by_side({"conv": lambda: run_conv(layers, x).square().mean().backward(),
                      "linear": lambda: run_linear(layers, x).square().mean().backward()},
                     repeats, 2 if args.quick else 10)
    a, b = t.values()
    print(f"per-point layers {widths} at B{batch} x {points} points, fwd+bwd: Conv1d {a:.1f} ms, channels-last "
          f"Linear {b:.1f} ms, ratio conv/linear {a / b:.2f} (outputs agree to {diff:.1e})")

    sizes = (2, 4) if args.quick else (8, 16, 32)
    fns = {f"fp32 B{b}": demo_step(b, False) for b in sizes}
    fns[f"bf16 B{sizes[0]}"] = demo_step(sizes[0], True)
    if args.compile:
        fns[f"compiled B{sizes[0]}"] = demo_step(sizes[0], False, compiled=True)
    t = side_by_side(fns, repeats, 1 if args.quick else 3)
    base = t[f"fp32 B{sizes[0]}"] / sizes[0]
    parts = [f"{k} {v:.0f} ms/step = {v / int(k.split('B')[1]):.1f} ms/sample ({base / (v / int(k.split('B')[1])):.2f}x "
             f"the B{sizes[0]} fp32 throughput)" for k, v in t.items()]
    print("demo-preset training step (fwd + bwd + AdamW): " + "; ".join(parts))

    # Every row names its encoder and resolution: the demo preset itself reads the CNN at its native resolution.
    encoders = {"pixels (encoder none)": ("model.encoder=none", "model.feature_resolution=image"),
                "cnn w32": ("model.encoder=cnn", "model.feature_resolution=image"),
                "cnn w16": ("model.encoder=cnn", "model.cnn_width=16", "model.feature_resolution=image"),
                "cnn w32 native (the demo's)": ("model.encoder=cnn", "model.feature_resolution=native")}
    t = side_by_side({k: demo_step(sizes[0], False, overrides=v) for k, v in encoders.items()}, repeats,
                     1 if args.quick else 3)
    base = t["pixels (encoder none)"]
    print(f"demo-preset training step at B{sizes[0]} by image encoder: "
          + "; ".join(f"{k} {v:.0f} ms ({v / base:.2f}x)" for k, v in t.items()))

    from pdmcli.models.encoders import SmallCNNEncoder

    cnn, images = SmallCNNEncoder(64, 32), torch.rand(sizes[0], 3, 224, 224)
    t = side_by_side({"convolutions": lambda: cnn.net(cnn.normalize(images)).square().mean().backward(),
                      "with the upsampling to 224": lambda: cnn(images).square().mean().backward()},
                     repeats, 1 if args.quick else 3)
    print(f"the small CNN alone at B{sizes[0]} (fwd + bwd): " + "; ".join(f"{k} {v:.0f} ms" for k, v in t.items()))


if __name__ == "__main__":
    main()
