"""Selective scan: the chunked parallel scan against its sequential reference (float64, forward and all
gradients), a hand-computed recurrence, the fused kernel when available."""

from __future__ import annotations

import math

import pytest
import torch

from pdmcli.errors import ConfigError
from pdmcli.models import selective_scan as ss
from pdmcli.models.selective_scan import (scan_states, selective_scan, selective_scan_parallel,
                                          selective_scan_ref)

NAMES = ("u", "delta", "A", "B", "C", "D", "z", "delta_bias")


def _inputs(batch=2, channels=5, length=37, states=4, *, a_scale=5.0, dtype=torch.float64, seed=0,
            with_d=True, with_z=True, with_bias=True, device="cpu"):
    g = torch.Generator().manual_seed(seed)

    def rnd(*shape):
        return torch.randn(*shape, generator=g, dtype=dtype).to(device).requires_grad_()

    A = (-torch.rand(channels, states, generator=g, dtype=dtype) * a_scale - 0.1).to(device).requires_grad_()
    return {"u": rnd(batch, channels, length), "delta": rnd(batch, channels, length), "A": A,
            "B": rnd(batch, states, length), "C": rnd(batch, states, length),
            "D": rnd(channels) if with_d else None, "z": rnd(batch, channels, length) if with_z else None,
            "delta_bias": rnd(channels) if with_bias else None}


def _grads(fn, inputs, softplus, seed=1):
    y = fn(*(inputs[k] for k in NAMES), delta_softplus=softplus)
    g = torch.randn(y.shape, generator=torch.Generator().manual_seed(seed), dtype=y.dtype).to(y.device)
    wrt = [inputs[k] for k in NAMES if inputs[k] is not None]
    return y, torch.autograd.grad(y, wrt, g)


def _assert_parallel_matches_reference(inputs, softplus, *, atol_y=1e-8, atol_g=1e-8):
    """The parallel scan's y and every gradient against the sequential reference's (float64 inputs)."""
    y_par, g_par = _grads(selective_scan_parallel, inputs, softplus)
    y_ref, g_ref = _grads(selective_scan_ref, inputs, softplus)
    torch.testing.assert_close(y_par, y_ref, rtol=0, atol=atol_y)
    for a, b in zip(g_par, g_ref):
        torch.testing.assert_close(a, b, rtol=0, atol=atol_g)


@pytest.mark.parametrize("softplus", [True, False])
@pytest.mark.parametrize("options", [dict(), dict(with_d=False, with_z=False, with_bias=False),
                                     dict(length=1), dict(states=1, channels=1)])
def test_parallel_equals_reference_float64(softplus, options):
    inputs = _inputs(**options)
    if not softplus:  # keep delta + delta_bias positive, as a step size is
        with torch.no_grad():
            inputs["delta"].abs_()
            if inputs["delta_bias"] is not None:
                inputs["delta_bias"].abs_()
    y_par, g_par = _grads(selective_scan_parallel, inputs, softplus)
    y_ref, g_ref = _grads(selective_scan_ref, inputs, softplus)
    assert y_par.dtype == torch.float64
    torch.testing.assert_close(y_par, y_ref, rtol=0, atol=1e-8)
    for a, b in zip(g_par, g_ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-8)


def test_parallel_equals_reference_with_large_decays_and_many_blocks(monkeypatch):
    """Decays so strong that one unchunked cumsum would overflow float64 (exp(sum |delta A|) = inf): the scan
    must cut the sequence into chunks (and pad the last one) and still agree; tiny blocks exercise the
    (batch, channel) tiling as well."""
    inputs = _inputs(batch=3, channels=6, length=53, states=3, a_scale=60.0)
    with torch.no_grad():
        inputs["delta"].abs_().add_(0.5)
        inputs["delta_bias"].abs_()
    total = float((inputs["delta"].abs().amax() * inputs["A"].abs().amax()).detach()) * 53
    assert total > 710 and total > ss._EXP_LIMIT[torch.float64]   # exp(710) overflows float64
    step = (inputs["delta"] + inputs["delta_bias"][:, None]).detach()
    assert ss._chunk_length(step, inputs["A"].detach(), ss._EXP_LIMIT[torch.float64]) < 16
    monkeypatch.setitem(ss._BLOCK_ELEMENTS, "cpu", 2 * 53 * 3)   # 2 channels per block
    _assert_parallel_matches_reference(inputs, False)


