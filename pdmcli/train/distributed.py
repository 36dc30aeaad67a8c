"""Data-parallel training under ``torchrun`` (DDP: nccl on CUDA, gloo on CPU).

``torchrun --nproc_per_node=K -m pdmcli train ...`` sets RANK / WORLD_SIZE / LOCAL_RANK; :func:`init` joins
the process group and picks this rank's device. The global batch stays ``train.batch_size`` (each rank takes
``batch_size / K``, see :mod:`pdmcli.train.batch_order`), and only rank 0 writes (checkpoints, metrics, the
manifest). Without those variables everything here is a no-op and the world has size 1.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class DistInfo:
    """rank / world_size of this process and the device it trains on."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def env_world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def init(device: torch.device) -> DistInfo:
    """Join the torchrun process group when WORLD_SIZE > 1 (idempotent); return this rank's DistInfo.

    ``device`` is the configured device; on CUDA each rank uses ``cuda:LOCAL_RANK``.
    """
    world = env_world_size()
    if world <= 1:
        return DistInfo(device=device)
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistInfo(rank, world, local, device)


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def wrap(module: torch.nn.Module, info: DistInfo) -> torch.nn.Module:
    """DDP-wrap ``module`` when distributed (identity otherwise). A model with ``lga_placement: first-call``
    leaves its LGA parameters unused after the first step, which DDP must be told (``find_unused_parameters``)."""
    if not info.enabled:
        return module
    from torch.nn.parallel import DistributedDataParallel

    ids = [info.device.index] if info.device.type == "cuda" else None
    unused = any(getattr(getattr(m, "cfg", None), "lga_placement", "every") == "first-call" for m in module.modules())
    return DistributedDataParallel(module, device_ids=ids, find_unused_parameters=unused)


def all_reduce_sum(values: torch.Tensor, info: DistInfo) -> torch.Tensor:
    """Sum a small tensor over ranks (in place; returns it)."""
    if info.enabled:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()
