"""DPM-Solver++(2M), ODE and SDE (``sample.sampler: dpm | dpm-sde``): its first and last steps against DDIM, its
convergence to the exact probability-flow solution of Gaussian data, its history kept per trajectory (DWS windows,
repeated calls), per-row generators, and parity with diffusers' ``DPMSolverMultistepScheduler`` where installed."""

from __future__ import annotations

import math

import pytest
import torch

from pdmcli.diffusion.config import DiffusionConfig, SampleConfig
from pdmcli.diffusion.dws import DWS
from pdmcli.diffusion.sampling import sample, scheduler_for
from pdmcli.diffusion.schedulers import DDIMScheduler, DPMSolverScheduler, make_scheduler
from pdmcli.samplesets.names import default_name

from builders.fusion_loop import Const, hand_rolled
from builders.gaussian_oracle import GaussianOracle


def _wavy(x: torch.Tensor, t: int) -> torch.Tensor:
    """A smooth stand-in for a network's ε (depends on x and t)."""
    return 0.8 * torch.tanh(x + t / 400.0) + 0.1 * x


def test_first_step_is_ddim_eta0_and_sde_first_step_is_ddim_eta1():
    x = torch.randn(3, 10, 3, generator=torch.Generator().manual_seed(0))
    for stochastic, eta in ((False, 0.0), (True, 1.0)):
        dpm, ddim = DPMSolverScheduler(stochastic=stochastic), DDIMScheduler(eta=eta)
        dpm.set_timesteps(10)
        ddim.set_timesteps(10)
        t = int(dpm.timesteps[0])
        got = dpm.chain().step(_wavy(x, t), t, x, torch.Generator().manual_seed(5))
        want = ddim.step(_wavy(x, t), t, x, torch.Generator().manual_seed(5))
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_second_step_uses_the_history_and_the_last_step_returns_x0():
    dpm, ddim = DPMSolverScheduler(), DDIMScheduler()
    dpm.set_timesteps(4)
    ddim.set_timesteps(4)
    ts = [int(t) for t in dpm.timesteps]
    x = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(1))
    chain = dpm.chain()
    x1 = chain.step(_wavy(x, ts[0]), ts[0], x)
    x2 = chain.step(_wavy(x1, ts[1]), ts[1], x1)
    assert not torch.allclose(x2, ddim.step(_wavy(x1, ts[1]), ts[1], x1), atol=1e-4)   # second order differs
    # The hand-written 2M update of the second step.
    ab = dpm.alphas_cumprod
    lam = lambda t: 0.5 * math.log(ab[t] / (1 - ab[t]))
    a_s, s_s, s_t = ab[ts[2]].sqrt(), (1 - ab[ts[2]]).sqrt(), (1 - ab[ts[1]]).sqrt()
    h, h0 = lam(ts[2]) - lam(ts[1]), lam(ts[1]) - lam(ts[0])
    m1 = dpm.predict_x0(_wavy(x, ts[0]), ts[0], x)
    m0 = dpm.predict_x0(_wavy(x1, ts[1]), ts[1], x1)
    want = float(s_s / s_t) * x1 + float(a_s * (1 - math.exp(-h))) * (m0 + 0.5 * (h / h0) * (m0 - m1))
    torch.testing.assert_close(x2, want, rtol=1e-5, atol=1e-5)
    # The last step (to the clean end) is first order: exactly the x̂_0 of its input.
    x3 = chain.step(_wavy(x2, ts[2]), ts[2], x2)
    x4 = chain.step(_wavy(x3, ts[3]), ts[3], x3)
    torch.testing.assert_close(x4, dpm.predict_x0(_wavy(x3, ts[3]), ts[3], x3))


def _ode_error(sched, steps: int, mu: float = 0.5, s: float = 0.3) -> float:
    """Max error against the exact probability-flow solution of Gaussian data N(mu, s²) from the same x_T:
    the standardised value (x_t - sqrt(ᾱ_t) mu) / sqrt(ᾱ_t s² + 1 - ᾱ_t) is constant along the flow."""
    sched.set_timesteps(steps)
    oracle = GaussianOracle(sched, mu, s)
    a = float(sched.alphas_cumprod[int(sched.timesteps[0])])
    xT = torch.randn(1, 2000, 3, generator=torch.Generator().manual_seed(7), dtype=torch.float64).float()
    exact = mu + s * (xT.double() - math.sqrt(a) * mu) / math.sqrt(a * s * s + 1 - a)
    out = sample(oracle, sched, None, 2000, x_T=xT).points.double()
    return float((out - exact).abs().max())


def test_dpm_converges_to_the_exact_ode_solution_faster_than_ddim():
    """On Gaussian data with the exact ε, the ODE solver's error against the exact flow falls as the steps grow,
    is below DDIM's (η = 0, first order) at every step count, and 40 steps beat DDIM's 200."""
    errs = {n: _ode_error(DPMSolverScheduler(), n) for n in (5, 10, 20, 40)}
    ddim = {n: _ode_error(DDIMScheduler(), n) for n in (5, 10, 20, 40, 200)}
    assert errs[5] > errs[10] > errs[20] > errs[40]
    assert all(errs[n] < ddim[n] for n in errs)
    assert errs[20] < ddim[20] / 2 and errs[40] < ddim[40] / 10
    assert errs[40] < 0.01 < ddim[200]


