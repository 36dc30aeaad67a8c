"""No host-device syncs in the hot paths on CUDA, checked on the CPU.

:func:`pdmcli.ops.sync.forced` makes the CPU take the CUDA code paths; ``builders.syncs.count_syncs`` then
counts every Python-level read-back a CUDA tensor would pay a sync for (``item``, ``tolist``,
``bool``/``float``/``int``/``index``, ``cpu``, ``numpy``, ``nonzero``, ``masked_select``, boolean-mask indexing)
and every host-to-device copy (a tensor made from Python numbers, a blocking copy to another device: the
``meta`` device stands in for the GPU) during one training step's forward and backward, each op, and the
trainer's per-step copies. The same code on CPU paths (not forced) does sync, and planted copies are caught,
which shows the counter sees them. With CUDA, ``torch.cuda.set_sync_debug_mode("error")`` checks the real thing.
"""

from __future__ import annotations

import pytest
import torch
from builders.syncs import count_syncs

from pdmcli.diffusion.schedulers import DDPMScheduler
from pdmcli.geometry.cameras import Camera, camera_from_r2n2
from pdmcli.models.config import ModelConfig
from pdmcli.models.pdm import build_model
from pdmcli.models.selective_scan import selective_scan_parallel
from pdmcli.ops import farthest_point_sample, knn, three_nn_interpolate
from pdmcli.ops.sync import avoid_syncs, forced
from pdmcli.train.trainer import DenoisingObjective

def _tiny_step_inputs(B=2, n=256, img=32):
    cfg = ModelConfig(preset="custom", dim=32, depth=3, num_groups=16, group_size=8, num_points=n, lga_k=4,
                      d_state=4, encoder="cnn", encoder_channels=8, use_mask=True, use_distance_transform=True)
    torch.manual_seed(0)
    model = build_model(cfg).train()
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(B, n, 3, generator=g) * 0.3
    batch = {"image": torch.rand(B, 3, img, img, generator=g),
             "mask": (torch.rand(B, 1, img, img, generator=g) > 0.5).float(),
             "camera": Camera.stack([camera_from_r2n2(30.0 + 90 * i, 20.0, 1.0, image_size=img) for i in range(B)])}
    t = torch.tensor([10, 700][:B])
    noise = torch.randn(B, n, 3, generator=g)
    objective = DenoisingObjective(model, DDPMScheduler(), "image", use_category=False)
    return objective, (x0, t, noise, batch)


def _step(objective, inputs):
    loss = objective(*inputs)
    loss.backward()
    return loss


def test_training_step_forward_backward_is_sync_free():
    objective, inputs = _tiny_step_inputs()
    with forced(), count_syncs() as seen:
        _step(objective, inputs)
    assert dict(seen) == {}


def test_the_stub_sees_the_cpu_paths_syncs():
    """The CPU paths size their work from the data (scan chunk length, KNN tie repair): the stub counts those
    read-backs, so the zero above is not a blind stub."""
    objective, inputs = _tiny_step_inputs()
    with forced(False), count_syncs() as seen:
        _step(objective, inputs)
    assert sum(seen.values()) > 0


def _scan_inputs(L=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    B, D, N = 2, 6, 4
    t = dict(u=torch.randn(B, D, L, generator=g), delta=torch.randn(B, D, L, generator=g) * 3,
             A=-torch.rand(D, N, generator=g) * 8, B=torch.randn(B, N, L, generator=g),
             C=torch.randn(B, N, L, generator=g), D=torch.randn(D, generator=g), z=torch.randn(B, D, L, generator=g),
             delta_bias=torch.randn(D, generator=g))
    return {k: v.requires_grad_() for k, v in t.items()}


def _scan(a):
    y = selective_scan_parallel(a["u"], a["delta"], a["A"], a["B"], a["C"], a["D"], a["z"], a["delta_bias"], True)
    y.square().sum().backward()
    return y


@pytest.mark.parametrize("op", ["scan", "knn_exact", "knn_expanded", "fps", "interpolate", "scheduler"])
def test_ops_are_sync_free_on_the_device_path(op):
    g = torch.Generator().manual_seed(1)
    pts = torch.randint(0, 5, (2, 300, 3), generator=g).float()      # many exact ties
    feats = torch.randn(2, 50, 16, generator=g)
    sched = DDPMScheduler()
    steps = torch.tensor([3, 900])                    # made outside the counted block
    calls = {
        "scan": lambda: _scan(_scan_inputs()),
        "knn_exact": lambda: knn(pts[:, :40], pts, 8),
        "knn_expanded": lambda: knn(feats, feats, 5),
        "fps": lambda: farthest_point_sample(pts, 32),
        "interpolate": lambda: three_nn_interpolate(pts, pts[:, :20], torch.randn(2, 20, 4, generator=g)),
        "scheduler": lambda: (sched.add_noise(pts, pts, steps), sched.training_target(pts, pts, steps)),
    }
    with forced():
        calls[op]()                                  # warm-up (lazy imports, caches)
        with count_syncs() as seen:
            calls[op]()
    assert dict(seen) == {}


def test_cpu_paths_of_scan_and_knn_do_read_back():
    g = torch.Generator().manual_seed(2)
    pts = torch.randint(0, 5, (2, 300, 3), generator=g).float()
    for call in (lambda: _scan(_scan_inputs()), lambda: knn(pts[:, :40], pts, 8)):
        with forced(False), count_syncs() as seen:
            call()
        assert sum(seen.values()) > 0


def test_device_paths_give_the_cpu_results():
    """Same numbers from both paths: the training step's loss and gradients, KNN with ties."""
    results = []
    for sync_free in (False, True):
        objective, inputs = _tiny_step_inputs()
        with forced(sync_free):
            loss = _step(objective, inputs)
        grads = [p.grad.clone() for p in objective.model.parameters() if p.grad is not None]
        results.append((loss.detach(), grads))
    torch.testing.assert_close(results[0][0], results[1][0], rtol=1e-5, atol=1e-6)
    for a, b in zip(results[0][1], results[1][1]):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)
    g = torch.Generator().manual_seed(3)
    q, p = torch.randint(0, 4, (2, 60, 3), generator=g).float(), torch.randint(0, 4, (2, 90, 3), generator=g).float()
    a = knn(q, p, 11)
    with forced():
        b = knn(q, p, 11)
    assert torch.equal(a.idx, b.idx) and torch.equal(a.dists, b.dists)


