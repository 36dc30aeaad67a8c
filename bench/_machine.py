"""The machine description every bench script prints first (and the common ``--device`` / ``--quick`` flags).

One line: CPU model, core count, torch version and threads, the device the figures were taken on (GPU name
on CUDA) and the load average (the build machine is shared: a load above the core count means the figures
are slower than on an idle machine).
"""

from __future__ import annotations

import argparse
import os
import platform


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (``platform.processor()`` elsewhere)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def describe(device: str = "cpu") -> str:
    """``machine: <cpu> (<n> cores), torch <v> (<t> threads), device <d>, python <v>, load <1/5/15 min>``."""
    import torch

    dev = str(device)
    if dev.startswith("cuda") and torch.cuda.is_available():
        dev = f"cuda ({torch.cuda.get_device_name(0)})"
    try:
        load = "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        load = "load average unknown"
    return (f"machine: {cpu_model()} ({os.cpu_count()} cores), torch {torch.__version__} "
            f"({torch.get_num_threads()} threads), device {dev}, python {platform.python_version()}, {load}")


def add_common_args(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The flags every bench script takes: ``--device cpu|cuda`` and ``--quick``."""
    ap.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="where to run (default cpu)")
    ap.add_argument("--quick", action="store_true", help="smaller sizes / fewer repeats (what `make bench` runs)")
    return ap


def resolve(device: str):
    """``torch.device`` for ``--device``; a clear error when CUDA was asked for and is missing."""
    import torch

    if device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device visible to torch; use --device cpu")
    return torch.device(device)


def sync(device) -> None:
    """Wait for queued GPU work (timings on CUDA must include it); no-op on the CPU."""
    import torch

    if getattr(device, "type", str(device)) == "cuda":
        torch.cuda.synchronize()
