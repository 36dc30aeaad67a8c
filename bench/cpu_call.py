"""The paper's network on a CPU: one PDM-B denoiser call at batch 1, 4096 points, side by side in one process.

    python -m bench.cpu_call [--quick] [--repeats N] [--profile]

Variants, timed interleaved (one call of each in turn, median of ``--repeats``): fp32 and bf16 autocast, each on 1
and 2 torch threads. The call is the sampler's (eval mode, no_grad, weights frozen:
:func:`pdmcli.models.frozen.frozen_weights`, the image features encoded once, as
:func:`pdmcli.diffusion.sampling.sample` does), with random weights (seed 0: times do not depend on them). Each
bf16 row also prints how far its output is from fp32's (relative RMS of the predicted noise). ``--profile``: where
the fp32 call's time goes (``torch.profiler``, self CPU time by op, one thread). On a machine shared with
other processes only the ratios of one run mean something: the absolute times move with the load.

The last lines price a full reconstruction from the per-call medians: the ViT once plus NFE calls (DDIM-50 + DWS:
55; a fast sampler + DWS: the NFE given by ``--nfe``), against the target of 10 s.
``--quick`` (``make bench``): the demo preset's network instead of PDM-B (seconds, not minutes), 3 repeats.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import time

import torch


#: The default preset's network: PDM-B with the reference's ViT-S/16 (random weights), 4096 points.
PDM_B = {"encoder_weights": "random"}


def _call_context(bf16: bool):
    """The sampler's context of a call (no_grad, frozen weights) and bf16 autocast when asked."""
    from pdmcli.models.frozen import frozen_weights

    stack = contextlib.ExitStack()
    stack.enter_context(torch.no_grad())
    stack.enter_context(frozen_weights())
    if bf16:
        stack.enter_context(torch.autocast("cpu", dtype=torch.bfloat16))
    return stack


def time_variants(model, inputs, variants: dict[str, tuple[bool, int]], repeats: int) -> dict[str, list[float]]:
    """Seconds per call of each variant (bf16, threads), interleaved; one warm-up call each."""
    times: dict[str, list[float]] = {name: [] for name in variants}
    for rep in range(repeats + 1):
        for name, (bf16, threads) in variants.items():
            torch.set_num_threads(threads)
            with _call_context(bf16):
                t0 = time.perf_counter()
                model(*inputs)
                dt = time.perf_counter() - t0
            if rep:                                       # the first round warms up
                times[name].append(dt)
    return times


def output_error(model, inputs) -> float:
    """Relative RMS difference of the bf16 call's output from the fp32 call's."""
    with _call_context(False):
        ref = model(*inputs).float()
    with _call_context(True):
        got = model(*inputs).float()
    return float((got - ref).pow(2).mean().sqrt() / ref.pow(2).mean().sqrt())


def encoder_seconds(model, image: torch.Tensor, bf16: bool, threads: int, repeats: int = 3) -> float:
    """Median seconds of one image encoding (the ViT, once per reconstruction) in a variant's settings."""
    torch.set_num_threads(threads)
    times = []
    with _call_context(bf16):
        model.encode_image(image)
        for _ in range(repeats):
            t0 = time.perf_counter()
            model.encode_image(image)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def profile(model, inputs, threads: int, rows: int = 15) -> str:
    """torch.profiler's table of the fp32 call's self CPU time by op."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as prof

    torch.set_num_threads(threads)
    with _call_context(False):
        model(*inputs)
        with prof(activities=[ProfilerActivity.CPU]) as p:
            model(*inputs)
    return p.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main(argv: list[str] | None = None) -> int:
    from bench._machine import describe
    from bench.opcount import build_call

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the demo preset's network, 3 repeats (make bench)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per variant (default 5; quick 3)")
    ap.add_argument("--profile", action="store_true", help="where the fp32 call's time goes (torch.profiler)")
    ap.add_argument("--nfe", type=int, default=25,
                    help="network calls of the fast sampler + DWS (default 25: the demo preset's)")
    args = ap.parse_args(argv)
    preset = "demo" if args.quick else PDM_B
    repeats = args.repeats or (3 if args.quick else 5)
    print(describe("cpu"))
    model, inputs = build_call("pdmcli", preset)
    label = "demo preset" if args.quick else "PDM-B"
    n_params = sum(p.numel() for p in model.parameters()) / 1e6
    print(f"{label}: {n_params:.2f} M parameters, batch 1, {inputs[0].shape[1]} points, {repeats} calls per variant "
          "(interleaved)")
    variants = {"fp32, 1 thread": (False, 1), "fp32, 2 threads": (False, 2), "bf16 autocast, 1 thread": (True, 1),
                "bf16 autocast, 2 threads": (True, 2)}
    times = time_variants(model, inputs, variants, repeats)
    base = statistics.median(times["fp32, 1 thread"])
    err = output_error(model, inputs)
    print("| variant | s / call (median) | min | vs fp32 1 thread |")
    print("|:--|--:|--:|--:|")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"| {name} | {med:.3f} | {min(ts):.3f} | {base / med:.2f}x |")
    print(f"bf16 autocast: relative RMS difference of the predicted noise from fp32: {err:.4f}")
    image = inputs[2].images
    fp32 = "fp32, 1 thread"
    best_name = min(times, key=lambda k: statistics.median(times[k]))
    for name in dict.fromkeys((fp32, best_name)):
        per_call = statistics.median(times[name])
        enc = encoder_seconds(model, image, *variants[name]) if image is not None else 0.0
        for nfe, what in ((55, "DDIM-50 + DWS"), (args.nfe, "fast sampler + DWS")):
            total = enc + nfe * per_call
            print(f"reconstruction, {name}: {what} ({nfe} calls) + the encoder once ({enc:.2f} s) = {total:.1f} s "
                  f"({total / 10:.2f}x the 10 s target)")
    if args.profile:
        print(profile(model, inputs, 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
