"""A resumable, distributable order of training batches.

The training stream is the concatenation of per-epoch permutations of the training items, ``perm_e =
randperm(n)`` seeded with ``(seed, e)``; global batch ``k`` is items ``[k·G, (k+1)·G)`` of that stream (an epoch
boundary may fall inside a batch; tiny sets smaller than a batch simply wrap). The order is therefore a pure
function of ``(seed, k)``: resuming at optimiser step ``k`` needs nothing but ``k`` (the epoch and the position
inside it are derived, and saved in checkpoints for information only).

Under data parallelism the global batch is split the same way whatever the world size: rank ``r`` takes the
contiguous slice ``[r·G/W, (r+1)·G/W)``, cut further into ``grad_accum`` micro-batches, so one process and W
processes see the same global batches (the DistributedSampler equivalent, without its epoch padding).
"""

from __future__ import annotations

from typing import Iterator, NamedTuple, Sequence

import torch

from ..diffusion.seeding import derive_seed


class MicroBatch(NamedTuple):
    """One rank's micro-batch: ``step`` (global optimiser step), ``accum`` (index within the step), ``items``
    (dataset indices) and ``positions`` (their positions 0..G-1 in the global batch, which key their noise)."""

    step: int
    accum: int
    items: list[int]
    positions: list[int]


class ResumableBatchSampler:
    """Infinite iterator of this rank's micro-batches from optimiser step ``start_step`` on.

    indices: the dataset indices to train on (e.g. without the validation hold-out). batch_size: the global
    batch G, divisible by ``world_size · grad_accum``.
    """

    def __init__(self, indices: Sequence[int], batch_size: int, seed: int, *, start_step: int = 0,
                 rank: int = 0, world_size: int = 1, grad_accum: int = 1):
        if len(indices) == 0:
            raise ValueError("ResumableBatchSampler needs at least one index")
        if batch_size % (world_size * grad_accum):
            raise ValueError(f"global batch {batch_size} is not divisible by world_size x grad_accum = "
                             f"{world_size} x {grad_accum}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside world of {world_size}")
        self.indices = [int(i) for i in indices]
        self.batch_size, self.seed = int(batch_size), int(seed)
        self.start_step, self.rank, self.world_size, self.grad_accum = int(start_step), rank, world_size, grad_accum
        self.per_rank = self.batch_size // world_size
        self.micro = self.per_rank // grad_accum
        self._perm_cache: dict[int, list[int]] = {}

    def permutation(self, epoch: int) -> list[int]:
        """The order of ``indices`` in ``epoch`` (pure function of (seed, epoch))."""
        if epoch not in self._perm_cache:
            g = torch.Generator().manual_seed(derive_seed("epoch-order", self.seed, epoch))
            perm = torch.randperm(len(self.indices), generator=g).tolist()
            self._perm_cache = {epoch: [self.indices[i] for i in perm]}      # keep one epoch in memory
        return self._perm_cache[epoch]

    def position(self, step: int) -> tuple[int, int]:
        """(epoch, offset within the epoch) where global batch ``step`` begins."""
        start = step * self.batch_size
        return divmod(start, len(self.indices))

    def global_batch(self, step: int) -> list[int]:
        """All G dataset indices of global batch ``step``."""
        n = len(self.indices)
        out: list[int] = []
        pos = step * self.batch_size
        while len(out) < self.batch_size:
            epoch, off = divmod(pos, n)
            take = min(self.batch_size - len(out), n - off)
            out += self.permutation(epoch)[off:off + take]
            pos += take
        return out

    def micro_batch(self, step: int, accum: int) -> MicroBatch:
        lo = self.rank * self.per_rank + accum * self.micro
        batch = self.global_batch(step)[lo:lo + self.micro]
        return MicroBatch(step, accum, batch, list(range(lo, lo + self.micro)))

    def __iter__(self) -> Iterator[MicroBatch]:
        step = self.start_step
        while True:
            for a in range(self.grad_accum):
                yield self.micro_batch(step, a)
            step += 1
