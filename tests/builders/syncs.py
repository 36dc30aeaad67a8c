"""A counter of what would make a CUDA step wait for the host or the host for the GPU, usable on a CPU.

``count_syncs()`` counts, by name, inside its block:

* the read-backs a device tensor pays a sync for: ``item``, ``tolist``, ``bool``/``float``/``int``/``index``,
  ``cpu``, ``numpy``, ``nonzero``, ``masked_select``, boolean-mask indexing (patched ``torch.Tensor`` methods);
* host-to-device copies, seen at the dispatcher (a ``TorchDispatchMode``): ``"blocking h2d copy"`` for a
  ``_to_copy`` / ``copy_`` from a CPU tensor to another device without ``non_blocking=True`` (with it, and the
  source pinned as the trainer pins it, CUDA queues the copy), and ``"host data"`` for a tensor made from
  Python numbers (``torch.tensor``, ``new_tensor``, ``as_tensor`` of a list: ``lift_fresh``), which is an
  upload whenever it ends up on a device. On a CPU-only machine the ``meta`` device stands in for the GPU
  (``batch_to(batch, torch.device("meta"))``): its copies are seen as device copies.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from typing import Iterator

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

_READBACKS = ("item", "tolist", "__bool__", "__float__", "__int__", "__index__", "cpu", "numpy", "nonzero",
              "masked_select")


class _HostCopies(TorchDispatchMode):
    """Counts host-to-device copies and tensors made from host data into ``seen``."""

    def __init__(self, seen: Counter) -> None:
        super().__init__()
        self.seen = seen

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        if name in ("lift_fresh", "lift_fresh_copy"):
            self.seen["host data"] += 1
        elif name == "_to_copy" and args and isinstance(args[0], torch.Tensor):
            dst = kwargs.get("device")
            if args[0].device.type == "cpu" and dst is not None and torch.device(dst).type != "cpu" \
                    and not kwargs.get("non_blocking", False):
                self.seen["blocking h2d copy"] += 1
        elif name == "copy_" and len(args) >= 2 and isinstance(args[1], torch.Tensor):
            non_blocking = args[2] if len(args) > 2 else kwargs.get("non_blocking", False)
            if args[1].device.type == "cpu" and args[0].device.type != "cpu" and not non_blocking:
                self.seen["blocking h2d copy"] += 1
        return func(*args, **kwargs)


@contextlib.contextmanager
def count_syncs(host_copies: bool = True) -> Iterator[Counter]:
    """Counter of the read-backs (and, with ``host_copies``, host-to-device copies) made inside the block."""
    seen: Counter = Counter()
    patched = pytest.MonkeyPatch()

    def wrap(name, original):
        def stub(self, *args, **kwargs):
            seen[name] += 1
            return original(self, *args, **kwargs)
        return stub

    def mask_index(original, name):
        def stub(self, index, *args):
            parts = index if isinstance(index, tuple) else (index,)
            if any(isinstance(p, torch.Tensor) and p.dtype == torch.bool for p in parts):
                seen[name] += 1
            return original(self, index, *args)
        return stub

    for name in _READBACKS:
        patched.setattr(torch.Tensor, name, wrap(name, getattr(torch.Tensor, name)))
    patched.setattr(torch, "nonzero", wrap("torch.nonzero", torch.nonzero))
    patched.setattr(torch.Tensor, "__getitem__", mask_index(torch.Tensor.__getitem__, "bool-mask getitem"))
    patched.setattr(torch.Tensor, "__setitem__", mask_index(torch.Tensor.__setitem__, "bool-mask setitem"))
    mode = _HostCopies(seen) if host_copies else contextlib.nullcontext()
    try:
        with mode:
            yield seen
    finally:
        patched.undo()
