"""DDSM's ``reverse`` switch: the reference code's flip against a hand-written twin, what it is and is not, and
the former ``channel`` name."""

import pytest
import torch
import torch.nn.functional as F

from pdmcli.errors import ConfigError
from pdmcli.models.config import ModelConfig
from pdmcli.models.ddsm import DDSM
from pdmcli.models.selective_scan import selective_scan_ref

DIM, LENGTH = 8, 10


def _ddsm(reverse: str, seed: int = 0) -> DDSM:
    torch.manual_seed(seed)
    ddsm = DDSM(DIM, directions=2, reverse=reverse, d_state=4, expand=2, scan_impl="sequential")
    # Random, non-trivial per-channel parameters: the default init has A, D equal across channels, which
    # would hide a wrong channel order.
    with torch.no_grad():
        for p in ddsm.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return ddsm


def _ssm_twin(m, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """The reference's branch between in_proj and out_proj, written out: x, z (B, E, L) -> (B, E, L)."""
    length = x.shape[-1]
    x = F.silu(F.conv1d(x, m.conv1d.weight, m.conv1d.bias, padding=m.d_conv - 1, groups=m.d_inner)[..., :length])
    dt, B, C = (x.transpose(1, 2) @ m.x_proj.weight.T).split([m.dt_rank, m.d_state, m.d_state], dim=-1)
    dt = (dt @ m.dt_proj.weight.T).transpose(1, 2)
    return selective_scan_ref(x, dt, -torch.exp(m.A_log), B.transpose(1, 2), C.transpose(1, 2), m.D, z,
                              delta_bias=m.dt_proj.bias, delta_softplus=True)


def _reference_twin(ddsm: DDSM, h: torch.Tensor) -> torch.Tensor:
    """The reference's Mamba (bimamba v4) forward: xz = in_proj(h); out = out_proj(ssm(x, z) +
    flip(ssm_b(flip(xz)))), with the swap written out: the backward branch's input is the reversed gate."""
    fwd, bwd = ddsm.forward_branch, ddsm.backward_branch
    E = fwd.d_inner
    xz = (h @ fwd.in_proj.weight.T).transpose(1, 2)          # (B, 2E, L)
    x, z = xz[:, :E], xz[:, E:]
    x_b, z_b = z.flip(1), x.flip(1)                           # = xz.flip(1).chunk(2, dim=1)
    y = _ssm_twin(fwd, x, z) + _ssm_twin(bwd, x_b, z_b).flip(1)
    return h + y.transpose(1, 2) @ fwd.out_proj.weight.T


def test_reference_flip_equals_hand_written_twin():
    ddsm = _ddsm("reference")
    h = torch.randn(2, LENGTH, DIM, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(ddsm(h), _reference_twin(ddsm, h), rtol=1e-5, atol=1e-6)
    # And not the other assignment (eta scanning u with gate z, i.e. no swap): the twin is sensitive to it.
    with torch.no_grad():
        fwd, bwd = ddsm.forward_branch, ddsm.backward_branch
        xz = fwd.project_in(h)
        x, z = xz.chunk(2, dim=1)
        unswapped = h + fwd.out_proj((fwd.ssm(x, z) + bwd.ssm(x.flip(1), z.flip(1)).flip(1)).transpose(1, 2))
    assert (ddsm(h) - unswapped).abs().max() > 1e-3


def test_reference_flip_shares_the_projections():
    ref, seq = _ddsm("reference"), _ddsm("sequence")
    fwd = ref.forward_branch
    assert ref.backward_branch.in_proj is None and ref.backward_branch.out_proj is None
    n = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert n(seq) - n(ref) == fwd.in_proj.weight.numel() + fwd.out_proj.weight.numel()


def test_reference_flip_still_scans_forward():
    """The reference's eta is a causal scan like zeta (it flips channels, not tokens): changing the last token
    leaves every earlier output unchanged, unlike reverse='sequence'."""
    h = torch.randn(1, LENGTH, DIM, generator=torch.Generator().manual_seed(2))
    h2 = h.clone()
    h2[:, -1] += 1.0
    with torch.no_grad():
        for reverse, earlier_changes in (("reference", False), ("sequence", True)):
            ddsm = _ddsm(reverse)
            change = (ddsm(h) - ddsm(h2))[:, :-1].abs().max()
            assert (change > 1e-6) == earlier_changes, reverse


def test_channel_input_is_a_reparameterised_forward_scan_and_reference_is_not():
    """'channel-input' flips the input channels before eta's own in_proj: permuting that in_proj's columns
    gives the same output without any flip (the weights absorb it). In the reference, eta has no in_proj of
    its own: its input is zeta's gate projection, so zeta's in_proj drives eta too (gradient flows into it from
    eta's path), which no independent forward branch reproduces."""
    h = torch.randn(2, LENGTH, DIM, generator=torch.Generator().manual_seed(3))
    ddsm = _ddsm("channel-input")
    with torch.no_grad():
        flipped = ddsm.backward_output(h)
        ddsm.backward_branch.in_proj.weight.copy_(ddsm.backward_branch.in_proj.weight.flip(1))
        torch.testing.assert_close(ddsm.backward_branch(h), flipped, rtol=1e-5, atol=1e-6)

    # Gradient of eta's contribution w.r.t. zeta's in_proj: zero for channel-input, non-zero for reference.
    for reverse, coupled in (("channel-input", False), ("reference", True)):
        ddsm = _ddsm(reverse)
        fwd = ddsm.forward_branch
        if reverse == "reference":
            eta_part = ddsm(h) - h - fwd(h)                   # what eta adds, through the shared projections
        else:
            eta_part = ddsm.backward_output(h)
        (grad,) = torch.autograd.grad(eta_part.square().sum(), fwd.in_proj.weight, allow_unused=True)
        assert (grad is not None and grad.abs().max() > 1e-6) == coupled, reverse


def test_unknown_reverse_names_are_refused():
    """"channel" (the input-channel flip's name before 0.1.0) is not an alias: it is refused like any other."""
    with pytest.raises(ConfigError, match="reverse"):
        ModelConfig(preset="custom", dim=32, depth=2, reverse="channel")
    with pytest.raises(ConfigError, match="mixer: mamba"):
        ModelConfig(preset="custom", dim=32, depth=2, reverse="reference", mixer="attention")
    with pytest.raises(ValueError, match="reverse"):
        DDSM(DIM, reverse="channel")


@pytest.mark.parametrize("reverse", ["sequence", "reference"])
def test_paired_branches_on_the_accelerator_path_equal_two_calls(reverse):
    """On the accelerator path DDSM's two Mamba branches run as one (mamba.paired_forward / paired_ssm): the
    output and every gradient equal the two separate calls of the CPU path up to float rounding."""
    from pdmcli.ops.sync import forced

    torch.manual_seed(0)
    ddsm = DDSM(24, reverse=reverse, d_state=4)
    x = torch.randn(3, 17, 24, generator=torch.Generator().manual_seed(1), requires_grad=True)
    runs = []
    for sync_free in (False, True):
        with forced(sync_free):
            y = ddsm(x)
            runs.append((y, torch.autograd.grad(y.square().sum(), [x, *ddsm.parameters()])))
    (y0, g0), (y1, g1) = runs
    torch.testing.assert_close(y1, y0, rtol=1e-5, atol=1e-6)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
