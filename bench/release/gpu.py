"""The one prepared GPU check (``bash bench/release/gpu_machine.sh`` = ``make gpu-check``): CUDA tests, the timm ViT,
fused vs pure scan, PDM-B training step, DDPM-1000 + DWS / DDIM-50 sampling, and the real pipeline (``pdm
train`` killed and resumed, ``pdm sample``, ``pdm eval``), written as a JSON and a markdown table.

    python -m bench.release.gpu [--device auto|cuda|cpu] [--require-cuda] [--out runs/gpu-check] [--budget 480]

Parts (each with its own time cap; every cap is also cut to what is left of ``--budget``, so the whole run
stays within 8 minutes on one GPU):

1. ``cuda_tests``: ``pytest -m cuda`` over the CUDA test files in a subprocess (JUnit XML parsed for the counts);
2. ``timm``: the agreement test of our ViT with timm's (``tests/test_vit_encoder.py``; timm is on the GPU
   machines);
3. ``scan``: mamba_ssm's fused selective scan against the pure-PyTorch scan at PDM-B's shape (outputs, every
   gradient, forward+backward time); the pure scan is timed even without mamba_ssm, and the reason the fused
   kernel is not used (not installed, or the import error) is printed once at the start;
4. ``train``: one PDM-B training step at batch 16 x 4096 points under bf16 autocast, the trainer's own step
   (its noise draw, then :class:`pdmcli.train.step.TrainStep`: TF32 setting, ``DenoisingObjective``, AdamW,
   clipping to a device tensor; no read-back of the loss inside a step);
5. ``sampling``: seconds per sample at batch 1 and peak memory, total and above the resident weights, of
   DDPM-1000 + DWS (recon model + prior) and DDIM-50 (the recon model alone on the GPU), through
   :func:`pdmcli.diffusion.sampling.sample` (CUDA graphs on), against the paper's 20.73 s / 0.39 GB (RTX 3090);
6. ``pipeline``: ``pdm synth`` -> ``preprocess`` -> ``train`` (the default preset, a few steps, SIGKILLed after
   its first checkpoint and rerun: it must resume) -> ``sample`` -> ``eval``, each ``python -m pdmcli`` in a
   subprocess.

Timed regions are preceded by warm-up calls and bracketed by ``torch.cuda.synchronize()``; peak memory is
``torch.cuda.max_memory_allocated`` (reset before the timed calls; null on the CPU), in GiB (2^30 bytes).
Without CUDA (``--device cpu``, or ``auto`` on a machine without one) the same code runs at tiny sizes in about
a minute: that is what the test suite runs; ``--require-cuda`` (the device script's) refuses instead, exit 2
with one line. Weights are random: none of these figures depends on them.

Exit status: 0 when no part failed (skipped and capped parts are not failures), 1 otherwise, 2 for
``--require-cuda`` without CUDA.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence


REPO = Path(__file__).resolve().parents[2]

#: The paper's Table 3 row of PDM (DDPM-1000 + DWS, batch 1, RTX 3090).
PAPER = {"seconds_per_sample": 20.73, "peak_memory_gb": 0.39, "device": "RTX 3090"}

#: Part names in run order, with the title the table shows.
PARTS = {"cuda_tests": "CUDA-marked tests (pytest -m cuda)",
         "timm": "our ViT against timm's",
         "scan": "selective scan: fused mamba_ssm vs pure PyTorch",
         "train": "training step",
         "sampling": "sampling at batch 1",
         "pipeline": "pdm train (killed, resumed) -> sample -> eval"}

#: Seconds given to each part on a GPU. They sum to 7 minutes; model building and the start-up take the rest
#: of the 8 (--budget 480 cuts the later caps when an earlier part ran long).
FULL_CAPS = {"cuda_tests": 80.0, "timm": 25.0, "scan": 35.0, "train": 60.0, "sampling": 110.0, "pipeline": 110.0}
#: ... and at the tiny CPU sizes (the test suite's run).
TINY_CAPS = {"cuda_tests": 60.0, "timm": 30.0, "scan": 10.0, "train": 15.0, "sampling": 20.0, "pipeline": 90.0}

#: The test files of part 1 (their cuda-marked tests).
CUDA_TEST_FILES = ("tests/test_cuda.py", "tests/test_selective_scan.py", "tests/test_sync_free.py")
#: The test of part 2.
TIMM_TEST = "tests/test_vit_encoder.py::test_timm_and_our_vit_agree"

GIB = 1024 ** 3


# ------------------------------------------------------------------------------------------ sizes
@dataclass(frozen=True)
class Sizes:
    """Every size the check uses; :func:`full_sizes` on a GPU, :func:`tiny_sizes` on the CPU."""

    full: bool
    train_batch: int
    image_size: int
    scan_shape: tuple[int, int, int, int]       # (B, D, L, N) of one Mamba branch's scan
    ddpm_steps: int
    ddim_steps: int
    warmup_ddim_steps: int                      # the sampling warm-up call (DDIM + DWS, both models)
    train_warmup: int
    train_iters: int
    scan_warmup: int
    scan_iters: int
    ddim_repeats: int
    # ModelConfig overrides; full mode: the default (reference) PDM-B with its ViT-S/16 untrained (no weights file
    # needed to time it)
    model: dict = field(default_factory=lambda: {"encoder_weights": "random"})

    def model_config(self):
        """The network: the default PDM-B in full mode, a tiny custom one otherwise."""
        from pdmcli.models.config import ModelConfig

        return ModelConfig(**self.model)


def full_sizes() -> Sizes:
    """PDM-B, batch 16 x 4096 points, 224 px images; the scan at PDM-B's (16, 768, 128, 16)."""
    from pdmcli.models.config import ModelConfig

    cfg = ModelConfig()
    return Sizes(full=True, train_batch=16, image_size=224,
                 scan_shape=(16, cfg.d_inner, cfg.num_groups, cfg.d_state), ddpm_steps=1000, ddim_steps=50,
                 warmup_ddim_steps=10, train_warmup=3, train_iters=20, scan_warmup=3, scan_iters=20,
                 ddim_repeats=3)


