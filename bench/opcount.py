"""Ops per network call: every PyTorch op the dispatcher sees in one denoiser call at batch 1, counted on the CPU.

    python -m bench.opcount [--quick] [--baseline REV] [--repeats N]

On a GPU a PDM-B call at batch 1 is bound by the host issuing its kernels, so the number of ops per call (each
a dispatch, most a kernel launch) is what sampling time follows there. :class:`OpCounter` (a
``TorchDispatchMode``) counts them by name, views included, on any machine. Each model is counted as the
sampler calls it (eval mode, no_grad, weights frozen: :func:`pdmcli.models.frozen.frozen_weights`, after one
warm-up call) on two paths: the accelerator path (:func:`pdmcli.ops.sync.forced`: exactly the ops a CUDA run
issues, without mamba_ssm) and the CPU path.

``--baseline REV`` also counts and times the code of another commit in the same process: ``git archive REV
pdmcli`` is unpacked into a temporary folder as a package of another name, the same weights are loaded into
its model, and the CPU time per call of both is measured alternately (median of ``--repeats`` calls each;
only the ratio is meaningful on a shared machine). ``--quick`` (``make bench``) counts PDM-B and the demo
preset and times the demo preset only.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode


REPO = Path(__file__).resolve().parent.parent

#: The presets counted: the default (the reference recipe's PDM-B, ViT-S/16 with untrained weights: counts
#: and times do not depend on them) and the demo preset.
PRESETS = {"PDM-B (default)": {"encoder_weights": "random"}, "demo preset": "demo"}


class OpCounter(TorchDispatchMode):
    """Inside ``with OpCounter() as c:``, ``c.ops`` counts every op the dispatcher runs, by name (``add``,
    ``view``, ...); ``c.total`` is their sum."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: Counter = Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.ops[func.overloadpacket.__name__] += 1
        return func(*args, **(kwargs or {}))

    @property
    def total(self) -> int:
        return sum(self.ops.values())


# ------------------------------------------------------------------------------------------ the models
def model_config(pkg: str, preset: Any):
    """The ModelConfig of ``preset`` (overrides, or a preset file read by this tree) in package ``pkg``
    (``pdmcli`` or a baseline copy, which has no configs/ folder of its own)."""
    import dataclasses

    if not isinstance(preset, dict):
        from pdmcli.config import resolve_config

        preset = dataclasses.asdict(resolve_config([preset]).model)
    return importlib.import_module(f"{pkg}.models.config").ModelConfig(**preset)


def build_call(pkg: str, preset: Any, state: dict | None = None):
    """(model, inputs) of one batch-1 network call: random weights (seed 0) or ``state``, a noisy cloud at
    t = 500, an R2N2 camera, a 224-pixel image and mask, the features encoded once (as the sampler does)."""
    cfg = model_config(pkg, preset)
    torch.manual_seed(0)
    model = importlib.import_module(f"{pkg}.models.pdm").build_model(cfg).eval()
    if state is not None:
        model.load_state_dict(state)
    cams = importlib.import_module(f"{pkg}.geometry.cameras")
    g = torch.Generator().manual_seed(0)
    camera = cams.Camera.stack([cams.camera_from_r2n2(30.0, 25.0, 0.8, image_size=224)])
    batch = {"image": torch.rand(1, 3, 224, 224, generator=g), "mask": torch.ones(1, 1, 224, 224),
             "camera": camera, "category": torch.zeros(1, dtype=torch.long)}
    # The Condition builder lives beside the Condition; a baseline tree older than that has it in train.batches.
    builder = getattr(importlib.import_module(f"{pkg}.models.conditioning"), "condition_from_batch", None) \
        or importlib.import_module(f"{pkg}.train.batches").condition_from_batch
    cond = builder(batch, conditioning=cfg.conditioning, use_category=cfg.num_categories > 0)
    with torch.no_grad():
        cond = importlib.import_module(f"{pkg}.diffusion.sampling").prepare_condition(model, cond)
    x = torch.randn(1, cfg.num_points, 3, generator=g)
    return model, (x, torch.tensor([500]), cond)