def test_parallel_float32_close_to_reference():
    inputs = {k: (None if v is None else v.detach().float().requires_grad_()) for k, v in _inputs(seed=3).items()}
    y_par, g_par = _grads(selective_scan_parallel, inputs, True)
    y_ref, g_ref = _grads(selective_scan_ref, inputs, True)
    assert y_par.dtype == torch.float32
    torch.testing.assert_close(y_par, y_ref, rtol=1e-4, atol=1e-4)
    for a, b in zip(g_par, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3)


def test_gradcheck_parallel():
    inputs = _inputs(batch=1, channels=2, length=6, states=2)
    wrt = tuple(inputs[k] for k in NAMES)
    assert torch.autograd.gradcheck(lambda *a: selective_scan_parallel(*a, delta_softplus=True), wrt)


def test_hand_computed_two_steps():
    """L = 2, one channel, one state: h0 = d0 B0 u0, h1 = exp(d1 A) h0 + d1 B1 u1, y = C h + D u."""
    u, d, B, C = [1.5, -2.0], [0.3, 0.7], [0.5, 2.0], [1.0, -1.5]
    A, D = -1.2, 0.25
    h0 = d[0] * B[0] * u[0]
    h1 = math.exp(d[1] * A) * h0 + d[1] * B[1] * u[1]
    expected = torch.tensor([[[C[0] * h0 + D * u[0], C[1] * h1 + D * u[1]]]], dtype=torch.float64)
    args = (torch.tensor([[u]], dtype=torch.float64), torch.tensor([[d]], dtype=torch.float64),
            torch.tensor([[A]], dtype=torch.float64), torch.tensor([[B]], dtype=torch.float64),
            torch.tensor([[C]], dtype=torch.float64), torch.tensor([D], dtype=torch.float64))
    for fn in (selective_scan_parallel, selective_scan_ref):
        torch.testing.assert_close(fn(*args), expected, rtol=0, atol=1e-12)


def test_scan_states_with_growth_matches_loop():
    """The core solver also handles growing states (A > 0) exactly."""
    g = torch.Generator().manual_seed(5)
    delta = torch.rand(2, 3, 20, generator=g, dtype=torch.float64)
    A = torch.rand(3, 4, generator=g, dtype=torch.float64)
    x = torch.randn(2, 3, 20, 4, generator=g, dtype=torch.float64)
    h = torch.zeros(2, 3, 4, dtype=torch.float64)
    expected = []
    for step in range(20):
        h = torch.exp(delta[:, :, step, None] * A) * h + x[:, :, step]
        expected.append(h)
    torch.testing.assert_close(scan_states(delta, A, x), torch.stack(expected, 2), rtol=1e-12, atol=1e-12)


def test_impl_dispatch_and_errors():
    inputs = {k: (None if v is None else v.detach()) for k, v in _inputs().items()}
    args = [inputs[k] for k in NAMES]
    ref = selective_scan_ref(*args, delta_softplus=True)
    for impl in ("auto", "parallel", "sequential"):
        torch.testing.assert_close(selective_scan(*args, delta_softplus=True, impl=impl), ref, rtol=0, atol=1e-10)
    with pytest.raises(ConfigError, match="scan_impl"):
        selective_scan(*args, impl="fused")       # CPU tensors: no fused kernel
    with pytest.raises(ValueError, match="impl"):
        selective_scan(*args, impl="magic")
    with pytest.raises(ValueError, match="B must be"):
        selective_scan(args[0], args[1], args[2], args[3][:, :, :-1], args[4])
    with pytest.raises(ValueError, match="A must be"):
        selective_scan(args[0], args[1], args[2][:-1], args[3], args[4])


@pytest.mark.cuda
def test_fused_kernel_agrees_with_reference():
    pytest.importorskip("mamba_ssm")
    if not torch.cuda.is_available():
        pytest.skip("the fused kernel needs CUDA")
    inputs = {k: (None if v is None else v.detach().float().cuda().requires_grad_())
              for k, v in _inputs(batch=2, channels=8, length=64, states=4).items()}
    y_fused, g_fused = _grads(ss.selective_scan_fused, inputs, True)
    y_ref, g_ref = _grads(selective_scan_ref, inputs, True)
    torch.testing.assert_close(y_fused, y_ref, rtol=1e-3, atol=1e-3)
    for a, b in zip(g_fused, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-2, atol=1e-2)


@pytest.mark.parametrize("form", ["doubling", "chunked"])
def test_sync_free_forms_equal_reference_float64(form, monkeypatch):
    """The two fixed-shape forms of the accelerator path (forced here) against the sequential reference, with
    decays strong enough that one unchunked cumsum would overflow (neither form exponentiates a sum)."""
    from pdmcli.ops.sync import forced

    if form == "chunked":
        monkeypatch.setattr(ss, "_DOUBLING_ELEMENTS", 0)
    inputs = _inputs(batch=2, channels=4, length=45, states=3, a_scale=60.0)
    with torch.no_grad():
        inputs["delta"].abs_().add_(0.5)
    with forced():
        _assert_parallel_matches_reference(inputs, True, atol_y=1e-9)