def tiny_sizes() -> Sizes:
    """A few-second stand-in of every part for the CPU (the same code paths)."""
    model = dict(preset="custom", dim=32, depth=2, num_points=256, num_groups=16, group_size=16, encoder="cnn",
                 encoder_channels=8, cnn_width=8, lga_k=4, hfinet_fp_channels=[32], hfinet_head_channels=[32])
    return Sizes(full=False, train_batch=2, image_size=64, scan_shape=(2, 64, 16, 4), ddpm_steps=20,
                 ddim_steps=5, warmup_ddim_steps=2, train_warmup=1, train_iters=3, scan_warmup=1, scan_iters=3,
                 ddim_repeats=2, model=model)


# ------------------------------------------------------------------------------------------ measuring
class Deadline:
    """The whole check's wall-clock budget; :meth:`cap` cuts a part's cap to what is left."""

    def __init__(self, budget_s: float):
        self.end = time.perf_counter() + float(budget_s)

    def left(self) -> float:
        return max(0.0, self.end - time.perf_counter())

    def cap(self, part_cap: float) -> float:
        return min(float(part_cap), self.left())


@dataclass
class Timing:
    """seconds: each timed call; warmup_seconds: each warm-up call; capped: the cap stopped the timed calls
    before ``iters`` (with no timed call at all when ``seconds`` is empty)."""

    seconds: list[float]
    warmup_seconds: list[float]
    capped: bool

    @property
    def median(self) -> float | None:
        return statistics.median(self.seconds) if self.seconds else None


def time_calls(fn: Callable[[], Any], device, *, warmup: int, iters: int, cap_s: float,
               before_timed: Callable[[], Any] | None = None,
               clock: Callable[[], float] = time.perf_counter) -> Timing:
    """Run ``fn`` ``warmup`` times, then up to ``iters`` timed times while the next call (predicted by the
    slowest call so far) still ends within ``cap_s`` of the start. Each call is synchronised on both sides
    (queued CUDA kernels count). At least one warm-up call always runs: the first call of anything on a
    GPU pays for allocations and kernel selection. ``before_timed`` runs between the warm-up and the timed
    calls (e.g. to reset the peak-memory counter)."""
    from bench._machine import sync

    start = clock()
    warm, timed = [], []
    for _ in range(max(1, warmup)):
        sync(device)
        t0 = clock()
        fn()
        sync(device)
        warm.append(clock() - t0)
        if clock() - start > cap_s:
            break
    if before_timed is not None:
        before_timed()
    while len(timed) < iters:
        worst = max(timed or warm)
        if clock() - start + worst > cap_s:
            break
        sync(device)
        t0 = clock()
        fn()
        sync(device)
        timed.append(clock() - t0)
    return Timing(timed, warm, len(timed) < iters)


def reset_peak(device) -> None:
    """Restart CUDA's peak-allocation counter (no-op on the CPU)."""
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)


def peak_gib(device) -> float | None:
    """``torch.cuda.max_memory_allocated`` since the last :func:`reset_peak`, GiB; None on the CPU (the
    process's RSS would not measure the same thing)."""
    import torch

    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    return torch.cuda.max_memory_allocated(device) / GIB


def allocated_gib(device) -> float | None:
    """Memory held right now (weights, optimiser state), GiB; None on the CPU."""
    import torch

    return torch.cuda.memory_allocated(device) / GIB if device.type == "cuda" else None


def _minus(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None else a - b


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else seconds * 1e3


def _part(name: str, status: str, cap_s: float, reason: str | None = None, **figures: Any) -> dict:
    """One part's record: status ok | skipped | capped | failed, why when not ok, and its figures."""
    return {"name": name, "title": PARTS[name], "status": status, "reason": reason, "cap_s": round(cap_s, 1),
            "figures": figures}


# ------------------------------------------------------------------------------------------ 1. CUDA tests
def part_cuda_tests(device, sizes: Sizes, cap_s: float, tests: Sequence[str] = ()) -> dict:
    """``pytest -m cuda [tests]`` in a fresh interpreter, stopped after ``cap_s``; the counts from its
    JUnit XML. Without CUDA every test skips, which the part reports as skipped (the collection still ran)."""
    import torch

    with tempfile.TemporaryDirectory(prefix="pdm-gpu-check-") as tmp:
        xml = Path(tmp) / "cuda-tests.xml"
        cmd = [sys.executable, "-m", "pytest", "-m", "cuda", "-p", "no:cacheprovider", f"--junitxml={xml}",
               *(tests or CUDA_TEST_FILES)]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=max(1.0, cap_s))
        except subprocess.TimeoutExpired:
            return _part("cuda_tests", "capped", cap_s, f"pytest -m cuda ran past its cap of {cap_s:.0f} s",
                         command=" ".join(cmd[2:]), seconds=round(time.perf_counter() - t0, 1))
        seconds = time.perf_counter() - t0
        counts = junit_counts(xml) if xml.is_file() else None
    tail = (proc.stdout + proc.stderr).strip().splitlines()[-1:] or [""]
    figs = dict(command=" ".join(cmd[2:]), seconds=round(seconds, 1), returncode=proc.returncode,
                summary=tail[0], **(counts or {}))
    if counts is None:
        return _part("cuda_tests", "failed", cap_s, f"pytest wrote no report (exit {proc.returncode}): {tail[0]}",
                     **figs)
    if counts["failed"] or counts["errors"]:
        return _part("cuda_tests", "failed", cap_s, f"{counts['failed']} failed, {counts['errors']} errors: "
                     + ", ".join(counts["failing"][:5]), **figs)
    if counts["collected"] == 0:
        return _part("cuda_tests", "failed", cap_s, "no cuda-marked test was collected", **figs)
    if device.type != "cuda" or not torch.cuda.is_available():
        return _part("cuda_tests", "skipped", cap_s, f"no CUDA device: the {counts['collected']} cuda-marked "
                     f"tests were collected and skipped", **figs)
    if counts["passed"] == 0:
        return _part("cuda_tests", "skipped", cap_s, f"all {counts['skipped']} cuda-marked tests skipped", **figs)
    return _part("cuda_tests", "ok", cap_s, None, **figs)