def _contexts(pkg: str, accelerator: bool, frozen: bool = True):
    """no_grad, the path (forced), and the frozen weights where the package has them (a baseline may not)."""
    stack = contextlib.ExitStack()
    stack.enter_context(torch.no_grad())
    stack.enter_context(importlib.import_module(f"{pkg}.ops.sync").forced(accelerator))
    if frozen:
        try:
            stack.enter_context(importlib.import_module(f"{pkg}.models.frozen").frozen_weights())
        except ModuleNotFoundError:
            pass
    return stack


def count_call(pkg: str, model, inputs, *, accelerator: bool, frozen: bool = True) -> OpCounter:
    """The ops of one call after a warm-up call, on the accelerator or the CPU path; ``frozen=False``: a call
    outside a sampler's loop (every weight-derived tensor derived again)."""
    with _contexts(pkg, accelerator, frozen):
        model(*inputs)
        counter = OpCounter()
        with counter:
            model(*inputs)
    return counter


def time_calls(calls: dict[str, tuple], repeats: int) -> dict[str, float]:
    """Median seconds per call of each (pkg, model, inputs), CPU path, the calls of all interleaved."""
    times: dict[str, list[float]] = {name: [] for name in calls}
    contexts = {name: _contexts(pkg, False) for name, (pkg, _, _) in calls.items()}
    try:
        for ctx in contexts.values():
            ctx.__enter__()
        for name, (_, model, inputs) in calls.items():
            model(*inputs)                                                     # warm-up
        for _ in range(repeats):
            for name, (_, model, inputs) in calls.items():
                t0 = time.perf_counter()
                model(*inputs)
                times[name].append(time.perf_counter() - t0)
    finally:
        for ctx in contexts.values():
            ctx.__exit__(None, None, None)
    return {name: statistics.median(v) for name, v in times.items()}


# ------------------------------------------------------------------------------------------ a baseline
def import_baseline(rev: str, into: Path) -> str:
    """Unpack ``pdmcli/`` of git revision ``rev`` as package ``pdmcli_<rev>`` under ``into`` (every absolute
    ``pdmcli`` import renamed) and return its name."""
    name = "pdmcli_" + re.sub(r"\W", "_", rev)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "pdmcli"], check=True, capture_output=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    shutil.move(str(into / "pdmcli"), str(into / name))
    pattern = re.compile(r"\bpdmcli(?=[.\s])")
    for path in (into / name).rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        path.write_text(pattern.sub(name, text), encoding="utf-8")
    sys.path.insert(0, str(into))
    importlib.invalidate_caches()
    return name


def main(argv: list[str] | None = None) -> int:
    from bench._machine import describe

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="time the demo preset only (what `make bench` runs)")
    ap.add_argument("--baseline", default=None, help="a git revision to count and time against (e.g. d50438d)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per model (default 20, PDM-B 5)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(describe("cpu"))
    with tempfile.TemporaryDirectory(prefix="pdm-opcount-") as tmp:
        packages = ["pdmcli"] + ([import_baseline(args.baseline, Path(tmp))] if args.baseline else [])
        print("| model | code | accelerator path: ops / call | (outside a sampling loop) | CPU path: ops / call | "
              "largest op counts (accelerator path) |")
        print("|:--|:--|--:|--:|--:|:--|")
        for label, preset in PRESETS.items():
            model, inputs = build_call("pdmcli", preset)
            built = {"pdmcli": (model, inputs)}
            for pkg in packages[1:]:
                built[pkg] = build_call(pkg, preset, state=model.state_dict())
            for pkg, (m, x) in built.items():
                fast = count_call(pkg, m, x, accelerator=True)
                plain = count_call(pkg, m, x, accelerator=True, frozen=False)
                cpu = count_call(pkg, m, x, accelerator=False)
                top = ", ".join(f"{k} {v}" for k, v in fast.ops.most_common(5))
                code = "this tree" if pkg == "pdmcli" else args.baseline
                print(f"| {label} | {code} | {fast.total} | {plain.total} | {cpu.total} | {top} |")
            if args.baseline and (not args.quick or preset == "demo"):
                repeats = args.repeats or (5 if isinstance(preset, dict) else 20)
                t = time_calls({pkg: (pkg, m, x) for pkg, (m, x) in built.items()}, repeats)
                base, now = t[packages[1]], t["pdmcli"]
                print(f"|   CPU time per call ({label}, {repeats} calls each, interleaved) | | | | | "
                      f"{args.baseline} / this tree = {base / now:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