def test_doubling_scan_by_hand():
    """h = [x0, a1 x0 + x1, a2 (a1 x0 + x1) + x2, ...] for three steps, one channel, one state."""
    a = torch.tensor([0.5, 0.25, 0.125], dtype=torch.float64).view(1, 1, 3, 1)
    x = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64).view(1, 1, 3, 1)
    h1 = 0.25 * 1.0 + 2.0
    expected = torch.tensor([1.0, h1, 0.125 * h1 + 3.0], dtype=torch.float64).view(1, 1, 3, 1)
    torch.testing.assert_close(ss._doubling_scan(a, x), expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(ss._chunked_recurrence(a, x), expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("sync_free", [False, True])
def test_grouped_b_and_c_equal_one_scan_per_group(sync_free, monkeypatch):
    """B, C (B, G, N, L): channel d reads group d // (D / G), exactly as G separate scans; also with the
    (batch, channel) tiling in blocks of whole groups."""
    from pdmcli.ops.sync import forced

    g = torch.Generator().manual_seed(4)
    batch, per_group, length, states, groups = 2, 3, 19, 4, 2
    D = groups * per_group
    rnd = lambda *shape: torch.randn(*shape, generator=g, dtype=torch.float64).requires_grad_()  # noqa: E731
    u, delta, z = rnd(batch, D, length), rnd(batch, D, length), rnd(batch, D, length)
    A = (-torch.rand(D, states, generator=g, dtype=torch.float64) * 5).requires_grad_()
    B, C, Dv, bias = rnd(batch, groups, states, length), rnd(batch, groups, states, length), rnd(D), rnd(D)
    wrt = [u, delta, A, B, C, Dv, z, bias]
    monkeypatch.setitem(ss._BLOCK_ELEMENTS, "cpu", per_group * length * states)     # one group per block
    with forced(sync_free):
        y = selective_scan_parallel(u, delta, A, B, C, Dv, z, bias, True)
        grads = torch.autograd.grad(y.square().sum(), wrt)
    parts = [slice(k * per_group, (k + 1) * per_group) for k in range(groups)]
    y_sep = torch.cat([selective_scan_ref(u[:, p], delta[:, p], A[p], B[:, k], C[:, k], Dv[p], z[:, p], bias[p], True)
                       for k, p in enumerate(parts)], dim=1)
    grads_sep = torch.autograd.grad(y_sep.square().sum(), wrt)
    torch.testing.assert_close(y, y_sep, rtol=0, atol=1e-10)
    for a, b in zip(grads, grads_sep):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="grouped"):
        selective_scan(u, delta, A, B[:, :, :, :-1], C)


@pytest.mark.parametrize("sync_free", [False, True])
def test_bf16_autocast_does_not_reach_the_scan(sync_free):
    """Under CPU bf16 autocast the scan's products and sums stay float32: the same y as without autocast
    (before, the einsum contraction ran in bf16: 2e-3 relative)."""
    from pdmcli.ops.sync import forced

    inputs = {k: (None if v is None else v.detach().float()) for k, v in _inputs(channels=16, length=64).items()}
    args = [inputs[k] for k in NAMES]
    with forced(sync_free):
        plain = selective_scan_parallel(*args, delta_softplus=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            auto = selective_scan_parallel(*args, delta_softplus=True)
    assert auto.dtype == torch.float32
    torch.testing.assert_close(auto, plain, rtol=0, atol=0)


def test_fused_unavailable_reason_tells_not_installed_from_a_broken_import(monkeypatch):
    import importlib.util
    import sys
    import types

    ss.fused_scan_unavailable_reason.cache_clear()
    try:
        monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
        assert "not installed" in ss.fused_scan_unavailable_reason()
        ss.fused_scan_unavailable_reason.cache_clear()
        broken = types.ModuleType("mamba_ssm")
        monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: object())
        monkeypatch.setitem(sys.modules, "mamba_ssm", broken)
        monkeypatch.setitem(sys.modules, "mamba_ssm.ops", None)        # importing it raises ImportError
        reason = ss.fused_scan_unavailable_reason()
        assert reason.startswith("mamba_ssm is installed but does not import: ")
    finally:
        ss.fused_scan_unavailable_reason.cache_clear()
