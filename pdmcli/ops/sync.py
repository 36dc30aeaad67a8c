"""Which code path an op takes on an accelerator: the one without host-device synchronisation.

On CUDA every ``.item()``, ``float(t)``, ``bool(t)``, ``.tolist()``, ``.cpu()``, ``nonzero()`` or boolean-mask
index of a device tensor stops the host until the GPU has caught up, so the kernels of the next op are not
queued in time. Ops whose fastest CPU form sizes its work from the data (the selective scan's chunk length,
KNN's tie repair) therefore have a second, sync-free form with shapes fixed by the input shapes alone.
:func:`avoid_syncs` picks it: on any device but the CPU, where a "sync" costs nothing and the data-sized form
is faster. The same switch picks the forms with few kernel launches, which a GPU needs and a CPU does not (the
all-pairs FPS, the doubling scan, DDSM's paired Mamba branches: host dispatch, not arithmetic, bounds a small
network call on a GPU). :func:`forced` makes the CPU take these accelerator paths too, so tests and benchmarks
can run and count them without a GPU (``bench/opcount.py``, tests/test_cuda.py's CPU dry run).
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch

__all__ = ["avoid_syncs", "forced"]

_FORCED: bool | None = None


def avoid_syncs(device: torch.device | str) -> bool:
    """True when ops on ``device`` should take their sync-free path (any non-CPU device, or inside
    :func:`forced`)."""
    if _FORCED is not None:
        return _FORCED
    return torch.device(device).type != "cpu"


@contextlib.contextmanager
def forced(enabled: bool = True) -> Iterator[None]:
    """Within the block, every op takes its sync-free path (``enabled``) or its CPU path (not), whatever the
    device. Not thread-safe; for tests and benchmarks."""
    global _FORCED
    previous, _FORCED = _FORCED, bool(enabled)
    try:
        yield
    finally:
        _FORCED = previous
