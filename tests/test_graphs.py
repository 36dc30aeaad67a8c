"""The sampling step's graph wrapper (pdmcli/diffusion/graphs.py) and the frozen-weights cache
(pdmcli/models/frozen.py), on the CPU: the static-buffer logic of a recording in ``eager`` mode (what a CUDA
graph replays from), its keys and fallbacks, and samples that do not depend on either."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from pdmcli.diffusion.graphs import GraphedCall, resolve_mode
from pdmcli.diffusion.sampling import sample
from pdmcli.diffusion.schedulers import DDIMScheduler, DDPMScheduler, DPMSolverScheduler
from pdmcli.geometry.cameras import Camera, camera_from_r2n2
from pdmcli.models.conditioning import Condition
from pdmcli.models.config import ModelConfig
from pdmcli.models.frozen import derived, frozen_weights
from pdmcli.models.pdm import build_model


class Counting(torch.nn.Module):
    """out = x * w + t[:, None, None] + cond.images.mean() (B, N, 3); counts its calls."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor(2.0))
        self.calls = 0

    def forward(self, x, t, cond):
        self.calls += 1
        return x * self.w + t[:, None, None].float() + cond.images.mean()


def _cond(seed=0, B=2):
    g = torch.Generator().manual_seed(seed)
    cams = Camera.stack([camera_from_r2n2(10.0 * i, 20.0, 1.0, image_size=8) for i in range(B)])
    return Condition(images=torch.rand(B, 3, 8, 8, generator=g), camera=cams)


def test_modes_resolve_by_device():
    assert resolve_mode("auto", torch.device("cpu")) == "off"
    assert resolve_mode("eager", torch.device("cpu")) == "eager"
    with pytest.raises(ValueError, match="mode"):
        resolve_mode("sometimes", torch.device("cpu"))


def test_recording_copies_only_what_changed_and_returns_fresh_outputs():
    net = Counting()
    call = GraphedCall(net, torch.device("cpu"), mode="eager")
    cond = _cond()
    with torch.no_grad():
        outs = []
        for step in range(4):
            x = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(step))
            t = torch.full((2,), 900 - step)
            out = call(x, t, cond)
            torch.testing.assert_close(out, x * 2.0 + t[:, None, None].float() + cond.images.mean(), rtol=0, atol=0)
            outs.append(out)
        rec = next(iter(call._recordings.values()))
        # First call: recorded (buffers cloned, nothing copied); each later one refills x and t only.
        assert call.recordings == 1 and call.replays == 4 and rec.copies == 2 * 3
        ptrs = {o.data_ptr() for o in outs} | {b.data_ptr() for b in rec.static}
        assert len(ptrs) == len(outs) + len(rec.static)                # every result is a fresh tensor
        # A condition changed in place is copied again (its version moved); the result follows it.
        cond.images.mul_(0.5)
        x = torch.ones(2, 5, 3)
        out = call(x, torch.zeros(2, dtype=torch.long), cond)
        assert rec.copies == 6 + 3
        torch.testing.assert_close(out, x * 2.0 + cond.images.mean(), rtol=0, atol=0)


def test_new_shapes_record_again_and_past_max_graphs_run_plain():
    net = Counting()
    call = GraphedCall(net, torch.device("cpu"), mode="eager", max_graphs=2)
    with torch.no_grad():
        for B in (2, 1, 3):
            cond = _cond(B=B)
            x, t = torch.randn(B, 4, 3), torch.zeros(B, dtype=torch.long)
            torch.testing.assert_close(call(x, t, cond), x * 2.0 + cond.images.mean())
    assert call.recordings == 2 and call.replays == 2           # the third shape ran as a plain call
    # A changed plain value (the camera's image size) is a new key too.
    cams = _cond().camera
    other = dataclasses.replace(cams, image_size=(16, 16))
    assert GraphedCall(net, torch.device("cpu"), mode="eager")._recordings == {}
    from pdmcli.diffusion.graphs import _flatten
    assert _flatten(cams, []) != _flatten(other, [])


def test_a_failed_recording_falls_back_with_its_reason(monkeypatch):
    net = Counting()
    call = GraphedCall(net, torch.device("cpu"), mode="cuda")            # no CUDA here: recording fails
    cond = _cond()
    x, t = torch.randn(2, 4, 3), torch.zeros(2, dtype=torch.long)
    with torch.no_grad(), pytest.warns(RuntimeWarning, match="graph recording failed"):
        out = call(x, t, cond)
    torch.testing.assert_close(out, x * 2.0 + cond.images.mean())
    assert call.fallback_reason and "recording failed" in call.fallback_reason and call.recordings == 0
    with torch.no_grad():
        call(x, t, cond)                                              # plain from now on, no second warning


def _tiny():
    cfg = ModelConfig(preset="custom", dim=32, depth=2, num_points=128, num_groups=8, group_size=8, lga_k=4,
                      encoder="cnn", encoder_channels=8, cnn_width=8, hfinet_fp_channels=[32],
                      hfinet_head_channels=[32], d_state=4)
    torch.manual_seed(0)
    return build_model(cfg).eval(), _cond(B=2)


@pytest.mark.parametrize("sampler", ["ddim", "ddpm", "dpm-sde"])
def test_samples_are_the_same_with_and_without_the_recordings(sampler):
    model, cond = _tiny()
    cond = cond._replace(images=torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(3)))
    sched = {"ddim": DDIMScheduler(), "ddpm": DDPMScheduler(num_train_steps=30),
             "dpm-sde": DPMSolverScheduler(stochastic=True)}[sampler]
    sched.set_timesteps(6)
    runs = {}
    for mode in ("off", "eager"):
        gens = [torch.Generator().manual_seed(k) for k in range(2)]
        runs[mode] = sample(model, sched, cond, 128, generator=gens, graphs=mode).points
    assert torch.equal(runs["off"], runs["eager"])


def test_derived_is_computed_once_inside_frozen_weights_only():
    layer = torch.nn.Linear(3, 2)
    made = []

    def compute():
        made.append(1)
        return layer.weight.t()

    derived(layer, "t", compute)
    with torch.no_grad():
        derived(layer, "t", compute)
    assert len(made) == 2                                              # no block: every call
    with frozen_weights():
        with torch.no_grad():
            a = derived(layer, "t", compute)
            b = derived(layer, "t", compute)
            with frozen_weights():                                     # nested: the same cache
                c = derived(layer, "t", compute)
        d = derived(layer, "t", compute)                               # autograd on: computed, not cached
    assert a is b is c and d is not a and len(made) == 4
    with frozen_weights(), torch.no_grad():
        derived(layer, "t", compute)                                   # a new block starts empty
    assert len(made) == 5


def test_frozen_weights_keep_the_model_numbers_on_the_accelerator_path():
    from pdmcli.ops.sync import forced

    model, cond = _tiny()
    x, t = torch.randn(2, 128, 3, generator=torch.Generator().manual_seed(1)), torch.tensor([5, 600])
    with torch.no_grad(), forced():
        plain = model(x, t, cond)
        with frozen_weights():
            model(x, t, cond)                                          # fills the cache
            cached = model(x, t, cond)
    assert torch.equal(plain, cached)
