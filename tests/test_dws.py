"""DWS weights and fusion on hand-made tensors, the schedules on several grids, and DWS inside the loop."""

from __future__ import annotations

import math

import pytest
import torch

from pdmcli.diffusion.config import SampleConfig
from pdmcli.diffusion.dws import DWS, FusionWindow, dws_fuse, dws_weights, dws_weights_naive
from pdmcli.diffusion.sampling import sample
from pdmcli.diffusion.schedulers import DDIMScheduler, DDPMScheduler

from builders.fusion_loop import Const, hand_rolled


def test_weights_hand_values():
    x_r = torch.zeros(1, 3, 3)
    x_g = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 1.0]]])
    w = dws_weights(x_g, x_r, delta=1.0)
    expect = torch.tensor([[0.5, 1 / (1 + math.exp(-1)), 1 / (1 + math.exp(-3))]])
    torch.testing.assert_close(w, expect)
    torch.testing.assert_close(dws_weights(x_g, x_r, delta=0.0), torch.full((1, 3), 0.5))


def test_weights_match_naive_twin():
    g = torch.Generator().manual_seed(0)
    x_g, x_r = torch.randn(2, 7, 3, generator=g), torch.randn(2, 7, 3, generator=g)
    for delta in (0.5, 1.0, 4.0):
        torch.testing.assert_close(dws_weights(x_g, x_r, delta), dws_weights_naive(x_g, x_r, delta))


def test_fuse_hand_values_and_invariants():
    x_r = torch.tensor([[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]])
    x_g = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
    out = dws_fuse(x_g, x_r, delta=1.0)
    w = 1 / (1 + math.exp(-4.0))
    torch.testing.assert_close(out, torch.tensor([[[0.0, 0.0, 0.0], [(1 - w) * 2.0, 0.0, 0.0]]]))
    g = torch.Generator().manual_seed(1)
    a, b = torch.randn(1, 50, 3, generator=g), torch.randn(1, 50, 3, generator=g)
    torch.testing.assert_close(dws_fuse(a, a, 3.0), a)                 # agreeing branches are unchanged
    f = dws_fuse(a, b, 1.0)
    # The fused point lies on the segment, at least half-way towards the prior's point.
    along = ((f - b) * (a - b)).sum(-1) / (a - b).pow(2).sum(-1)
    assert bool((along >= 0.5 - 1e-6).all() and (along <= 1 + 1e-6).all())
    with pytest.raises(ValueError):
        dws_weights(a, b[:, :10], 1.0)


def test_reference_windows_on_full_ddpm_grid_are_bdm_s_windows():
    """BDM's fusion script (which the reference calls) runs milestone m's window over the scheduler's
    timesteps[1000 - m : 1000 - m + 16] of the grid 999..0, i.e. the timesteps m - 1 down to m - 16."""
    s = DDPMScheduler()
    s.set_timesteps(1000)
    wins = DWS.reference().windows(s.timesteps, 1000)
    assert wins == [FusionWindow(64, 16), FusionWindow(128, 16), FusionWindow(872, 16), FusionWindow(936, 16),
                    FusionWindow(968, 16)]
    grid = [int(t) for t in s.timesteps]
    for w, m in zip(wins, (936, 872, 128, 64, 32)):
        assert grid[w.start:w.start + w.length] == grid[1000 - m:1000 - m + 16] == list(range(m - 1, m - 17, -1))
    assert DWS.reference().prior_steps(s.timesteps, 1000) == 80


def test_paper_windows_cover_the_whole_grid():
    s = DDPMScheduler()
    s.set_timesteps(1000)
    wins = DWS.paper().windows(s.timesteps, 1000)
    assert wins[0] == FusionWindow(0, 32) and wins[-1] == FusionWindow(992, 8)
    assert sum(w.length for w in wins) == 1000 and len(wins) == 32


def test_windows_mapped_onto_ddim_grid():
    s = DDIMScheduler()
    s.set_timesteps(50)                    # trailing: 999, 979, ..., 19 (stride 20)
    wins = DWS.reference().windows(s.timesteps, 1000)
    # 16 training steps -> round(16 * 50 / 1000) = 1 grid step; each milestone starts at the first grid
    # timestep below it: 936 -> 919 (index 4), 872 -> 859 (7), 128 -> 119 (44), 64 -> 59 (47), 32 -> 19 (49).
    assert wins == [FusionWindow(4, 1), FusionWindow(7, 1), FusionWindow(44, 1), FusionWindow(47, 1),
                    FusionWindow(49, 1)]
    # Overlapping windows are pushed back, windows past the grid are dropped.
    custom = DWS("reference", (1000, 990, 5), 100, 32, 1.0)
    s.set_timesteps(10)                    # 999, 899, ..., 99 ; window = 1 grid step; 990 -> 899
    assert custom.windows(s.timesteps, 1000) == [FusionWindow(0, 1), FusionWindow(1, 1)]
    cfg = SampleConfig(dws_schedule="paper", dws_every=100, dws_delta=2.0)
    d = DWS.from_config(cfg)
    assert d.schedule == "paper" and d.delta == 2.0
    assert d.windows(s.timesteps, 1000) == [FusionWindow(i, 1) for i in range(10)]


def test_dws_in_loop_matches_hand_rolled_trajectory_and_counts_nfe():
    s = DDIMScheduler(eta=0.0)
    s.set_timesteps(20)
    recon, prior = Const(0.1), Const(-0.3)
    dws = DWS("reference", (700, 100), 100, 32, 1.0)     # window = 2 grid steps
    xT = torch.randn(2, 16, 3, generator=torch.Generator().manual_seed(0))
    res = sample(recon, s, None, 16, prior=prior, fusion=dws, x_T=xT)
    wins = dws.windows(s.timesteps, 1000)
    assert [w.length for w in wins] == [2, 2]
    assert res.nfe == 20 + 4 and recon.calls == 20 and prior.calls == 4
    # Hand-rolled reference of the same schedule.
    def fuse(xg, xr):
        w = torch.sigmoid((xg - xr).pow(2).sum(-1, keepdim=True))
        return w * xg + (1 - w) * xr

    x = hand_rolled(s, xT.clone(), wins, 0.1, -0.3, fuse)
    torch.testing.assert_close(res.points, x)
    without = sample(recon, s, None, 16, x_T=xT)
    assert without.nfe == 20 and not torch.allclose(without.points, res.points)
    with pytest.raises(ValueError):
        sample(recon, s, None, 16, prior=prior, x_T=xT)
