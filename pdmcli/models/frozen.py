"""Weights held fixed for a while (a sampling call): tensors derived from parameters alone computed once.

Some layers build tensors from their parameters on every call: the paired Mamba branches
(:func:`pdmcli.models.mamba.paired_ssm`) concatenate two branches' weights, ``A = -exp(A_log)`` is
exponentiated. Each costs a kernel launch per call, and a sampler makes about a thousand calls with the same
weights. Inside :func:`frozen_weights` (the sampler's loop, :func:`pdmcli.diffusion.sampling.sample`)
:func:`derived` computes such a tensor once per (module, name) and returns it again on later calls; outside it
(training, or any call that may follow a weight update) it computes it every time.

The cache lives only as long as the ``with`` block, so a tensor can never outlive the weights it was derived
from: inside the block the weights must not change (the sampler runs the models in eval mode, under no_grad).
Not thread-safe (one cache per process), like :func:`pdmcli.ops.sync.forced`.
"""

from __future__ import annotations

import contextlib
from typing import Any, Callable, Iterator

import torch

__all__ = ["derived", "frozen_weights"]

_CACHE: dict[tuple[int, str], Any] | None = None


@contextlib.contextmanager
def frozen_weights() -> Iterator[None]:
    """Within the block, :func:`derived` keeps what it computes (autograd must be off: nothing derived
    inside may need a gradient). Nested blocks share the outer cache."""
    global _CACHE
    if _CACHE is not None:
        yield
        return
    _CACHE = {}
    try:
        yield
    finally:
        _CACHE = None


def derived(owner: torch.nn.Module, name: str, compute: Callable[[], Any]) -> Any:
    """``compute()``, computed once per (owner, name) inside :func:`frozen_weights` while autograd is off,
    else every call. ``owner`` is the module whose parameters ``compute`` reads (it is kept alive by the
    cache, so its ``id`` cannot be reused within the block)."""
    if _CACHE is None or torch.is_grad_enabled():
        return compute()
    key = (id(owner), name)
    hit = _CACHE.get(key)
    if hit is None or hit[0] is not owner:
        hit = _CACHE[key] = (owner, compute())
    return hit[1]


def mlp_rows(layers: torch.nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``layers(x)`` for a Sequential of ``nn.Linear`` layers and element-wise activations, x (..., C_in) ->
    (..., C_out), computed on the (rows, C) matrix as F.linear computes each layer (``addmm`` with the
    transposed weight: the same numbers), without a reshape around every layer and with the transposes
    :func:`derived` (once per sampling call): 2 + one op per layer instead of four."""
    lead = x.shape[:-1]
    h = x.reshape(-1, x.shape[-1])
    for layer in layers:
        if isinstance(layer, torch.nn.Linear):
            weight_t = derived(layer, "weight_t", layer.weight.t)
            h = torch.addmm(layer.bias, h, weight_t) if layer.bias is not None else h @ weight_t
        else:
            h = layer(h)
    return h.view(*lead, h.shape[-1])
