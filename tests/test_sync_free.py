"""No host-device syncs in the hot paths on CUDA, checked on the CPU.

:func:`pdmcli.ops.sync.forced` makes the CPU take the CUDA code paths; a stub then counts every Python-level
read-back a CUDA tensor would pay a sync for (``item``, ``tolist``, ``bool``/``float``/``int``/``index``,
``cpu``, ``numpy``, ``nonzero``, ``masked_select``, boolean-mask indexing) during one training step's forward
and backward and during each op. The same code on CPU paths (not forced) does sync, which shows the stub sees
them. With CUDA, ``torch.cuda.set_sync_debug_mode("error")`` checks the real thing.
"""

from __future__ import annotations

import contextlib
from collections import Counter

import pytest
import torch

from pdmcli.diffusion.schedulers import DDPMScheduler
from pdmcli.geometry.cameras import Camera, camera_from_r2n2
from pdmcli.models.config import ModelConfig
from pdmcli.models.pdm import build_model
from pdmcli.models.selective_scan import selective_scan_parallel
from pdmcli.ops import farthest_point_sample, knn, three_nn_interpolate
from pdmcli.ops.sync import avoid_syncs, forced
from pdmcli.train.trainer import DenoisingObjective

_READBACKS = ("item", "tolist", "__bool__", "__float__", "__int__", "__index__", "cpu", "numpy", "nonzero",
              "masked_select")


@contextlib.contextmanager
def count_syncs():
    """Counter of the read-backs made inside the block, by name."""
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
    try:
        yield seen
    finally:
        patched.undo()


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
    calls = {
        "scan": lambda: _scan(_scan_inputs()),
        "knn_exact": lambda: knn(pts[:, :40], pts, 8),
        "knn_expanded": lambda: knn(feats, feats, 5),
        "fps": lambda: farthest_point_sample(pts, 32),
        "interpolate": lambda: three_nn_interpolate(pts, pts[:, :20], torch.randn(2, 20, 4, generator=g)),
        "scheduler": lambda: (sched.add_noise(pts, pts, torch.tensor([3, 900])),
                              sched.training_target(pts, pts, torch.tensor([3, 900]))),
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