def junit_counts(path: Path) -> dict:
    """collected / passed / failed / errors / skipped and the failing tests' ids from a pytest JUnit XML."""
    root = ET.parse(path).getroot()
    cases = root.iter("testcase")
    out = {"collected": 0, "passed": 0, "failed": 0, "errors": 0, "skipped": 0, "failing": []}
    for case in cases:
        out["collected"] += 1
        kinds = {child.tag for child in case}
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        if "failure" in kinds:
            out["failed"] += 1
            out["failing"].append(name)
        elif "error" in kinds:
            out["errors"] += 1
            out["failing"].append(name)
        elif "skipped" in kinds:
            out["skipped"] += 1
        else:
            out["passed"] += 1
    return out


# ------------------------------------------------------------------------------------------ 2. timm
def part_timm(device, sizes: Sizes, cap_s: float) -> dict:
    """``pytest TIMM_TEST`` in a subprocess: our ViT against timm's on the same weights. Skipped (with the
    import error) where timm does not import."""
    try:
        import timm  # noqa: F401
    except Exception as exc:  # noqa: BLE001 -- missing, or failing against this torch
        return _part("timm", "skipped", cap_s, f"timm does not import: {type(exc).__name__}: {exc}")
    with tempfile.TemporaryDirectory(prefix="pdm-gpu-check-") as tmp:
        xml = Path(tmp) / "timm.xml"
        cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", f"--junitxml={xml}", TIMM_TEST]
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=max(1.0, cap_s))
        except subprocess.TimeoutExpired:
            return _part("timm", "capped", cap_s, f"the timm test ran past its cap of {cap_s:.0f} s")
        counts = junit_counts(xml) if xml.is_file() else None
    figs = dict(command=" ".join(cmd[2:]), seconds=round(time.perf_counter() - t0, 1), **(counts or {}))
    if counts is None or counts["failed"] or counts["errors"]:
        tail = (proc.stdout + proc.stderr).strip().splitlines()[-1:] or [""]
        return _part("timm", "failed", cap_s, f"the timm agreement test failed: {tail[0]}", **figs)
    if counts["passed"] != 1:
        return _part("timm", "skipped", cap_s, "the timm agreement test was skipped", **figs)
    return _part("timm", "ok", cap_s, None, **figs)


# ------------------------------------------------------------------------------------------ 3. scan
def fused_unavailable_reason(device) -> str | None:
    """Why mamba_ssm's fused scan cannot run here (not installed, or the import error's text), or None."""
    from pdmcli.models.selective_scan import fused_scan_unavailable_reason

    if device.type != "cuda":
        return "the fused kernel needs CUDA (device is cpu)"
    return fused_scan_unavailable_reason()


