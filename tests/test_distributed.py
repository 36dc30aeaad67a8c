"""Data-parallel training: 2 gloo processes on CPU follow the loss curve of 1 process at the same global batch.

Why they can agree closely: batch k, its split over ranks, and every sample's (t, ε) are pure functions of
(seed, k, position in the global batch), and DDP averages the equal-sized per-rank gradients, which is the
gradient of the global mean. What remains is float summation order (gradients all-reduced in buckets), so the
curves agree to ~1e-6; the test allows 1e-4 (absolute, on losses of order 0.1-1) over 8 steps.
"""

from __future__ import annotations

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from pdmcli.atomic import read_jsonl
from pdmcli.train import distributed
from pdmcli.train.config import TrainConfig
from pdmcli.diffusion.schedulers import DDPMScheduler
from pdmcli.train.trainer import Trainer

from builders.stub_trainer import CloudSet, StubDenoiser, collate

STEPS = 8


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train(out: str, info: distributed.DistInfo) -> Trainer:
    torch.manual_seed(0)
    cfg = TrainConfig(lr=1e-2, warmup_steps=2, batch_size=4, val_fraction=0.0, log_every=1, checkpoint_every=4)
    tr = Trainer(StubDenoiser(), CloudSet(), collate, cfg=cfg, scheduler=DDPMScheduler(), total_steps=STEPS,
                 seed=3, out_dir=out, conditioning="none", use_category=False, num_points=48, dist=info)
    tr.fit()
    return tr


def _worker(rank: int, world: int, port: int, out: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    info = distributed.init(torch.device("cpu"))
    try:
        tr = _train(out, info)
        if rank == 0:
            torch.save({k: v.clone() for k, v in tr.model.state_dict().items()}, os.path.join(out, "final.pt"))
    finally:
        distributed.shutdown()


@pytest.mark.slow  # spawns two processes (quick lane: pytest -m "not slow")
def test_two_gloo_processes_match_one(tmp_path):
    single = _train(str(tmp_path / "one"), distributed.DistInfo())
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path / "two")), nprocs=2, join=True)
    one = read_jsonl(tmp_path / "one" / "metrics.jsonl")
    two = read_jsonl(tmp_path / "two" / "metrics.jsonl")
    assert [r["step"] for r in two] == list(range(1, STEPS + 1))
    for a, b in zip(one, two):
        assert abs(a["loss"] - b["loss"]) < 1e-4, (a["step"], a["loss"], b["loss"])
    # Only rank 0 wrote: one metrics line per step, checkpoints at 4 and 8.
    assert sorted(p.name for p in (tmp_path / "two" / "checkpoints").iterdir()) == ["step-00000004.pt",
                                                                                    "step-00000008.pt"]
    final = torch.load(tmp_path / "two" / "final.pt", weights_only=True)
    for k, v in single.model.state_dict().items():
        torch.testing.assert_close(final[k], v, rtol=1e-4, atol=1e-5)
