"""BDM blending (sample.fusion: bdm) against a point-by-point twin, its invariants, its windows (the reference
schedule, shared with DWS) and the whole loop against a hand-rolled trajectory."""

from __future__ import annotations

import pytest
import torch

from pdmcli.diffusion.bdm import BDM, bdm_blend, bdm_choice
from pdmcli.diffusion.config import SampleConfig
from pdmcli.diffusion.dws import DWS, FusionWindow
from pdmcli.diffusion.fusion import FUSIONS, fusion_plan
from pdmcli.diffusion.sampling import sample
from pdmcli.diffusion.schedulers import DDIMScheduler, DDPMScheduler

from builders.fusion_loop import Const, hand_rolled


def bdm_blend_naive(x_g, x_r, seeds):
    """The blending as BDM states it, one sample and one point at a time: sample b draws N fair coins
    (``randint(0, 2)``, 1 = the prior's point) from its own generator seeded ``seeds[b]``; each output point is
    copied from the chosen cloud."""
    B, N, _ = x_g.shape
    out = torch.empty_like(x_r)
    for b in range(B):
        coins = torch.randint(0, 2, (N,), generator=torch.Generator().manual_seed(seeds[b]))
        for j in range(N):
            out[b, j] = x_g[b, j] if int(coins[j]) == 1 else x_r[b, j]
    return out


def _gens(seeds):
    return [torch.Generator().manual_seed(s) for s in seeds]


def test_blend_matches_the_naive_twin_and_takes_whole_points():
    g = torch.Generator().manual_seed(0)
    x_g, x_r = torch.randn(3, 40, 3, generator=g), torch.randn(3, 40, 3, generator=g)
    seeds = [5, 6, 7]
    out = bdm_blend(x_g, x_r, _gens(seeds))
    torch.testing.assert_close(out, bdm_blend_naive(x_g, x_r, seeds), rtol=0, atol=0)
    from_prior = (out == x_g).all(-1)
    from_recon = (out == x_r).all(-1)
    assert bool((from_prior ^ from_recon).all())           # every point is one cloud's, never a mixture
    with pytest.raises(ValueError):
        bdm_blend(x_g, x_r[:, :10])


def test_choice_is_fair_independent_and_per_sample():
    coins = bdm_choice((4, 20000), torch.Generator().manual_seed(1))
    share = coins.float().mean(dim=1)
    # 20000 fair coins: the share's standard deviation is 0.0035; 0.02 is > 5 of them.
    assert bool(((share - 0.5).abs() < 0.02).all())
    assert (coins[0] != coins[1]).float().mean() > 0.45     # rows are not copies of each other
    # One generator per sample: a sample's coins do not depend on its batch-mates.
    alone = bdm_choice((1, 64), _gens([3]))
    in_batch = bdm_choice((3, 64), _gens([9, 3, 4]))
    assert torch.equal(alone[0], in_batch[1])
    with pytest.raises(ValueError):
        bdm_choice((2, 8), _gens([1]))


def test_plan_from_config_and_windows_shared_with_dws():
    assert FUSIONS == ("dws", "bdm", "none")
    assert fusion_plan(SampleConfig(fusion="none")) is None
    assert isinstance(fusion_plan(SampleConfig()), DWS)
    plan = fusion_plan(SampleConfig(fusion="bdm", dws_milestones=[500, 100], dws_window=32))
    assert plan == BDM((500, 100), 32)
    s = DDPMScheduler()
    s.set_timesteps(1000)
    bdm, dws = BDM(), DWS.reference()
    assert bdm.windows(s.timesteps, 1000) == dws.windows(s.timesteps, 1000)
    assert bdm.windows(s.timesteps, 1000)[0] == FusionWindow(64, 16)  # BDM's timesteps[1000 - 936:]
    assert bdm.prior_steps(s.timesteps, 1000) == 80
    with pytest.raises(ValueError, match="sample.fusion"):
        SampleConfig(fusion="average")


def test_bdm_in_the_loop_matches_a_hand_rolled_trajectory():
    """DDIM (eta 0: no noise drawn) with two 2-step windows: the coins are the only draws from each sample's
    generator after its initial noise, so the hand-rolled loop with fresh generators of the same seeds must give
    the same clouds; DWS on the same plan differs."""
    s = DDIMScheduler(eta=0.0)
    s.set_timesteps(20)
    recon, prior = Const(0.1), Const(-0.3)
    plan = BDM((700, 100), 100)
    seeds = [11, 12]
    res = sample(recon, s, None, 16, prior=prior, fusion=plan, generator=_gens(seeds), center_noise=True)
    wins = plan.windows(s.timesteps, 1000)
    assert [w.length for w in wins] == [2, 2] and res.nfe == 20 + 4
    gens = _gens(seeds)
    x = torch.stack([torch.randn(16, 3, generator=g) for g in gens])
    x = x - x.mean(dim=1, keepdim=True)                    # center_noise: BDM's mean-centred start

    def blend(xg, xr):                  # each sample's coins, from its own generator, after its noise
        coins = torch.stack([torch.randint(0, 2, (16,), generator=g) for g in gens])
        return torch.where(coins[..., None] == 1, xg, xr)

    x = hand_rolled(s, x, wins, 0.1, -0.3, blend)
    torch.testing.assert_close(res.points, x)
    dws = sample(recon, s, None, 16, prior=prior, fusion=DWS("reference", (700, 100), 100, 32, 1.0),
                 generator=_gens(seeds), center_noise=True)
    assert not torch.allclose(dws.points, res.points)


def test_center_noise_centres_the_start_only():
    s = DDIMScheduler(eta=0.0)
    s.set_timesteps(1)
    zero = Const(0.0)
    a = sample(zero, s, None, 64, generator=_gens([1]), center_noise=True).points
    b = sample(zero, s, None, 64, generator=_gens([1])).points
    # With ε = 0 one DDIM step to t = 0 scales x_T by 1/sqrt(ᾱ): the centred start stays centred, the other does not
    # move its mean to zero; the two differ by exactly the scaled mean of the noise.
    torch.testing.assert_close(a.mean(dim=1), torch.zeros(1, 3), atol=1e-6, rtol=0)
    torch.testing.assert_close(a, b - b.mean(dim=1, keepdim=True), atol=1e-5, rtol=1e-5)
