"""Scheduler math against closed forms, DDIM/DDPM equivalences, and the sampling loop on an exact toy."""

from __future__ import annotations

import math

import pytest
import torch

from pdmcli.diffusion.config import DiffusionConfig, SampleConfig
from pdmcli.diffusion.sampling import sample
from pdmcli.diffusion.schedulers import DDIMScheduler, DDPMScheduler, make_scheduler, make_timesteps, randn
from builders.gaussian_oracle import GaussianOracle


def test_alphas_cumprod_closed_form():
    s = DDPMScheduler()
    betas = [1e-5 + (8e-3 - 1e-5) * i / 999 for i in range(1000)]
    for t in (0, 1, 10, 500, 999):
        expect = math.prod(1 - b for b in betas[: t + 1])
        assert s.alphas_cumprod[t].item() == pytest.approx(expect, rel=1e-10)
    assert s.betas[0].item() == pytest.approx(1e-5) and s.betas[-1].item() == pytest.approx(8e-3)


def test_cosine_and_scaled_linear_schedules():
    c = DDPMScheduler(schedule="cosine", num_train_steps=100)
    s = 0.008
    f = lambda t: math.cos((t / 100 + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    assert c.alphas_cumprod[49].item() == pytest.approx(f(50) / f(0), rel=1e-9)
    q = DDPMScheduler(schedule="scaled_linear", num_train_steps=3, beta_start=1e-4, beta_end=1e-2)
    mid = ((1e-4 ** 0.5 + 1e-2 ** 0.5) / 2) ** 2
    assert q.betas[1].item() == pytest.approx(mid)
    with pytest.raises(ValueError):
        DDPMScheduler(schedule="quadratic")


def test_add_noise_closed_form():
    s = DDPMScheduler()
    g = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(3, 5, 3, generator=g), torch.randn(3, 5, 3, generator=g)
    t = torch.tensor([0, 400, 999])
    xt = s.add_noise(x0, noise, t)
    for b in range(3):
        a = s.alphas_cumprod[t[b]].item()
        torch.testing.assert_close(xt[b], math.sqrt(a) * x0[b] + math.sqrt(1 - a) * noise[b])


def test_ddpm_posterior_mean_variance_closed_form():
    """μ̃ and β̃ of Ho et al. eq. 7, computed by hand from β for one step t -> t-1."""
    s = DDPMScheduler()
    g = torch.Generator().manual_seed(1)
    x0, xt = torch.randn(1, 4, 3, generator=g, dtype=torch.float64), torch.randn(1, 4, 3, generator=g,
                                                                                   dtype=torch.float64)
    t = 500
    beta = s.betas[t].item()
    abar_t, abar_p = s.alphas_cumprod[t].item(), s.alphas_cumprod[t - 1].item()
    mean, var = s.posterior(x0, t, xt)
    mu = math.sqrt(abar_p) * beta / (1 - abar_t) * x0 + math.sqrt(1 - beta) * (1 - abar_p) / (1 - abar_t) * xt
    torch.testing.assert_close(mean, mu)
    assert var.item() == pytest.approx((1 - abar_p) / (1 - abar_t) * beta, rel=1e-12)
    large = DDPMScheduler(variance="fixed_large")
    assert large.posterior(x0, t, xt)[1].item() == pytest.approx(beta, rel=1e-12)


def test_ddpm_step_is_mean_plus_scaled_noise_and_last_step_is_noiseless():
    s = DDPMScheduler()
    xt = torch.randn(2, 6, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    eps = torch.randn(2, 6, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    out = s.step(eps, 300, xt, torch.Generator().manual_seed(7))
    x0 = (xt - (1 - s.alphas_cumprod[300]).sqrt() * eps) / s.alphas_cumprod[300].sqrt()
    mean, var = s.posterior(x0, 300, xt)
    z = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    torch.testing.assert_close(out, mean + var.sqrt() * z)
    # At t = 0 the step returns x̂_0 exactly (ᾱ_prev = 1).
    torch.testing.assert_close(s.step(eps, 0, xt), (xt - (1 - s.alphas_cumprod[0]).sqrt() * eps)
                               / s.alphas_cumprod[0].sqrt())


def test_timestep_grids():
    assert make_timesteps(1000, 1000, "trailing").tolist() == list(range(999, -1, -1))
    assert make_timesteps(1000, 1000, "leading").tolist() == list(range(999, -1, -1))
    assert make_timesteps(1000, 4, "trailing").tolist() == [999, 749, 499, 249]
    assert make_timesteps(1000, 4, "leading").tolist() == [750, 500, 250, 0]
    assert make_timesteps(1000, 3, "linspace").tolist() == [999, 500, 0]
    s = DDIMScheduler()
    s.set_timesteps(50)
    ts = s.timesteps
    assert len(set(ts.tolist())) == 50 and bool((ts[:-1] > ts[1:]).all())
    assert s.previous_timestep(int(ts[0])).item() == int(ts[1])
    assert s.previous_timestep(int(ts[-1])).item() == -1
    with pytest.raises(ValueError):
        s.previous_timestep(998)        # not on the 50-step grid


def _rebuilt(s):
    """A scheduler of the same class built from ``s.to_config()``'s constructor arguments."""
    return type(s)(**{k: v for k, v in s.to_config().items() if k != "type"})


def test_to_config_holds_the_constructor_arguments():
    for s in (DDPMScheduler(schedule="cosine", variance="fixed_large", clip_sample=1.5),
              DDIMScheduler(eta=0.3, timestep_spacing="leading", beta_end=0.02)):
        r = _rebuilt(s)
        assert s.to_config()["type"] == type(s).__name__ and r.to_config() == s.to_config()
        torch.testing.assert_close(r.alphas_cumprod, s.alphas_cumprod)
        assert repr(r) == repr(s) and "eta=0.3" in repr(DDIMScheduler(eta=0.3))


def _same_scheduler(a, b):
    assert type(a) is type(b) and a.to_config() == b.to_config()
    for name in ("betas", "alphas", "alphas_cumprod", "timesteps"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("d", [DiffusionConfig(), DiffusionConfig(num_train_steps=100, beta_start=1e-4, beta_end=0.02,
                                                                  schedule="cosine", variance="fixed_large",
                                                                  clip_sample=1.5, prediction="v")])
def test_make_scheduler_equals_the_class_built_by_hand(d):
    """make_scheduler (the one builder every stage, the trainer and bench/ use) reads every forward-process field."""
    by_hand = DDPMScheduler(d.num_train_steps, d.beta_start, d.beta_end, d.schedule, clip_sample=d.clip_sample,
                            variance=d.variance, prediction_type=d.prediction)
    _same_scheduler(make_scheduler(d), by_hand)
    ddim = DDIMScheduler(d.num_train_steps, d.beta_start, d.beta_end, d.schedule, timestep_spacing="leading",
                         clip_sample=d.clip_sample, eta=0.4, prediction_type=d.prediction)
    ddim.set_timesteps(20)
    got = make_scheduler(d, "ddim", eta=0.4, timestep_spacing="leading", steps=20)
    _same_scheduler(got, ddim)
    assert len(got.timesteps) == 20 and got.timesteps[0] < d.num_train_steps - 1  # the leading 20-step grid
    # A scheduler as the source: its forward process, another sampler (the trainer's validation DDIM twin).
    _same_scheduler(make_scheduler(by_hand, "ddim", eta=0.4, timestep_spacing="leading", steps=20), ddim)
    _same_scheduler(make_scheduler(by_hand), by_hand)
    # The sampling stage's adapter is the same builder.
    from pdmcli.diffusion.sampling import scheduler_for
    _same_scheduler(scheduler_for(d, SampleConfig(sampler="ddim", eta=0.4, steps=20, timestep_spacing="leading")),
                    ddim)
    with pytest.raises(ValueError, match="unknown scheduler kind"):
        make_scheduler(d, "euler")


def test_ddim_eta1_full_grid_equals_ddpm_given_same_noise():
    """Algebraically DDIM(η=1) on the full grid is DDPM with fixed_small variance."""
    ddpm, ddim = DDPMScheduler(), DDIMScheduler(eta=1.0)
    xt = torch.randn(2, 5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    eps = torch.randn(2, 5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    for t in (999, 500, 1):
        a = ddpm.step(eps, t, xt, torch.Generator().manual_seed(5))
        b = ddim.step(eps, t, xt, torch.Generator().manual_seed(5))
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


def test_ddim_eta0_deterministic_and_exact_for_a_point_mass():
    """With data at one point c the exact ε is (x_t - sqrt(ᾱ_t) c) / sqrt(1 - ᾱ_t): DDIM η=0 lands on c
    from any x_T in any number of steps, and twice the same x_T gives the same result."""
    c = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)

    class PointMass(torch.nn.Module):
        def __init__(self, sched):
            super().__init__()
            self.s = sched

        def encode_image(self, images):
            return None

        def forward(self, x, t, cond):
            a = self.s.alphas_cumprod[t].to(x.dtype).view(-1, 1, 1)
            return (x - a.sqrt() * c) / (1 - a).sqrt()

    for n in (1, 7, 50):
        s = DDIMScheduler(eta=0.0)
        s.set_timesteps(n)
        xT = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(n))
        r1 = sample(PointMass(s), s, None, 8, x_T=xT)
        r2 = sample(PointMass(s), s, None, 8, x_T=xT)
        assert r1.nfe == n
        torch.testing.assert_close(r1.points, r2.points, rtol=0, atol=0)
        torch.testing.assert_close(r1.points, c.float().expand(2, 8, 3), rtol=0, atol=1e-4)


def _expected_variance(sched, kind, eta, s2, var_T):
    """Closed-form variance after sampling 1-D Gaussian data with the exact ε: each step is affine in the
    centred state y_t = x_t - sqrt(ᾱ_t) mu, y_s = A y_t + σ z, so Var_s = A² Var_t + σ² (by hand, from the
    DDPM posterior / DDIM update formulas)."""
    ab = sched.alphas_cumprod.tolist()
    ts = sched.timesteps.tolist()
    var = var_T
    for i, t in enumerate(ts):
        a_t = ab[t]
        a_s = ab[ts[i + 1]] if i + 1 < len(ts) else 1.0
        v_t = a_t * s2 + 1 - a_t
        k_x0, k_eps = math.sqrt(a_t) * s2 / v_t, math.sqrt(1 - a_t) / v_t   # x̂_0 and ε̂ per unit of y_t
        if kind == "ddpm":
            beta = 1 - a_t / a_s
            c0, c1 = math.sqrt(a_s) * beta / (1 - a_t), math.sqrt(1 - beta) * (1 - a_s) / (1 - a_t)
            A, sig2 = c0 * k_x0 + c1, (1 - a_s) / (1 - a_t) * beta if i + 1 < len(ts) else 0.0
        else:
            sig2 = eta ** 2 * (1 - a_s) / (1 - a_t) * (1 - a_t / a_s)
            A = math.sqrt(a_s) * k_x0 + math.sqrt(max(1 - a_s - sig2, 0.0)) * k_eps
        var = A * A * var + sig2
    return var


@pytest.mark.parametrize("kind,steps,eta", [("ddpm", 1000, 0.0), ("ddim", 1000, 1.0), ("ddim", 50, 0.0),
                                            ("ddpm", 100, 0.0), ("ddim", 25, 0.5)])
def test_samplers_on_gaussian_toy_match_closed_form(kind, steps, eta):
    """1-D Gaussian data N(mu, s²) per coordinate, the exact ε-predictor, x_T from the exact marginal: the
    sample mean must be mu and the variance the closed-form value of the discrete sampler (close to s² on fine
    grids; DDIM with few steps shrinks it, by a known amount). 60k draws: var has ~0.6 % standard error."""
    mu, s = 0.5, 0.3
    sched = DDPMScheduler(num_train_steps=1000) if kind == "ddpm" else DDIMScheduler(eta=eta)
    sched.set_timesteps(steps)
    model = GaussianOracle(sched, mu, s)
    g = torch.Generator().manual_seed(123)
    a = sched.alphas_cumprod[int(sched.timesteps[0])].item()
    var_T = a * s * s + 1 - a
    xT = math.sqrt(a) * mu + math.sqrt(var_T) * torch.randn(1, 20000, 3, generator=g)
    out = sample(model, sched, None, 20000, x_T=xT, generator=g).points.double()
    expect = _expected_variance(sched, kind, eta, s * s, var_T)
    assert out.mean().item() == pytest.approx(mu, abs=0.005)
    assert out.var().item() == pytest.approx(expect, rel=0.03)
    if steps == 1000:
        assert expect == pytest.approx(s * s, rel=0.03)      # the full grid recovers the data distribution


@pytest.mark.slow  # a distribution test: thousands of samples through both samplers
def test_ddim_eta1_matches_ddpm_in_distribution_from_gaussian_start():
    mu, s = -0.2, 0.5
    stats = []
    for sched in (DDPMScheduler(), DDIMScheduler(eta=1.0)):
        sched.set_timesteps(1000)
        out = sample(GaussianOracle(sched, mu, s), sched, None, 20000, batch_size=1,
                     generator=torch.Generator().manual_seed(9)).points
        stats.append((out.mean().item(), out.var().item()))
    assert stats[0][0] == pytest.approx(stats[1][0], abs=0.01)
    assert stats[0][1] == pytest.approx(stats[1][1], rel=0.03)


def test_randn_per_row_generators_are_batch_independent():
    gens = [torch.Generator().manual_seed(s) for s in (1, 2, 3)]
    batch = randn((3, 4, 3), gens)
    alone = randn((1, 4, 3), [torch.Generator().manual_seed(2)])
    torch.testing.assert_close(batch[1:2], alone, rtol=0, atol=0)
    with pytest.raises(ValueError):
        randn((2, 4, 3), gens)


def test_configs_validate():
    with pytest.raises(ValueError):
        DiffusionConfig(beta_start=0.1, beta_end=0.01)
    with pytest.raises(ValueError):
        SampleConfig(sampler="euler")
    assert SampleConfig(sampler="ddim").resolved_steps(1000) == 50
    assert SampleConfig().resolved_steps(1000) == 1000
    assert SampleConfig(steps=2000).resolved_steps(1000) == 1000


@pytest.mark.parametrize("prediction", ["epsilon", "sample", "v"])
def test_prediction_types_round_trip_to_the_noise(prediction):
    """training_target then epsilon gives back the noise that made x_t (so a perfect network of any type
    drives the sampler exactly as a perfect ε-network); with the true x0 every DDIM step lands on the forward
    process of that x0."""
    from pdmcli.diffusion.schedulers import DDIMScheduler

    g = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(3, 16, 3, generator=g), torch.randn(3, 16, 3, generator=g)
    t = torch.tensor([0, 400, 999])
    sched = DDIMScheduler(prediction_type=prediction)
    x_t = sched.add_noise(x0, noise, t)
    target = sched.training_target(x0, noise, t)
    torch.testing.assert_close(sched.epsilon(target, t, x_t), noise, rtol=1e-4, atol=1e-4)
    if prediction == "sample":
        assert torch.equal(target, x0)
    sched.set_timesteps(10)
    step_t = int(sched.timesteps[3])
    x = sched.add_noise(x0, noise, torch.full((3,), step_t))
    eps = sched.epsilon(sched.training_target(x0, noise, torch.full((3,), step_t)), step_t, x)
    prev = int(sched.timesteps[4])
    torch.testing.assert_close(sched.step(eps, step_t, x), sched.add_noise(x0, noise, torch.full((3,), prev)),
                               rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="prediction"):
        DDIMScheduler(prediction_type="x0")
    assert _rebuilt(sched).prediction_type == prediction