def test_sde_matches_the_gaussian_data_distribution():
    """The SDE variant on Gaussian data, the exact ε, x_T from the exact marginal: mean mu and variance near s²
    (on 25 steps; DDIM-25 eta 1 gets the same within a few per cent)."""
    mu, s = 0.5, 0.3
    sched = DPMSolverScheduler(stochastic=True)
    sched.set_timesteps(25)
    g = torch.Generator().manual_seed(3)
    a = float(sched.alphas_cumprod[int(sched.timesteps[0])])
    xT = math.sqrt(a) * mu + math.sqrt(a * s * s + 1 - a) * torch.randn(1, 20000, 3, generator=g)
    out = sample(GaussianOracle(sched, mu, s), sched, None, 20000, x_T=xT, generator=g).points.double()
    assert out.mean().item() == pytest.approx(mu, abs=0.005)
    assert out.var().item() == pytest.approx(s * s, rel=0.05)


@pytest.mark.parametrize("kind", ["dpm", "dpm-sde"])
def test_same_seed_same_cloud_at_any_batch_size_with_dws_and_guidance_free_calls(kind):
    """Per-row generators: row b of a batch is the cloud its seed gives alone, through DWS windows (two chains)
    and SDE noise; and a second call with the same seeds repeats the first (no history leaks between calls)."""
    sched = make_scheduler(DiffusionConfig(), kind, steps=12)
    recon, prior = Const(0.1), Const(-0.2)
    dws = DWS("reference", (900, 300), 100, 32, 1.0)
    gens = lambda seeds: [torch.Generator().manual_seed(s) for s in seeds]
    batch = sample(recon, sched, None, 32, prior=prior, fusion=dws, generator=gens([4, 5, 6])).points
    alone = sample(recon, sched, None, 32, prior=prior, fusion=dws, generator=gens([5])).points
    again = sample(recon, sched, None, 32, prior=prior, fusion=dws, generator=gens([4, 5, 6])).points
    torch.testing.assert_close(batch[1:2], alone, rtol=0, atol=1e-6)
    torch.testing.assert_close(batch, again, rtol=0, atol=0)


def test_dws_windows_step_each_chain_with_its_own_history():
    """DWS with the ODE solver equals the loop written out with one history per trajectory (the prior's own in
    each window, a new one after each fusion); one history shared by both chains gives another cloud."""
    s = DPMSolverScheduler()
    s.set_timesteps(12)
    recon, prior = Const(0.1), Const(-0.3)
    dws = DWS("reference", (900, 300), 200, 32, 1.0)                # windows of 2 grid steps
    wins = dws.windows(s.timesteps, 1000)
    assert [w.length for w in wins] == [2, 2]
    xT = torch.randn(2, 16, 3, generator=torch.Generator().manual_seed(0))
    res = sample(recon, s, None, 16, prior=prior, fusion=dws, x_T=xT)
    assert res.nfe == 12 + 4

    def fuse(xg, xr):
        w = torch.sigmoid((xg - xr).pow(2).sum(-1, keepdim=True))
        return w * xg + (1 - w) * xr

    torch.testing.assert_close(res.points, hand_rolled(s, xT.clone(), wins, 0.1, -0.3, fuse))

    class Shared:                                       # the same scheduler, one history for every trajectory
        def __init__(self, inner):
            self.inner, self.timesteps = inner.chain(), inner.timesteps

        def chain(self):
            return self.inner

    shared = hand_rolled(Shared(s), xT.clone(), wins, 0.1, -0.3, fuse)
    assert not torch.allclose(res.points, shared, atol=1e-4)


def test_config_names_and_default_steps():
    d = DiffusionConfig()
    for kind in ("dpm", "dpm-sde"):
        sc = SampleConfig(sampler=kind, eta=1.0, guidance=2.0, silhouette=1.0)
        assert sc.resolved_steps(1000) == 25
        assert default_name(sc, 1000, True) == f"{kind}25-g2-sil1-dws"       # eta is DDIM's alone
        sched = scheduler_for(d, sc)
        assert isinstance(sched, DPMSolverScheduler) and sched.stochastic == (kind == "dpm-sde")
        assert len(sched.timesteps) == 25
    assert default_name(SampleConfig(sampler="dpm", steps=13, condition="none"), 1000, True) == "prior-dpm13"
    with pytest.raises(ValueError, match="dpm-sde"):
        SampleConfig(sampler="unipc")


@pytest.mark.parametrize("stochastic", [False, True])
@pytest.mark.parametrize("steps", [5, 12, 25])
def test_parity_with_diffusers(stochastic, steps):
    """Step for step against diffusers' DPMSolverMultistepScheduler (solver_order 2, midpoint, trailing grid,
    lower-order final step), the same ε function and the same generator for the SDE's noise."""
    diffusers = pytest.importorskip("diffusers")
    ours = DPMSolverScheduler(stochastic=stochastic)
    ours.set_timesteps(steps)
    theirs = diffusers.DPMSolverMultistepScheduler(
        num_train_timesteps=1000, beta_start=1e-5, beta_end=8e-3, beta_schedule="linear", solver_order=2,
        algorithm_type="sde-dpmsolver++" if stochastic else "dpmsolver++", timestep_spacing="trailing")
    theirs.set_timesteps(steps)
    assert theirs.timesteps.tolist() == ours.timesteps.tolist()
    mu, s = 0.5, 0.3
    oracle = GaussianOracle(ours, mu, s)
    x = torch.randn(2, 64, 3, generator=torch.Generator().manual_seed(0))
    y = x.clone()
    g_ours, g_theirs = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    chain = ours.chain()
    for t in ours.timesteps.tolist():
        tt = torch.full((2,), t, dtype=torch.long)
        x = chain.step(oracle(x, tt, None), t, x, g_ours)
        y = theirs.step(oracle(y, tt, None), t, y, generator=g_theirs).prev_sample
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-4)