def test_forced_is_scoped():
    assert avoid_syncs("cpu") is False
    with forced():
        assert avoid_syncs("cpu") is True
        with forced(False):
            assert avoid_syncs("cpu") is False
        assert avoid_syncs("cpu") is True
    assert avoid_syncs("cpu") is False


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_training_step_has_no_syncs():
    objective, (x0, t, noise, batch) = _tiny_step_inputs()
    dev = torch.device("cuda")
    objective = objective.to(dev)
    batch = {k: v.to(dev) for k, v in batch.items()}
    inputs = (x0.to(dev), t.to(dev), noise.to(dev), batch)
    _step(objective, inputs)                         # warm-up: lazy init, cuDNN autotuning
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss = objective(*inputs)
        loss.backward()
    finally:
        torch.cuda.set_sync_debug_mode("default")


@pytest.mark.parametrize("log_every", [1, 100])
def test_training_loop_reads_the_loss_back_only_when_it_logs(tmp_path, log_every):
    """The loop keeps loss and gradient norm on the device between log steps: with one log at the end the
    whole run reads back a constant handful of numbers; logging every step reads them every step."""
    from builders.stub_trainer import CloudSet, make_trainer

    trainer = make_trainer(tmp_path, CloudSet(), total=8, log_every=log_every, val_fraction=0.0,
                           checkpoint_every=100)
    with count_syncs() as seen:
        trainer.fit()
    # (``item`` is left out: AdamW reads its step counters with it, and those live on the host even on CUDA.)
    reads = seen["__float__"] + seen["__bool__"]
    if log_every == 1:
        assert reads >= 2 * 8
    else:
        assert reads <= 3


def test_the_counter_catches_planted_host_to_device_copies():
    """A tensor from Python numbers inside a step (the old ``imagenet_normalize``), a blocking copy to a device
    (``meta`` standing in), a blocking ``copy_`` into one: each counted; the queued (non_blocking) copy not."""
    x = torch.rand(2, 3, 4, 4)
    on_device = torch.zeros(3, device="meta")
    planted = {
        "new_tensor": (lambda: x - x.new_tensor([0.485, 0.456, 0.406])[:, None, None], "host data"),
        "to": (lambda: torch.ones(3).to("meta"), "blocking h2d copy"),
        "copy_": (lambda: on_device.copy_(torch.ones(3)), "blocking h2d copy"),
    }
    for name, (fn, kind) in planted.items():
        with count_syncs() as seen:
            fn()
        assert dict(seen) == {kind: 1}, name
    with count_syncs() as seen:
        torch.ones(3).to("meta", non_blocking=True)
        on_device.copy_(torch.ones(3), non_blocking=True)
    assert dict(seen) == {}


def test_the_trainers_per_step_copies_are_queued():
    """``batch_to`` (tensors and the camera) and the training noise reach the device (``meta`` here) with
    queued copies only; the camera copied the old way (blocking) is caught."""
    from pdmcli.data.dataset import batch_to
    from pdmcli.train.batches import draw_training_noise

    _, (_, _, _, batch) = _tiny_step_inputs()
    batch = {**batch, "points": torch.randn(2, 300, 3), "category": torch.tensor([0, 1])}
    meta = torch.device("meta")
    with count_syncs() as seen:
        moved = batch_to(batch, meta)
        nb = draw_training_noise(moved["points"], [0, 1], 7, 0, 1000, 256)
    assert dict(seen) == {}
    assert moved["camera"].R.device == meta and nb.x0.device == nb.t.device == nb.noise.device == meta
    with count_syncs() as seen:
        batch["camera"].to(meta)
    assert seen["blocking h2d copy"] == 3                                        # R, T, K


def test_the_model_forward_makes_no_tensor_from_host_data():
    """The ImageNet constants are buffers: an encoder's and the conditioning's normalisation upload nothing."""
    objective, (x0, t, noise, batch) = _tiny_step_inputs()
    objective.eval()
    with torch.no_grad(), forced(), count_syncs() as seen:
        objective(x0, t, noise, batch)
    assert dict(seen) == {}
