"""The fast sampler of the demo preset: the ``quadratic`` timestep grid (``sample.timestep_spacing``) and image
guidance whose image-withheld call runs on every k-th step only (``sample.guidance_every``), each against a
hand-computed value or the loop written out by hand, and the preset's cost in network calls."""

from __future__ import annotations

import math

import pytest
import torch

from pdmcli.config import resolve_config
from pdmcli.diffusion.config import DiffusionConfig, SampleConfig
from pdmcli.diffusion.dws import DWS
from pdmcli.diffusion.fusion import fusion_plan
from pdmcli.diffusion.sampling import sample, scheduler_for
from pdmcli.diffusion.schedulers import DDIMScheduler, make_scheduler, make_timesteps
from pdmcli.models.conditioning import Condition
from pdmcli.samplesets.names import default_name

from builders.guided import Guided as GuidedStub


# ------------------------------------------------------------------------------------------ the quadratic grid
def test_quadratic_grid_hand_computed():
    # round(1000 * ((12 - k) / 12) ** 2) - 1, k = 0..11
    assert make_timesteps(1000, 12, "quadratic").tolist() == [999, 839, 693, 561, 443, 339, 249, 173, 110, 61,
                                                              27, 6]
    assert make_timesteps(1000, 1, "quadratic").tolist() == [999]


@pytest.mark.parametrize("T", [10, 50, 1000])
def test_quadratic_grid_is_strictly_descending_from_t_minus_1_for_every_length(T):
    for n in range(1, T + 1):
        ts = make_timesteps(T, n, "quadratic").tolist()
        assert len(ts) == n and ts[0] == T - 1 and ts[-1] >= 0
        assert all(a > b for a, b in zip(ts, ts[1:])), (T, n, ts)
    assert make_timesteps(T, T, "quadratic").tolist() == list(range(T - 1, -1, -1))


def test_quadratic_grid_steps_shrink_toward_the_clean_end():
    gaps = -torch.diff(make_timesteps(1000, 14, "quadratic"))
    assert all(a >= b for a, b in zip(gaps.tolist(), gaps[1:].tolist()))
    trailing = make_timesteps(1000, 14, "trailing")
    assert int(make_timesteps(1000, 14, "quadratic")[-1]) < int(trailing[-1])      # ends nearer t = 0


def test_quadratic_spacing_is_a_sample_setting():
    sched = scheduler_for(DiffusionConfig(), SampleConfig(sampler="dpm-sde", steps=12, timestep_spacing="quadratic"))
    assert sched.timesteps.tolist() == make_timesteps(1000, 12, "quadratic").tolist()
    with pytest.raises(ValueError, match="timestep_spacing"):
        SampleConfig(timestep_spacing="cubic")


# ------------------------------------------------------------------------------------------ guidance every k steps
def Guided() -> GuidedStub:
    """eps depends on x, t and whether the image is kept; counts its calls."""
    return GuidedStub(lambda x, t: torch.tanh(x + t / 1000.0) + 0.2, lambda x, t: 0.5 * torch.sin(x) - 0.4 * t / 1000.0)


def _by_hand(sched, xT, w, k):
    """The loop written out: both predictions on steps 0, k, 2k, ...; between them the conditional one plus
    (w - 1) times the last difference."""
    x, delta = xT.clone(), None
    for i, t in enumerate(sched.timesteps.tolist()):
        tt = torch.full((x.shape[0],), t, dtype=torch.long)
        c = torch.tanh(x + t / 1000.0) + 0.2
        if i % k == 0:
            u = 0.5 * torch.sin(x) - 0.4 * (tt.float()[:, None, None] / 1000.0)
            delta = c - u
            eps = u + w * (c - u)
        else:
            eps = c + (w - 1) * delta
        x = sched.step(eps, t, x)
    return x


@pytest.mark.parametrize("k", [1, 2, 3])
def test_guidance_every_k_steps_reuses_the_last_difference(k):
    s = DDIMScheduler(eta=0.0)
    s.set_timesteps(7)
    cond = Condition(images=torch.zeros(2, 3, 4, 4))
    xT = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(0))
    model = Guided()
    res = sample(model, s, cond, 5, x_T=xT, guidance=2.0, guidance_every=k)
    torch.testing.assert_close(res.points, _by_hand(s, xT, 2.0, k), rtol=1e-5, atol=1e-6)
    assert res.nfe == model.calls == 7 + math.ceil(7 / k)
    if k > 1:   # the reuse is an approximation: another cloud than guidance on every step
        full = sample(Guided(), s, cond, 5, x_T=xT, guidance=2.0).points
        assert not torch.allclose(res.points, full, atol=1e-4)
    with pytest.raises(ValueError, match="guidance_every"):
        sample(Guided(), s, cond, 5, x_T=xT, guidance=2.0, guidance_every=0)


def test_guidance_every_counts_through_dws_windows_and_rows_do_not_depend_on_the_batch():
    sched = make_scheduler(DiffusionConfig(), "dpm-sde", steps=14, timestep_spacing="quadratic")
    dws = DWS("reference", (936, 64), 16, 32, 1.0)
    prior_steps = dws.prior_steps(sched.timesteps, 1000)
    images = torch.zeros(3, 3, 4, 4)
    gens = lambda seeds: [torch.Generator().manual_seed(s) for s in seeds]
    model, prior = Guided(), Guided()
    res = sample(model, sched, Condition(images=images), 8, prior=prior, fusion=dws, generator=gens([4, 5, 6]),
                 guidance=2.0, guidance_every=2)
    assert res.nfe == 14 + 7 + prior_steps == model.calls + prior.calls
    alone = sample(Guided(), sched, Condition(images=images[1:2]), 8, prior=Guided(), fusion=dws,
                   generator=gens([5]), guidance=2.0, guidance_every=2)
    torch.testing.assert_close(res.points[1:2], alone.points, rtol=0, atol=1e-6)


def test_guidance_every_is_checked_and_named():
    for bad in (0, 17, 1.5, True):
        with pytest.raises(ValueError, match="guidance_every"):
            SampleConfig(guidance_every=bad)
    cfg = SampleConfig(sampler="dpm-sde", steps=14, guidance=2.0, guidance_every=2, silhouette=1.0)
    assert default_name(cfg, 1000, has_prior=True) == "dpm-sde14-g2-every2-sil1-dws"
    assert default_name(SampleConfig(sampler="dpm-sde", steps=14, guidance_every=2), 1000, False) == "dpm-sde14"
    assert default_name(SampleConfig(sampler="ddim", steps=25, eta=1.0, guidance=2.0), 1000, True) == \
        "ddim25-eta1-g2-dws"


# ------------------------------------------------------------------------------------------ the demo preset's cost
def test_demo_preset_samples_with_at_most_27_network_calls_per_object():
    """Counted by running the preset's sampler (grid, guidance, DWS windows) with stub networks."""
    cfg = resolve_config(["demo"])
    sc = cfg.sample
    sched = scheduler_for(cfg.diffusion, sc)
    model, prior = Guided(), Guided()
    res = sample(model, sched, Condition(images=torch.zeros(1, 3, 4, 4)), 4, prior=prior, fusion=fusion_plan(sc),
                 generator=[torch.Generator().manual_seed(0)], guidance=sc.guidance,
                 guidance_every=sc.guidance_every)
    assert res.nfe == model.calls + prior.calls <= 27
