"""The torch device of the ``device:`` config key: one resolver for the stages (through the runner's context) and
the library (``pdm reconstruct``'s models), so both refuse the same mistake with the same words."""

from __future__ import annotations

from typing import Any

from .errors import ConfigError, option


def resolve_device(name: str) -> Any:
    """``auto`` -> cuda when available, else cpu. Returns a torch.device; ConfigError (one line) for a CUDA device
    on a machine without CUDA."""
    import torch   # the runner imports this module; torch only when a device is needed

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} requested but CUDA is not available; use {option('set')} device=cpu")
    return dev
