"""Seeds derived from tuples, so that randomness is a pure function of *what* is drawn (an object, a training
sample at a step) and not of the order or batch it is drawn in."""

from __future__ import annotations

import hashlib

import torch


def derive_seed(*parts: int | str) -> int:
    """A 63-bit seed from ``parts`` (ints and strings), stable across processes, platforms and versions
    (BLAKE2b of their text, unlike Python's salted ``hash``)."""
    text = "\x1f".join(f"{type(p).__name__}:{p}" for p in parts)
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little") >> 1


def generator_for(*parts: int | str, device: str | torch.device = "cpu") -> torch.Generator:
    """A fresh ``torch.Generator`` seeded with :func:`derive_seed` of ``parts``."""
    g = torch.Generator(device=device)
    g.manual_seed(derive_seed(*parts))
    return g
