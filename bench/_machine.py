"""Machine description printed by the bench scripts."""

from __future__ import annotations

import os
import platform


def describe() -> str:
    import torch

    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    dev = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    return (f"cpu: {cpu} ({os.cpu_count()} cores, torch threads {torch.get_num_threads()}), torch "
            f"{torch.__version__}, device: {dev}")