def scan_inputs(shape: tuple[int, int, int, int], device, seed: int = 0) -> dict:
    """fp32 inputs of one Mamba branch's scan, distributed as in a freshly initialised MambaMixer (steps
    softplus(bias) in [1e-3, 0.1], A = -(1..N)), so the chunking does what it does in the model."""
    import torch

    batch, channels, length, states = shape
    g = torch.Generator().manual_seed(seed)
    dt = torch.exp(torch.rand(channels, generator=g) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
    t = {"u": torch.randn(batch, channels, length, generator=g),
         "delta": 0.1 * torch.randn(batch, channels, length, generator=g),
         "A": -torch.arange(1, states + 1, dtype=torch.float32).repeat(channels, 1),
         "B": torch.randn(batch, states, length, generator=g), "C": torch.randn(batch, states, length, generator=g),
         "D": torch.ones(channels), "z": torch.randn(batch, channels, length, generator=g),
         "delta_bias": dt + torch.log(-torch.expm1(-dt))}
    return {k: v.to(device).requires_grad_() for k, v in t.items()}


def scan_fwd_bwd(impl: str, inputs: dict, grad_out) -> tuple[Any, list]:
    """y and the gradients of every input for ``selective_scan(..., impl=impl)`` with softplus'd steps."""
    import torch

    from pdmcli.models.selective_scan import selective_scan

    names = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")
    y = selective_scan(*(inputs[k] for k in names), delta_softplus=True, impl=impl)
    grads = torch.autograd.grad(y, [inputs[k] for k in names], grad_out)
    return y.detach(), [g.detach() for g in grads]


def rel_diff(a, b) -> float:
    """max |a - b| / max |b| (0 when both are zero)."""
    scale = float(b.abs().max())
    return float((a.float() - b.float()).abs().max()) / scale if scale > 0 else float((a - b).abs().max())


def part_scan(device, sizes: Sizes, cap_s: float) -> dict:
    """Pure scan (``impl="parallel"``) forward+backward timed at ``sizes.scan_shape``; with mamba_ssm the
    fused kernel too, its output and gradients compared with the pure scan's (relative max difference)."""
    import torch

    inputs = scan_inputs(sizes.scan_shape, device)
    grad_out = torch.randn(sizes.scan_shape[:3], generator=torch.Generator().manual_seed(1)).to(device)
    reason = fused_unavailable_reason(device)
    share = cap_s if reason else cap_s / 2
    t_par = time_calls(lambda: scan_fwd_bwd("parallel", inputs, grad_out), device, warmup=sizes.scan_warmup,
                       iters=sizes.scan_iters, cap_s=share)
    figs: dict[str, Any] = {"shape_BDLN": list(sizes.scan_shape), "dtype": "float32",
                            "parallel_ms": _ms(t_par.median), "parallel_calls": len(t_par.seconds),
                            "fused_ms": None, "speedup_fused_vs_parallel": None}
    if reason:
        return _part("scan", "skipped", cap_s, f"fused scan not compared: {reason}", **figs)
    y_p, g_p = scan_fwd_bwd("parallel", inputs, grad_out)
    y_f, g_f = scan_fwd_bwd("fused", inputs, grad_out)
    figs["rel_diff_y"] = rel_diff(y_f, y_p)
    figs["rel_diff_grads_max"] = max(rel_diff(a, b) for a, b in zip(g_f, g_p))
    t_fus = time_calls(lambda: scan_fwd_bwd("fused", inputs, grad_out), device, warmup=sizes.scan_warmup,
                       iters=sizes.scan_iters, cap_s=max(0.0, cap_s - sum(t_par.seconds + t_par.warmup_seconds)))
    figs.update(fused_ms=_ms(t_fus.median), fused_calls=len(t_fus.seconds))
    if t_par.median and t_fus.median:
        figs["speedup_fused_vs_parallel"] = t_par.median / t_fus.median
    # The existing fused-vs-reference test's tolerances (1e-3 on y, 1e-2 on the gradients), relative here.
    if figs["rel_diff_y"] > 1e-3 or figs["rel_diff_grads_max"] > 1e-2:
        return _part("scan", "failed", cap_s, f"fused and parallel scans disagree: relative max difference "
                     f"y {figs['rel_diff_y']:.2e}, gradients {figs['rel_diff_grads_max']:.2e}", **figs)
    if t_fus.median is None or t_par.median is None:
        return _part("scan", "capped", cap_s, "the cap left no timed call", **figs)
    return _part("scan", "ok", cap_s, None, **figs)


# ------------------------------------------------------------------------------------------ 4. train
def random_batch(batch: int, num_points: int, image_size: int, device) -> dict:
    """A collated-batch stand-in: random clouds, images and masks, R2N2 cameras (step time does not depend
    on the data)."""
    import torch

    from pdmcli.geometry.cameras import Camera, camera_from_r2n2

    g = torch.Generator().manual_seed(0)
    cam = Camera.stack([camera_from_r2n2(30.0 + 40.0 * i, 25.0, 0.8, image_size=image_size) for i in range(batch)])
    b = {"points": 0.3 * torch.randn(batch, num_points, 3, generator=g),
         "image": torch.rand(batch, 3, image_size, image_size, generator=g),
         "mask": torch.ones(batch, 1, image_size, image_size), "camera": cam}
    from pdmcli.data.dataset import batch_to

    return batch_to(b, device)


def make_train_step(cfg, device, batch: dict, *, precision: str = "bf16"):
    """(model, step, dtype) where ``step()`` is one optimiser step as :class:`pdmcli.train.trainer.Trainer.fit`
    runs it: its noise draw (uploaded without a blocking copy), then the trainer's own step
    (:class:`pdmcli.train.step.TrainStep` with the default ``train:`` section at ``precision``: TF32 on CUDA
    unless fp32, the ``DenoisingObjective`` under autocast, backward, clipping to a device tensor, AdamW, the LR
    schedule, the EMA when the config keeps one). Nothing is read back inside a step: ``step()`` returns the
    loss as a device tensor (the trainer reads it at log steps only)."""
    import dataclasses

    import torch

    from pdmcli.diffusion.config import DiffusionConfig
    from pdmcli.diffusion.schedulers import make_scheduler
    from pdmcli.models.pdm import build_model
    from pdmcli.train.batches import draw_training_noise
    from pdmcli.train.config import TrainConfig
    from pdmcli.train.step import TrainStep
    from pdmcli.train.trainer import DenoisingObjective

    tc, dc = dataclasses.replace(TrainConfig(), precision=precision), DiffusionConfig()
    torch.manual_seed(0)
    model = build_model(cfg).to(device)
    sched = make_scheduler(dc)
    objective = DenoisingObjective(model, sched, "image", False).train()
    train_step = TrainStep(model, objective, tc, 100_000, device)
    amp = train_step.amp_dtype
    positions = list(range(batch["points"].shape[0]))
    counter = [0]

    def step():
        nb = draw_training_noise(batch["points"], positions, counter[0], 0, sched.num_train_steps, cfg.num_points)
        counter[0] += 1
        loss, _ = train_step.step(nb, batch)
        return loss

    return model, step, (str(amp).replace("torch.", "") if amp is not None else "float32")


def part_train(device, sizes: Sizes, cap_s: float) -> dict:
    """Seconds per optimiser step (median of the timed steps after warm-up) and the peak memory of the
    timed steps (weights, AdamW state and activations), total and above what stays resident between steps."""
    import torch

    from pdmcli.models.pdm import count_parameters

    cfg = sizes.model_config()
    t0 = time.perf_counter()
    batch = random_batch(sizes.train_batch, cfg.num_points, sizes.image_size, device)
    model, step, dtype = make_train_step(cfg, device, batch)
    build_s = time.perf_counter() - t0
    losses: list = []
    resident: list = []

    def before_timed():
        reset_peak(device)                    # after the warm-up: AdamW's state exists, the peak is a steady step's
        resident.append(allocated_gib(device))

    timing = time_calls(lambda: losses.append(step()), device, warmup=sizes.train_warmup, iters=sizes.train_iters,
                        cap_s=max(0.0, cap_s - build_s), before_timed=before_timed)
    finite = bool(torch.stack(losses).isfinite().all()) if losses else True      # one read, after the timing
    peak = peak_gib(device)
    figs = {"model": f"dim {cfg.dim} depth {cfg.depth} ({cfg.preset})",
            "parameters_m": count_parameters(model) / 1e6, "batch": sizes.train_batch, "points": cfg.num_points,
            "image_px": sizes.image_size, "autocast": dtype, "seconds_per_step": timing.median,
            "tf32": bool(torch.backends.cuda.matmul.allow_tf32) if device.type == "cuda" else None,
            "steps_per_second": 1.0 / timing.median if timing.median else None,
            "timed_steps": len(timing.seconds), "warmup_steps": len(timing.warmup_seconds),
            "peak_memory_gib": peak, "resident_gib": resident[0] if resident else None,
            "peak_above_resident_gib": _minus(peak, resident[0] if resident else None),
            "hours_per_100k_steps": timing.median * 1e5 / 3600 if timing.median else None,
            "losses_finite": finite}
    if not figs["losses_finite"]:
        return _part("train", "failed", cap_s, "a training loss was not finite", **figs)
    if timing.median is None:
        return _part("train", "capped", cap_s, f"the warm-up ({sum(timing.warmup_seconds):.1f} s) left no "
                     f"timed step within the cap", **figs)
    return _part("train", "ok", cap_s, None, **figs)


# ------------------------------------------------------------------------------------------ 5. sampling
class _OverCap(Exception):
    """Raised from the sampler's progress callback when a run passes its cap."""


def nfe_done(steps_done: int, windows: Sequence) -> int:
    """Network evaluations after ``steps_done`` grid steps: one per step, two inside a DWS window."""
    extra = sum(max(0, min(steps_done, w.start + w.length) - w.start) for w in windows)
    return steps_done + extra


def build_samplers(sizes: Sizes, device):
    """(recon model, prior, condition at batch 1, DWS plan, scheduler factory) for :class:`SamplingPipeline`
    (built per call in :func:`time_sample`, as ``pdm sample`` builds its one):
    the prior is the same network with ``conditioning: none``; the DWS plan the sample config's default
    (``sample.fusion: dws``), built by :func:`pdmcli.diffusion.fusion.fusion_plan` as ``pdm sample`` builds it."""
    import dataclasses

    import torch

    from pdmcli.diffusion.config import DiffusionConfig, SampleConfig
    from pdmcli.diffusion.fusion import fusion_plan
    from pdmcli.diffusion.sampling import scheduler_for
    from pdmcli.models.conditioning import condition_from_batch
    from pdmcli.models.pdm import build_model

    cfg = sizes.model_config()
    torch.manual_seed(0)
    recon = build_model(cfg).to(device).eval()
    prior = build_model(dataclasses.replace(cfg, conditioning="none")).to(device).eval()
    cond = condition_from_batch(random_batch(1, cfg.num_points, sizes.image_size, device), conditioning="image",
                                use_category=False)
    dc = DiffusionConfig()

    def scheduler(kind: str, steps: int):
        return scheduler_for(dc, SampleConfig(sampler=kind, steps=steps))

    return recon, prior, cond, fusion_plan(SampleConfig()), scheduler


def time_sample(recon, prior, cond, dws, sched, device, cap_s: float) -> dict:
    """One sampling call at batch 1, timed and its peak memory taken (total, and above what was resident when
    it started: the weights on the GPU); past ``cap_s`` the call is stopped from the progress callback and the
    whole call's time extrapolated by network evaluations (``complete`` false). ``graph_note``: why a network
    ran without its CUDA graph, if one did."""
    import warnings

    from bench._machine import sync

    from pdmcli.inference.pipeline import SamplingPipeline

    import torch

    windows = dws.windows(sched.timesteps, sched.num_train_steps) if dws is not None else []
    total_nfe = nfe_done(len(sched.timesteps), windows)
    done = [0]

    def progress(i: int, n: int) -> None:
        done[0] = i
        if time.perf_counter() - t0 > cap_s:
            raise _OverCap

    gen = [torch.Generator().manual_seed(0)]
    reset_peak(device)
    resident = allocated_gib(device)
    sync(device)
    t0 = time.perf_counter()
    complete = True
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            pipe = SamplingPipeline(recon, sched, recon.cfg.num_points, prior=prior if dws else None, fusion=dws)
            res = pipe.sample(cond, gen, progress=progress)
            finite = bool(res.points.isfinite().all())
        except _OverCap:
            complete, finite = False, None
    sync(device)
    elapsed = time.perf_counter() - t0
    evaluated = total_nfe if complete else nfe_done(done[0], windows)
    peak = peak_gib(device)
    notes = sorted({str(w.message) for w in caught if "graph" in str(w.message)})
    return {"seconds": elapsed if complete else elapsed * total_nfe / max(1, evaluated), "complete": complete,
            "measured_seconds": elapsed, "nfe": total_nfe, "nfe_evaluated": evaluated, "finite": finite,
            "peak_memory_gib": peak, "resident_gib": resident, "peak_above_resident_gib": _minus(peak, resident),
            "graph_note": "; ".join(notes) or None}


def part_sampling(device, sizes: Sizes, cap_s: float) -> dict:
    """Warm-up (a short DDIM + DWS call through both models), then DDIM-N (no DWS, median of a few calls, the
    prior moved off the GPU so that only the weights it uses are resident) and DDPM-1000 + DWS (one call), each
    at batch 1, fp32 as ``pdm sample`` runs."""
    import torch

    t_start = time.perf_counter()
    recon, prior, cond, dws, scheduler = build_samplers(sizes, device)
    left = lambda: max(0.0, cap_s - (time.perf_counter() - t_start))  # noqa: E731
    warm = time_sample(recon, prior, cond, dws, scheduler("ddim", sizes.warmup_ddim_steps), device, left())
    prior.to("cpu")
    if device.type == "cuda":
        torch.cuda.empty_cache()
    ddim = [time_sample(recon, None, cond, None, scheduler("ddim", sizes.ddim_steps), device, left() / 4)
            for _ in range(sizes.ddim_repeats)]
    prior.to(device)
    ddpm = time_sample(recon, prior, cond, dws, scheduler("ddpm", sizes.ddpm_steps), device, left())
    ddim_s = statistics.median(r["seconds"] for r in ddim)
    cuda = device.type == "cuda"
    worst_ddim = max(ddim, key=lambda r: r["peak_memory_gib"] or 0.0)
    figs = {"model": f"dim {recon.cfg.dim} depth {recon.cfg.depth} ({recon.cfg.preset}) + prior",
            "points": recon.cfg.num_points, "precision": "float32", "warmup_seconds": warm["measured_seconds"],
            "weights_recon_gib": ddim[0]["resident_gib"], "weights_recon_prior_gib": ddpm["resident_gib"],
            "ddpm_name": f"DDPM-{sizes.ddpm_steps} + DWS ({dws.schedule})", "ddpm_nfe": ddpm["nfe"],
            "ddpm_seconds_per_sample": ddpm["seconds"], "ddpm_complete": ddpm["complete"],
            "ddpm_nfe_evaluated": ddpm["nfe_evaluated"], "ddpm_peak_memory_gib": ddpm["peak_memory_gib"],
            "ddpm_peak_above_weights_gib": ddpm["peak_above_resident_gib"],
            "ddim_name": f"DDIM-{sizes.ddim_steps}", "ddim_nfe": ddim[0]["nfe"], "ddim_seconds_per_sample": ddim_s,
            "ddim_calls": len(ddim), "ddim_complete": all(r["complete"] for r in ddim),
            "ddim_peak_memory_gib": worst_ddim["peak_memory_gib"] if cuda else None,
            "ddim_peak_above_weights_gib": worst_ddim["peak_above_resident_gib"] if cuda else None,
            "cuda_graphs": ("on" if cuda else "off (CPU)") if not any(r["graph_note"] for r in (warm, ddpm, *ddim))
            else next(r["graph_note"] for r in (warm, ddpm, *ddim) if r["graph_note"]),
            "speedup_ddim_vs_ddpm": ddpm["seconds"] / ddim_s if ddim_s else None,
            "paper_seconds_per_sample": PAPER["seconds_per_sample"], "paper_peak_memory_gb": PAPER["peak_memory_gb"],
            # A ratio to the paper only where the sizes are the paper's (PDM-B, 4096 points, 1000 steps).
            "ratio_to_paper_seconds": ddpm["seconds"] / PAPER["seconds_per_sample"] if sizes.full else None,
            "ratio_to_paper_memory": (ddpm["peak_memory_gib"] / PAPER["peak_memory_gb"]
                                      if sizes.full and ddpm["peak_memory_gib"] is not None else None)}
    if any(r["finite"] is False for r in (warm, ddpm, *ddim)):
        return _part("sampling", "failed", cap_s, "a sample was not finite", **figs)
    if not (ddpm["complete"] and figs["ddim_complete"]):
        return _part("sampling", "capped", cap_s, f"stopped at the cap after {ddpm['nfe_evaluated']}/"
                     f"{ddpm['nfe']} DDPM evaluations: seconds per sample extrapolated by NFE", **figs)
    return _part("sampling", "ok", cap_s, None, **figs)


# ------------------------------------------------------------------------------------------ 6. pipeline
def _pdm(args: Sequence[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    """``python -m pdmcli ARGS`` in a subprocess (the user's code path, installed package), within ``timeout``."""
    return subprocess.run([sys.executable, "-m", "pdmcli", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=max(1.0, timeout))


def part_pipeline(device, sizes: Sizes, cap_s: float, work: Path) -> dict:
    """The real CLI on synthetic data, in ``work``: synth (2 categories x 4 objects, 1 view) -> preprocess ->
    train (the default preset on CUDA, tiny on the CPU; a few steps, a checkpoint every 2) SIGKILLed once its
    first checkpoint exists, then rerun (it must say it resumed, and finish) -> sample (DDIM-10) -> eval (a
    finite CD)."""
    import shutil
    import signal

    from pdmcli.rundir import RunDir

    t0 = time.perf_counter()
    left = lambda: cap_s - (time.perf_counter() - t0)  # noqa: E731
    shutil.rmtree(work, ignore_errors=True)                  # a fresh run every time: train must start from 0
    work.mkdir(parents=True, exist_ok=True)
    data, run = work / "data", work / "run"
    preset = (["--config", "default", "--set", "model.encoder_weights=random", "--set", "train.batch_size=4"]
              if sizes.full else ["--config", "tiny"])
    steps = 6
    common = [*preset, "--set", f"train.steps={steps}", "--set", "train.checkpoint_every=2",
              "--set", "train.log_every=1", "--set", f"device={'cuda' if device.type == 'cuda' else 'cpu'}"]
    log: list[dict] = []

    def step(name: str, args: Sequence[str]) -> subprocess.CompletedProcess:
        s0 = time.perf_counter()
        proc = _pdm(args, work, left())
        log.append({"step": name, "seconds": round(time.perf_counter() - s0, 1), "exit": proc.returncode})
        if proc.returncode != 0:
            tail = (proc.stdout + proc.stderr).strip().splitlines()[-1:] or [""]
            raise RuntimeError(f"pdm {name} exited {proc.returncode}: {tail[0][:200]}")
        return proc

    try:
        step("synth", ["synth", data, "--categories", "chair,airplane", "--per-category", 4, "--views", 1,
                       "--seed", 0, "--quiet"])
        step("preprocess", ["preprocess", "--run", run, "--dataset", "r2n2", "--root", data, "--categories",
                            "chair,airplane", *common, "--quiet"])
        train = ["train", "--run", run, "--split", "100pct", *common]
        ckpts = RunDir(run).recon("100pct").checkpoints
        s0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "pdmcli", *map(str, train)], cwd=work,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        while proc.poll() is None and not list(ckpts.glob("step-*.pt")) and left() > 0:
            time.sleep(0.2)
        killed = proc.poll() is None
        if killed:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
        log.append({"step": "train (killed after its first checkpoint)" if killed else "train (ended before the kill)",
                    "seconds": round(time.perf_counter() - s0, 1), "exit": proc.returncode})
        if not killed:
            raise RuntimeError(f"pdm train ended (exit {proc.returncode}) before its first checkpoint could be "
                               f"killed")
        first = sorted(p.name for p in ckpts.glob("step-*.pt"))
        resumed = step("train (rerun)", train)
        said = "resume" in (resumed.stdout + resumed.stderr)
        step("sample", ["sample", "--run", run, "--split", "100pct", *common, "--sampler", "ddim", "--steps", 10,
                        "--quiet"])
        step("eval", ["eval", "--run", run, "--split", "100pct", *common, "--quiet"])
    except subprocess.TimeoutExpired as err:
        return _part("pipeline", "capped", cap_s, f"a pdm command ran past the cap: {' '.join(err.cmd[3:5])}",
                     steps=log)
    except RuntimeError as err:
        return _part("pipeline", "failed", cap_s, str(err), steps=log)
    metrics_files = sorted(RunDir(run).eval_dir("100pct").rglob("metrics.json"))
    cd = None
    if metrics_files:
        cd = _find_number(json.loads(metrics_files[0].read_text(encoding="utf-8")), "cd")
    figs = {"steps": log, "checkpoints_at_kill": first, "resumed": said, "train_steps": steps,
            "preset": "default (PDM-B)" if sizes.full else "tiny", "eval_cd": cd}
    if not said:
        return _part("pipeline", "failed", cap_s, "the rerun of pdm train did not resume from the checkpoint",
                     **figs)
    if cd is None or not math.isfinite(cd):
        return _part("pipeline", "failed", cap_s, f"pdm eval wrote no finite CD ({metrics_files[:1]})", **figs)
    return _part("pipeline", "ok", cap_s, None, **figs)


def _find_number(obj: Any, key: str) -> float | None:
    """The first number stored under a key starting with ``key`` anywhere in a JSON document."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k.lower().startswith(key) and isinstance(v, (int, float)) and not isinstance(v, bool):
                return float(v)
        for v in obj.values():
            found = _find_number(v, key)
            if found is not None:
                return found
    if isinstance(obj, list):
        for v in obj:
            found = _find_number(v, key)
            if found is not None:
                return found
    return None


# ------------------------------------------------------------------------------------------ the run
def run_check(device, sizes: Sizes, *, budget_s: float, caps: dict, cuda_tests: Sequence[str] = (),
              only: Sequence[str] = tuple(PARTS), work: Path | None = None) -> dict:
    """Every part in order (a part that raises is recorded as failed, the others still run); the record.
    work: the pipeline part's folder (a temporary one when None)."""
    import torch

    from bench._machine import describe

    deadline = Deadline(budget_s)
    t0 = time.perf_counter()
    fused = fused_unavailable_reason(device)
    print(f"fused selective scan: {'used (mamba_ssm)' if fused is None else 'not used: ' + fused}", flush=True)
    tmp = tempfile.TemporaryDirectory(prefix="pdm-gpu-pipeline-") if work is None else None
    work = Path(tmp.name) if tmp is not None else Path(work)
    runners = {"cuda_tests": lambda cap: part_cuda_tests(device, sizes, cap, cuda_tests),
               "timm": lambda cap: part_timm(device, sizes, cap),
               "scan": lambda cap: part_scan(device, sizes, cap), "train": lambda cap: part_train(device, sizes, cap),
               "sampling": lambda cap: part_sampling(device, sizes, cap),
               "pipeline": lambda cap: part_pipeline(device, sizes, cap, work)}
    parts = []
    for name in PARTS:
        cap = deadline.cap(caps[name])
        if name not in only:
            parts.append(_part(name, "skipped", cap, "not selected (--only)"))
            continue
        if cap <= 0:
            parts.append(_part(name, "skipped", 0.0, f"the --budget of {budget_s:.0f} s was used up"))
            continue
        p0 = time.perf_counter()
        try:
            rec = runners[name](cap)
        except Exception as exc:  # one broken part (e.g. CUDA out of memory) must not lose the others
            rec = _part(name, "failed", cap, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
        rec["wall_s"] = round(time.perf_counter() - p0, 2)
        parts.append(rec)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    if tmp is not None:
        tmp.cleanup()
    return {"machine": describe(device.type), "device": _device_info(device), "mode": "full" if sizes.full else "tiny",
            "sizes": asdict(sizes), "budget_s": budget_s, "wall_s": round(time.perf_counter() - t0, 2),
            "fused_scan": "used" if fused is None else f"not used: {fused}",
            "date": time.strftime("%Y-%m-%d %H:%M:%S"), "parts": parts}


def _device_info(device) -> dict:
    """The accelerator the figures come from (and the matmul settings that change them)."""
    import torch

    info = {"type": device.type, "torch": torch.__version__, "cuda": torch.version.cuda}
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info.update(name=props.name, memory_gb=props.total_memory / GIB, capability=f"{props.major}.{props.minor}",
                    tf32_matmul=torch.backends.cuda.matmul.allow_tf32, tf32_cudnn=torch.backends.cudnn.allow_tf32)
    return info


# ------------------------------------------------------------------------------------------ the table
def _fmt(v: Any, unit: str = "", digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}{unit}"
    return f"{v}{unit}"


def figure_rows(rec: dict) -> list[tuple[str, str, str, str]]:
    """(part, figure, value, reference or ratio) rows of the table."""
    p = {part["name"]: part for part in rec["parts"]}
    rows: list[tuple[str, str, str, str]] = []
    f = p["cuda_tests"]["figures"]
    if "collected" in f:
        rows.append(("cuda_tests", "passed / failed / errors / skipped of collected",
                     f"{f['passed']} / {f['failed']} / {f['errors']} / {f['skipped']} of {f['collected']}",
                     f"{_fmt(f.get('seconds'), ' s')}"))
    f = p["scan"]["figures"]
    if "parallel_ms" in f:
        shape = "x".join(map(str, f["shape_BDLN"]))
        rows.append(("scan", f"pure scan fwd+bwd, (B,D,L,N) = {shape}", _fmt(f["parallel_ms"], " ms"), ""))
        rows.append(("scan", "fused scan fwd+bwd", _fmt(f["fused_ms"], " ms"),
                     f"{_fmt(f['speedup_fused_vs_parallel'])}x vs pure" if f["speedup_fused_vs_parallel"] else ""))
        if "rel_diff_y" in f:
            rows.append(("scan", "fused vs pure: relative max diff y / grads",
                         f"{f['rel_diff_y']:.1e} / {f['rel_diff_grads_max']:.1e}", "tolerance 1e-3 / 1e-2"))
    f = p["timm"]["figures"]
    if "collected" in f:
        rows.append(("timm", "our ViT vs timm's on the same weights", "agree" if f["passed"] == 1 else "–",
                     _fmt(f.get("seconds"), " s")))
    f = p["train"]["figures"]
    if "seconds_per_step" in f:
        what = f"{f['model']}, {f['parameters_m']:.2f} M params, B={f['batch']} x {f['points']}, {f['autocast']}"
        tf32 = {True: ", TF32", False: ", no TF32", None: ""}[f.get("tf32")]
        rows.append(("train", f"s / step ({what}{tf32})", _fmt(f["seconds_per_step"], " s"),
                     f"{_fmt(f['hours_per_100k_steps'], ' h')} per 100k steps"))
        rows.append(("train", "peak memory (timed steps), GiB: total / above the resident weights + AdamW state",
                     f"{_fmt(f['peak_memory_gib'], ' GiB')} / {_fmt(f['peak_above_resident_gib'], ' GiB')}",
                     f"resident {_fmt(f['resident_gib'], ' GiB')}"))
    f = p["sampling"]["figures"]
    if "ddpm_seconds_per_sample" in f:
        est = "" if f["ddpm_complete"] else " (extrapolated)"
        paper = (f"paper {f['paper_seconds_per_sample']} s ({PAPER['device']}): "
                 f"{_fmt(f['ratio_to_paper_seconds'])}x" if f["ratio_to_paper_seconds"] is not None
                 else "paper 20.73 s (not comparable at tiny sizes)")
        rows.append(("sampling", f"{f['ddpm_name']}, NFE {f['ddpm_nfe']}: s / sample{est} (CUDA graphs: "
                     f"{f['cuda_graphs']})", _fmt(f["ddpm_seconds_per_sample"], " s"), paper))
        mem = (f"paper {f['paper_peak_memory_gb']} GB: {_fmt(f['ratio_to_paper_memory'])}x (total)"
               if f["ratio_to_paper_memory"] is not None else "paper 0.39 GB")
        rows.append(("sampling", f"{f['ddpm_name']}: peak memory, GiB: total / above the weights "
                     f"({_fmt(f['weights_recon_prior_gib'], ' GiB')}, both models)",
                     f"{_fmt(f['ddpm_peak_memory_gib'], ' GiB')} / {_fmt(f['ddpm_peak_above_weights_gib'], ' GiB')}",
                     mem))
        rows.append(("sampling", f"{f['ddim_name']}, NFE {f['ddim_nfe']}: s / sample",
                     _fmt(f["ddim_seconds_per_sample"], " s"),
                     f"{_fmt(f['speedup_ddim_vs_ddpm'])}x faster than DDPM" if f["speedup_ddim_vs_ddpm"] else ""))
        rows.append(("sampling", f"{f['ddim_name']}: peak memory, GiB: total / above the weights "
                     f"({_fmt(f['weights_recon_gib'], ' GiB')}, the recon model alone)",
                     f"{_fmt(f['ddim_peak_memory_gib'], ' GiB')} / {_fmt(f['ddim_peak_above_weights_gib'], ' GiB')}",
                     ""))
    f = p["pipeline"]["figures"]
    if f.get("steps"):
        rows.append(("pipeline", f"pdm synth -> preprocess -> train ({f.get('preset', '')}, killed at "
                     f"{', '.join(f.get('checkpoints_at_kill') or []) or '-'}, rerun: "
                     f"{'resumed' if f.get('resumed') else 'not resumed'}) -> sample -> eval",
                     " + ".join(f"{s['step'].split(' ')[0]} {s['seconds']:.0f} s" for s in f["steps"]),
                     f"eval CD {_fmt(f.get('eval_cd'))}"))
    return rows


def format_markdown(rec: dict) -> str:
    """The report: machine, one status line per part (why, when not ok), the figures table."""
    out = ["# GPU check (`make gpu-check`)", "", f"{rec['machine']}", "",
           f"Mode: {rec['mode']} sizes; {rec['date']}; {rec['wall_s']:.1f} s of a {rec['budget_s']:.0f} s budget.",
           f"Fused selective scan: {rec.get('fused_scan', '?')}.",
           "", "| part | status | cap | wall | why |", "|:--|:--|--:|--:|:--|"]
    for p in rec["parts"]:
        out.append(f"| {p['name']}: {p['title']} | {p['status']} | {p['cap_s']:.0f} s | "
                   f"{_fmt(p.get('wall_s'), ' s')} | {p['reason'] or ''} |")
    out += ["", "| part | figure | value | reference / ratio |", "|:--|:--|--:|:--|"]
    out += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in figure_rows(rec)]
    out.append("")
    out += [f"- **{p['name']} {p['status']}**: {p['reason']}" for p in rec["parts"] if p["status"] != "ok"]
    if rec["device"]["type"] != "cuda":
        out.append("- peak memory is CUDA's max_memory_allocated: not measured on the CPU (–)")
    return "\n".join(out) + "\n"


def write_report(rec: dict, out_dir: Path) -> tuple[Path, Path]:
    """gpu-check.json and gpu-check.md under ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    js, md = out_dir / "gpu-check.json", out_dir / "gpu-check.md"
    js.write_text(json.dumps(rec, indent=2, default=float) + "\n", encoding="utf-8")
    md.write_text(format_markdown(rec), encoding="utf-8")
    return js, md


# ------------------------------------------------------------------------------------------ CLI
def main(argv: Sequence[str] | None = None) -> int:
    import torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", choices=("auto", "cuda", "cpu"), default="auto",
                    help="auto (default): cuda when available, else cpu; cpu runs the tiny sizes")
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "gpu-check", help="output folder")
    ap.add_argument("--budget", type=float, default=None, help="seconds for everything (default 480; tiny 240)")
    ap.add_argument("--tiny", action="store_true", help="the tiny sizes even on CUDA (a quick smoke run)")
    ap.add_argument("--only", default=",".join(PARTS), help=f"comma-separated parts (default all: {','.join(PARTS)})")
    ap.add_argument("--cuda-tests", nargs="*", default=[],
                    help=f"test paths for part 1 (default: {' '.join(CUDA_TEST_FILES)})")
    ap.add_argument("--require-cuda", action="store_true",
                    help="refuse to run (exit 2, one line) without a CUDA device: the device script's mode")
    args = ap.parse_args(argv)
    if args.require_cuda and not torch.cuda.is_available():
        print(f"gpu check: no CUDA device visible to torch {torch.__version__} (cuda {torch.version.cuda}); "
              f"run it on a machine with an NVIDIA GPU and a CUDA build of torch", file=sys.stderr)
        return 2
    only = [s for s in args.only.split(",") if s]
    unknown = sorted(set(only) - set(PARTS))
    if unknown:
        ap.error(f"--only: unknown part(s) {', '.join(unknown)}; choose from {', '.join(PARTS)}")
    name = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    from bench._machine import resolve

    device = resolve(name)
    tiny = args.tiny or device.type != "cuda"
    sizes = tiny_sizes() if tiny else full_sizes()
    budget = args.budget if args.budget is not None else (240.0 if tiny else 480.0)
    if device.type == "cpu":
        # One torch thread unless told otherwise: on the shared 2-core machine two threads oversubscribe.
        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1") or 1))
    rec = run_check(device, sizes, budget_s=budget, caps=TINY_CAPS if tiny else FULL_CAPS,
                    cuda_tests=args.cuda_tests, only=only, work=args.out / "pipeline")
    js, md = write_report(rec, args.out)
    print(md.read_text(encoding="utf-8"), end="")
    print(f"wrote {js} and {md}")
    return 1 if any(p["status"] == "failed" for p in rec["parts"]) else 0


if __name__ == "__main__":
    sys.exit(main())
