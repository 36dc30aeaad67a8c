"""CUDA against the CPU (``pytest -m cuda``; part 1 of ``make gpu-check``): the pure scan against its
sequential reference, the fused kernel against the pure scan, FPS/KNN indices, the projection, one training
step's loss and gradients, and a short sampling trajectory.

Every test runs on each device of the ``device`` fixture: CUDA where there is one (marked ``cuda``), and always
the CPU taking the CUDA code paths (:func:`pdmcli.ops.sync.forced`: the sync-free scans, the all-pairs FPS,
the paired Mamba branches, ...), a dry run inside the normal suite so that these tests cannot rot while no GPU
is at hand. The references run on the CPU's own paths, in float64 where rounding matters; TF32 is switched off
inside the tests that compare matmul-heavy results (it is a 10-bit mantissa: a different computation, not a
rounding difference).
"""

from __future__ import annotations

import contextlib
import copy

import pytest
import torch

from pdmcli.ops.sync import forced


@pytest.fixture(params=[pytest.param("cpu", id="cpu-dry-run"),
                        pytest.param("cuda", id="cuda", marks=[
                            pytest.mark.cuda,
                            pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")])])
def device(request):
    """The device under test: ``cuda``, or the CPU with the CUDA code paths forced (for the whole test; the
    references switch back with ``forced(False)``)."""
    if request.param == "cuda":
        yield torch.device("cuda")
        return
    with forced():
        yield torch.device("cpu")


def reference():
    """The CPU's own code paths inside the block (the references of a dry run)."""
    return forced(False)


SCAN_NAMES = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")


@contextlib.contextmanager
def no_tf32():
    """Full fp32 matmuls and convolutions on CUDA inside the block (restored after)."""
    old = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


def _scan_inputs(batch=2, channels=16, length=128, states=16, dtype=torch.float32, seed=0):
    """Scan inputs with a wide spread of decays (|delta * A| up to ~40 per step, so the chunking splits)."""
    g = torch.Generator().manual_seed(seed)
    A = -torch.rand(channels, states, generator=g, dtype=dtype) * 8.0 - 0.1
    t = {"u": torch.randn(batch, channels, length, generator=g, dtype=dtype),
         "delta": torch.randn(batch, channels, length, generator=g, dtype=dtype), "A": A,
         "B": torch.randn(batch, states, length, generator=g, dtype=dtype),
         "C": torch.randn(batch, states, length, generator=g, dtype=dtype),
         "D": torch.randn(channels, generator=g, dtype=dtype),
         "z": torch.randn(batch, channels, length, generator=g, dtype=dtype),
         "delta_bias": torch.randn(channels, generator=g, dtype=dtype)}
    return t


def _scan_with_grads(fn, inputs, device, dtype):
    """y and all input gradients of ``fn`` on ``device`` in ``dtype`` (the upstream gradient seeded)."""
    leaves = {k: v.to(device=device, dtype=dtype).requires_grad_() for k, v in inputs.items()}
    y = fn(*(leaves[k] for k in SCAN_NAMES), delta_softplus=True)
    # Drawn in float64 and cast: randn's stream depends on the dtype, and both sides need the same numbers.
    gy = torch.randn(y.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(device, dtype)
    grads = torch.autograd.grad(y, [leaves[k] for k in SCAN_NAMES], gy)
    return y.detach().cpu().double(), [g.detach().cpu().double() for g in grads]


def _assert_rel_close(a, b, rel, what):
    scale = float(b.abs().max())
    err = float((a - b).abs().max())
    assert err <= rel * max(scale, 1e-12), f"{what}: max |diff| {err:.3e} > {rel} x max |ref| {scale:.3e}"


@pytest.mark.parametrize("form", ["doubling", "chunked"])    # the two sync-free forms (by tensor size)
def test_parallel_scan_on_cuda_matches_sequential_reference(device, form, monkeypatch):
    from pdmcli.models import selective_scan as ss
    from pdmcli.models.selective_scan import selective_scan_parallel, selective_scan_ref

    if form == "chunked":
        monkeypatch.setattr(ss, "_DOUBLING_ELEMENTS", 0)
    inputs = _scan_inputs()
    y_dev, g_dev = _scan_with_grads(selective_scan_parallel, inputs, device, torch.float32)
    with reference():
        y_ref, g_ref = _scan_with_grads(selective_scan_ref, inputs, torch.device("cpu"), torch.float64)
    _assert_rel_close(y_dev, y_ref, 1e-4, "y")
    for name, a, b in zip(SCAN_NAMES, g_dev, g_ref):
        _assert_rel_close(a, b, 1e-3, f"grad {name}")


def test_fused_scan_matches_parallel_scan_on_cuda(device):
    if device.type != "cuda":
        pytest.skip("the fused kernel runs on CUDA only")
    pytest.importorskip("mamba_ssm")
    from pdmcli.models.selective_scan import selective_scan_fused, selective_scan_parallel

    inputs = _scan_inputs(batch=2, channels=32, length=128, states=16)
    y_f, g_f = _scan_with_grads(selective_scan_fused, inputs, device, torch.float32)
    y_p, g_p = _scan_with_grads(selective_scan_parallel, inputs, device, torch.float32)
    _assert_rel_close(y_f, y_p, 1e-3, "y")
    for name, a, b in zip(SCAN_NAMES, g_f, g_p):
        _assert_rel_close(a, b, 1e-2, f"grad {name}")


def test_fps_and_knn_indices_on_cuda_equal_cpu(device):
    from pdmcli.ops import knn
    from pdmcli.ops.fps import farthest_point_sample

    pts = torch.randn(3, 4096, 3, generator=torch.Generator().manual_seed(0))
    with reference():
        idx_cpu = farthest_point_sample(pts, 128)
        centers = torch.gather(pts, 1, idx_cpu[..., None].expand(-1, -1, 3))
        a = knn(centers, pts, 32)
    for clouds in (pts[:1], pts):                      # the all-pairs form (one cloud) and the loop (three)
        idx_dev = farthest_point_sample(clouds.to(device), 128).cpu()
        assert torch.equal(idx_dev, idx_cpu[:clouds.shape[0]])
    b = knn(centers.to(device), pts.to(device), 32)
    assert torch.equal(b.idx.cpu(), a.idx)
    torch.testing.assert_close(b.dists.cpu(), a.dists, rtol=1e-5, atol=1e-6)


def test_projection_on_cuda_equals_cpu(device):
    from pdmcli.geometry.cameras import Camera, camera_from_r2n2
    from pdmcli.geometry.projection import project_features

    g = torch.Generator().manual_seed(0)
    cams = Camera.stack([camera_from_r2n2(50.0 * i, 25.0, 0.8) for i in range(2)])
    pts = 0.3 * torch.randn(2, 4096, 3, generator=g)
    feats = torch.rand(2, 8, 56, 56, generator=g)
    with reference():
        a = project_features(pts, cams, feats)
    b = project_features(pts.to(device), cams.to(device), feats.to(device))
    assert 0.05 < a.visible.float().mean() < 0.95            # a real mix of visible and hidden points
    assert torch.equal(b.visible.cpu(), a.visible)
    torch.testing.assert_close(b.uv.cpu(), a.uv, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(b.features.cpu(), a.features, rtol=1e-4, atol=1e-5)


def _tiny_model_and_batch(batch=2, num_points=256):
    from pdmcli.geometry.cameras import Camera, camera_from_r2n2
    from pdmcli.models.config import ModelConfig
    from pdmcli.models.pdm import build_model

    # The trainable CNN encoder (the default ViT needs a weights file), and no dropout or drop path: their masks
    # come from each device's own generator, so two devices (or two runs) could not agree on a loss.
    cfg = ModelConfig(preset="custom", dim=32, depth=2, num_points=num_points, num_groups=16, group_size=16,
                      encoder="cnn", encoder_channels=8, cnn_width=8, lga_k=4, hfinet_dropout=0.0, drop_path=0.0)
    torch.manual_seed(0)
    model = build_model(cfg)
    g = torch.Generator().manual_seed(1)
    cams = Camera.stack([camera_from_r2n2(30.0 + 60.0 * i, 25.0, 0.8, image_size=64) for i in range(batch)])
    b = {"image": torch.rand(batch, 3, 64, 64, generator=g), "mask": torch.ones(batch, 1, 64, 64), "camera": cams}
    x0 = 0.3 * torch.randn(batch, num_points, 3, generator=g)
    noise = torch.randn(batch, num_points, 3, generator=g)
    return model, b, x0, noise


def test_training_step_on_cuda_matches_cpu(device):
    """One fp32 forward+backward of the trainer's objective from the same weights and inputs: the loss and
    every parameter's gradient agree with the CPU's."""
    from pdmcli.diffusion.schedulers import DDPMScheduler
    from pdmcli.data.dataset import batch_to
    from pdmcli.train.trainer import DenoisingObjective

    model, b, x0, noise = _tiny_model_and_batch()
    t = torch.tensor([100, 700])
    results = []
    with no_tf32():
        for dev, paths in ((torch.device("cpu"), reference), (device, contextlib.nullcontext)):
            with paths():
                m = copy.deepcopy(model).to(dev).train()
                obj = DenoisingObjective(m, DDPMScheduler(), "image", False)
                loss = obj(x0.to(dev), t.to(dev), noise.to(dev), batch_to(b, dev))
                loss.backward()
            results.append((float(loss.detach()), {k: p.grad.detach().cpu() for k, p in m.named_parameters()
                                                   if p.grad is not None}))
    (loss_cpu, g_cpu), (loss_dev, g_dev) = results
    assert loss_dev == pytest.approx(loss_cpu, rel=1e-4)
    assert g_cpu.keys() == g_dev.keys() and len(g_cpu) > 10
    flat = lambda g: torch.cat([v.flatten() for v in g.values()])  # noqa: E731
    total = float(flat(g_cpu).norm())
    assert float((flat(g_dev) - flat(g_cpu)).norm()) <= 1e-3 * total
    # Per tensor 0.5 %: the reduction order of a BatchNorm's gradient alone moves it by ~0.1 % between two CPU
    # thread counts; a wrong gradient is off by O(1). Gradients that are zero in exact arithmetic (a bias
    # before a normalisation) are float noise: the floor is relative to the whole gradient.
    for name in g_cpu:
        diff = float((g_dev[name] - g_cpu[name]).norm())
        assert diff <= 5e-3 * float(g_cpu[name].norm()) + 1e-6 * total, f"grad {name}: |diff| {diff:.3e}"


def test_ddim_sample_on_cuda_matches_cpu(device):
    """Five DDIM steps from CPU-generator noise (the same numbers on both devices) land on the same cloud."""
    from pdmcli.diffusion.sampling import sample
    from pdmcli.diffusion.schedulers import DDIMScheduler
    from pdmcli.models.conditioning import condition_from_batch
    from pdmcli.data.dataset import batch_to

    model, b, _, _ = _tiny_model_and_batch()
    outs = []
    with no_tf32():
        # On CUDA the device run replays CUDA graphs (graphs="auto"); the dry run takes the same static-buffer
        # path without them (graphs="eager").
        for dev, paths, graphs in ((torch.device("cpu"), reference, "off"),
                                   (device, contextlib.nullcontext, "auto" if device.type == "cuda" else "eager")):
            with paths():
                m = copy.deepcopy(model).to(dev)
                sched = DDIMScheduler()
                sched.set_timesteps(5)
                cond = condition_from_batch(batch_to(b, dev), conditioning="image", use_category=False)
                gens = [torch.Generator().manual_seed(k) for k in range(2)]
                outs.append(sample(m, sched, cond, m.cfg.num_points, generator=gens, graphs=graphs).points.cpu())
    assert outs[1].isfinite().all()
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-3, atol=1e-3)
