"""The selective scan of Mamba (S6), three ways: a fast pure-PyTorch scan, its sequential reference twin, and
the fused CUDA kernel of ``mamba_ssm`` when installed.

For every batch b, channel d and state n the scan runs the discretised linear recurrence (paper eq. 2-3)::

    delta  = softplus(delta + delta_bias)             (each optional)
    A_bar  = exp(delta_l * A)                          zero-order hold for A
    B_bar  = delta_l * B_l                             Mamba's simplification of ZOH for B: the exact
                                                       (delta A)^-1 (exp(delta A) - I) delta B to first order
    h_l    = A_bar_l * h_{l-1} + B_bar_l * u_l,  h_{-1} = 0
    y_l    = sum_n C_l[n] h_l[n] + D * u_l
    y_l    = y_l * silu(z_l)                           (when z is given)

with shapes ``u, delta, z: (B, D, L)``, ``A: (D, N)``, ``B, C: (B, N, L)``, ``D, delta_bias: (D,)`` exactly as
``mamba_ssm.ops.selective_scan_interface.selective_scan_fn`` (D and delta_bias may also come as (D, 1)
columns, as they broadcast). As there, B and C may also be grouped,
``(B, G, N, L)`` with G dividing D: channel d reads group ``d // (D / G)``. Two Mamba branches then run as one
scan over their concatenated channels (:func:`pdmcli.models.mamba.paired_ssm`).

The fast path (:func:`selective_scan_parallel`) solves the recurrence with chunked cumulative sums: inside a
chunk, with ``S_l = sum_{k<=l} a_k`` (``a = delta * A``), ``h_l = exp(S_l) * sum_{k<=l} exp(-S_k) x_k``, so a
chunk is a handful of element-wise ops and two ``cumsum`` calls; the state is carried across chunks by a short
loop over chunks. The chunk length is chosen from the data so that ``|S|`` stays under a per-dtype bound
(exp of it cannot overflow), which makes the formulation exact up to rounding: no clamping, no approximation.
Its backward is written by hand (the adjoint recurrence is the same scan run backwards) and recomputes the
states instead of storing them, so the memory of a layer is that of its inputs, as in the fused kernel.

Choosing the chunk length from the data reads a number back from the device. On CUDA (any non-CPU device,
:func:`pdmcli.ops.sync.avoid_syncs`) the states come instead from forms with fixed shapes and no exponentiated
sums (:func:`_scan_states_sync_free`), so a training step queues its kernels without waiting: a doubling scan
(log2 L steps over the whole tensor, few kernel launches: small tensors, where launches dominate, e.g.
sampling at batch 1) or a chunked recurrence (2 sqrt(L) short steps, fewer passes over memory: large tensors,
e.g. training batches).

The scan computes in float32 (float64 stays float64) whatever autocast says: its products and sums run with
autocast disabled, so a bf16 training step does not round the states or their contraction with C.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import warnings
from typing import Literal

import torch
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

from pdmcli.errors import ConfigError
from pdmcli.ops.sync import avoid_syncs

ScanImpl = Literal["auto", "parallel", "sequential", "fused"]

# |sum of log-decays| allowed inside one chunk: exp(limit) times a state must stay finite and far from
# overflow (float32 overflows at exp(88.7), float64 at exp(709)).
_EXP_LIMIT = {torch.float32: 60.0, torch.float64: 600.0}


# ---------------------------------------------------------------------------------------------- public API
def selective_scan(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
                   D: torch.Tensor | None = None, z: torch.Tensor | None = None,
                   delta_bias: torch.Tensor | None = None, delta_softplus: bool = False, *,
                   impl: ScanImpl = "auto") -> torch.Tensor:
    """Selective scan; returns ``y: (B, D, L)`` in ``u``'s dtype.

    impl: ``"parallel"`` (chunked pure-PyTorch scan), ``"sequential"`` (:func:`selective_scan_ref`),
    ``"fused"`` (mamba_ssm's CUDA kernel; a ConfigError when it is not installed or the tensors are not on
    CUDA) or ``"auto"`` (fused when available for these tensors, else parallel).
    """
    if impl == "auto":
        impl = "fused" if fused_scan_available(u) else "parallel"
    if impl == "parallel":
        return selective_scan_parallel(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    if impl == "sequential":
        return selective_scan_ref(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    if impl == "fused":
        return selective_scan_fused(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    raise ValueError(f"selective_scan: impl must be auto, parallel, sequential or fused, got {impl!r}")


def selective_scan_parallel(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor,
                            C: torch.Tensor, D: torch.Tensor | None = None, z: torch.Tensor | None = None,
                            delta_bias: torch.Tensor | None = None, delta_softplus: bool = False) -> torch.Tensor:
    """Chunked-cumsum selective scan (see the module docstring). Same arguments and result as
    :func:`selective_scan_ref`; differentiable in all tensor inputs."""
    _check_inputs(u, delta, A, B, C, D, z, delta_bias)
    out_dtype = u.dtype
    with torch.autocast(u.device.type, enabled=False):      # fp32 inside, whatever the caller's autocast
        u, delta, A, B, C, D, z, delta_bias = _upcast(u, delta, A, B, C, D, z, delta_bias)
        delta = _discretisation_step(delta, delta_bias, delta_softplus)
        y = _ChunkedScan.apply(u, delta, A, B, C)
        return _finish(y, u, D, z).to(out_dtype)


def selective_scan_ref(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
                       D: torch.Tensor | None = None, z: torch.Tensor | None = None,
                       delta_bias: torch.Tensor | None = None, delta_softplus: bool = False) -> torch.Tensor:
    """Sequential reference: the recurrence of the module docstring, one step at a time, differentiated by
    autograd. ``u, delta, z: (B, D, L)``, ``A: (D, N)``, ``B, C: (B, N, L)``, ``D, delta_bias: (D,)`` ->
    ``y: (B, D, L)``."""
    _check_inputs(u, delta, A, B, C, D, z, delta_bias)
    out_dtype = u.dtype
    u, delta, A, B, C, D, z, delta_bias = _upcast(u, delta, A, B, C, D, z, delta_bias)
    delta = _discretisation_step(delta, delta_bias, delta_softplus)
    batch, channels, length = u.shape
    h = u.new_zeros(batch, channels, A.shape[1])
    B, C = _per_channel(B, channels), _per_channel(C, channels)   # (B, 1 or D, N, L)
    ys = []
    for step in range(length):
        d_l = delta[:, :, step, None]                          # (B, D, 1)
        A_bar = torch.exp(d_l * A)                             # (B, D, N)  ZOH
        B_bar = d_l * B[..., step]                             # (B, D, N)  Euler/first-order ZOH for B
        h = A_bar * h + B_bar * u[:, :, step, None]
        ys.append((h * C[..., step]).sum(-1))                  # (B, D)
    y = torch.stack(ys, dim=-1)
    return _finish(y, u, D, z).to(out_dtype)


def _per_channel(M: torch.Tensor, channels: int) -> torch.Tensor:
    """B or C as (B, 1, N, L) (shared by all channels) or, grouped (B, G, N, L), as (B, D, N, L)."""
    if M.ndim == 3:
        return M[:, None]
    batch, groups = M.shape[:2]
    return M[:, :, None].expand(batch, groups, channels // groups, *M.shape[2:]).reshape(batch, channels,
                                                                                           *M.shape[2:])


def fused_scan_available(u: torch.Tensor) -> bool:
    """True when mamba_ssm's fused kernel can run on ``u`` (installed, importable and ``u`` on CUDA).

    ``impl="auto"`` on CUDA with a mamba_ssm that is installed but fails to import (e.g. an extension built
    for another torch) warns once with the import error, then uses the pure scan."""
    if not u.is_cuda:
        return False
    reason = fused_scan_unavailable_reason()
    if reason is not None and not reason.startswith(_NOT_INSTALLED):
        _warn_broken_fused_once(reason)
    return reason is None


_NOT_INSTALLED = "mamba_ssm is not installed"


@functools.lru_cache(maxsize=1)
def fused_scan_unavailable_reason() -> str | None:
    """Why mamba_ssm's fused scan cannot be imported in this process (None when it can): "not installed", or
    the import error's text for an installed package that fails (an ABI mismatch, a missing CUDA library).
    Tried once per process (a failed import is not cached by Python, and ``auto`` asks at every scan)."""

    try:
        if importlib.util.find_spec("mamba_ssm") is None:
            return f"{_NOT_INSTALLED} (pip install 'pdm-recon[fast]')"
    except (ImportError, ValueError) as err:
        return f"mamba_ssm cannot be located: {type(err).__name__}: {err}"
    try:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn  # noqa: F401
    except Exception as err:  # ImportError, or a broken CUDA extension raising at import
        first = str(err).splitlines()[0] if str(err) else ""
        return f"mamba_ssm is installed but does not import: {type(err).__name__}: {first}"
    return None


@functools.lru_cache(maxsize=1)
def _warn_broken_fused_once(reason: str) -> None:
    warnings.warn(f"{reason}; using the pure-PyTorch selective scan", RuntimeWarning, stacklevel=3)


def _mamba_ssm_importable() -> bool:
    """Whether mamba_ssm's scan imports (see :func:`fused_scan_unavailable_reason`)."""
    return fused_scan_unavailable_reason() is None


def selective_scan_fused(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
                         D: torch.Tensor | None = None, z: torch.Tensor | None = None,
                         delta_bias: torch.Tensor | None = None, delta_softplus: bool = False) -> torch.Tensor:
    """mamba_ssm's fused CUDA selective scan (same arguments and result as :func:`selective_scan_ref`)."""
    if not fused_scan_available(u):
        raise ConfigError("model.scan_impl: 'fused' needs the mamba_ssm package and CUDA tensors; install "
                          "pdm-recon[fast] on a CUDA machine or set scan_impl: auto")
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn

    _check_inputs(u, delta, A, B, C, D, z, delta_bias)
    as_f32 = (lambda t: None if t is None else t.float().reshape(-1))
    return selective_scan_fn(u.contiguous(), delta.contiguous(), A.float().contiguous(), B.contiguous(),
                             C.contiguous(), as_f32(D), None if z is None else z.contiguous(), as_f32(delta_bias),
                             delta_softplus)


# ---------------------------------------------------------------------------------------------- the scan core
def scan_states(delta: torch.Tensor, A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Solve ``h_l = exp(delta_l * A) * h_{l-1} + x_l`` with ``h_{-1} = 0``.

    delta: (B, D, L); A: (D, N); x: (B, D, L, N) -> h: (B, D, L, N).

    Chunked cumulative sums: inside a chunk the log-decay from the chunk start is ``A * cumsum(delta)`` (the
    cumsum runs on the small (B, D, L) tensor), ``h = decay * cumsum(x / decay)``, and a short loop over
    chunks carries the state. The chunk length (:func:`_chunk_length`) keeps every exponent within the
    dtype's bound, so nothing can overflow and the result is exact up to rounding (large decays shrink the
    chunks, down to T = 1, the plain sequential loop).
    """
    batch, channels, length, states = x.shape
    limit = _EXP_LIMIT.get(x.dtype)
    if limit is None:
        raise ValueError(f"scan_states: float32 or float64 tensors expected, got {x.dtype}")
    if avoid_syncs(x.device):
        return _scan_states_sync_free(delta, A, x)
    chunk = _chunk_length(delta, A, limit)
    num_chunks = -(-length // chunk)
    pad = num_chunks * chunk - length
    if pad:
        delta = F.pad(delta, (0, pad))
        x = F.pad(x, (0, 0, 0, pad))
    elapsed = torch.cumsum(delta.reshape(batch, channels, num_chunks, chunk), dim=-1)   # (B, D, c, T)
    decay = torch.exp(elapsed[..., None] * A[:, None, None, :])   # prod of A_bar since the chunk start
    x = x.reshape(batch, channels, num_chunks, chunk, states)
    h = decay * torch.cumsum(x / decay, dim=3)                     # chunk-local states (zero at chunk start)
    if num_chunks > 1:
        h = _carry_across_chunks(h, decay)
    h = h.reshape(batch, channels, num_chunks * chunk, states)
    return h[:, :, :length] if pad else h


def _scan_states_sync_free(delta: torch.Tensor, A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """:func:`scan_states` without reading anything back from the device (the CUDA path).

    The cumsum form needs a chunk length sized from the data (:func:`_chunk_length`, a host sync); the two
    forms here have fixed shapes and never exponentiate a sum, only multiply decays exp(delta A) <= 1 (for
    A <= 0), so nothing can overflow whatever delta is: exact up to rounding. Tensors of at most
    :data:`_DOUBLING_ELEMENTS` elements take :func:`_doubling_scan` (log2 L steps, ~4 ops each: few kernel
    launches where launches cost more than the arithmetic), larger ones :func:`_chunked_recurrence` (about
    2 sqrt(L) steps on slices, fewer passes over memory). Non-finite inputs are not checked (that would be a
    sync); they propagate.
    """
    decay = torch.exp(delta[..., None] * A[:, None, :])                # (B, D, L, N): A_bar per step
    if x.numel() <= _DOUBLING_ELEMENTS:
        return _doubling_scan(decay, x)
    return _chunked_recurrence(decay, x)


#: Largest (B, D, L, N) state tensor solved by the doubling scan on the sync-free path: PDM-B's one sampled
#: cloud (1 x 768 x 128 x 16 = 1.6 M) is; a training batch of 16 (25 M) takes the chunked recurrence, whose
#: memory traffic is about log2(L) / 3 times smaller.
_DOUBLING_ELEMENTS = 1 << 22


def _doubling_scan(decay: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """h_l = decay_l h_{l-1} + x_l (h_{-1} = 0) along dim 2 of (B, D, L, N) tensors by recursive doubling
    (Hillis-Steele): after the step of shift s, x_l holds the sum over the 2s inputs ending at l, each carried
    by the product of the decays after it, and decay_l the product of those 2s decays. ``F.pad`` with a
    negative right pad shifts by s in one op (zeros in front for x, ones for the decays)."""
    length = x.shape[2]
    shift = 1
    while shift < length:
        x = torch.addcmul(x, decay, F.pad(x, (0, 0, shift, -shift)))
        if 2 * shift < length:                                          # the last step needs no decays
            decay = decay * F.pad(decay, (0, 0, shift, -shift), value=1.0)
        shift *= 2
    return x


def _chunked_recurrence(decay: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """h_l = decay_l h_{l-1} + x_l along dim 2 of (B, D, L, N) tensors with a fixed chunk length
    T = ceil(sqrt(L)): the plain recurrence runs for T steps on all chunks at once, then the state is carried
    across the ~sqrt(L) chunks with the cumulative product of the decays."""
    batch, channels, length, states = x.shape
    chunk = max(1, math.isqrt(length - 1) + 1) if length > 1 else 1   # ceil(sqrt(L))
    num_chunks = -(-length // chunk)
    pad = num_chunks * chunk - length
    if pad:
        decay = F.pad(decay, (0, 0, 0, pad), value=1.0)
        x = F.pad(x, (0, 0, 0, pad))
    decay = decay.reshape(batch, channels, num_chunks, chunk, states)
    xs, ds = x.reshape(batch, channels, num_chunks, chunk, states).unbind(3), decay.unbind(3)
    hs = [xs[0]]
    for t in range(1, chunk):                                           # all chunks at once
        hs.append(torch.addcmul(xs[t], ds[t], hs[-1]))
    h = torch.stack(hs, dim=3)
    if num_chunks > 1:
        h = _carry_across_chunks(h, torch.cumprod(decay, dim=3))      # decay from the chunk start to t
    h = h.reshape(batch, channels, num_chunks * chunk, states)
    return h[:, :, :length] if pad else h


def _carry_across_chunks(h: torch.Tensor, through: torch.Tensor) -> torch.Tensor:
    """Chunk-local states h (B, D, c, T, N), each chunk started from zero, plus the state carried in from the
    chunks before: ``through`` (B, D, c, T, N) is the decay from a chunk's start to each step. A short loop over
    the c chunks."""
    ends, end_decays = h[:, :, :, -1].unbind(2), through[:, :, :, -1].unbind(2)
    carried = [torch.zeros_like(ends[0])]                                # state entering each chunk
    for c in range(1, h.shape[2]):
        carried.append(ends[c - 1] + end_decays[c - 1] * carried[-1])   # (not addcmul: the CPU's rounding)
    return h + through * torch.stack(carried, dim=2)[:, :, :, None, :]


def _chunk_length(delta: torch.Tensor, A: torch.Tensor, limit: float) -> int:
    """The longest chunk (L itself, else a power of two) over which ``sum |delta| * max_n |A|`` stays within
    ``limit`` for every row and chunk: an upper bound of every |log-decay| inside a chunk."""
    length = delta.shape[-1]
    rate = A.detach().abs().amax(dim=1)                                               # (D,)
    # The common case first, in one reduction and one sync: the whole sequence fits in one chunk.
    whole = float((delta.detach().abs().sum(dim=-1) * rate).amax()) if delta.numel() else 0.0
    if not math.isfinite(whole):
        raise ValueError("scan_states: non-finite decay (delta * A); check the inputs for inf/nan")
    if whole <= limit:
        return length
    elapsed = F.pad(torch.cumsum(delta.detach().abs(), dim=-1) * rate[:, None], (1, 0))  # (B, D, L + 1)
    candidates = [length] + [1 << p for p in range(max(0, (length - 1).bit_length() - 1), -1, -1)
                             if (1 << p) < length]
    worst = []
    for chunk in candidates:
        starts = torch.arange(0, length, chunk, device=delta.device)
        ends = (starts + chunk).clamp_max(length)
        worst.append((elapsed[..., ends] - elapsed[..., starts]).amax() if delta.numel() else elapsed.new_zeros(()))
    worst_values = torch.stack(worst).tolist()                                       # one device sync
    if not all(map(math.isfinite, worst_values)):
        raise ValueError("scan_states: non-finite decay (delta * A); check the inputs for inf/nan")
    for chunk, value in zip(candidates, worst_values):
        if value <= limit:
            return chunk
    return 1


class _ChunkedScan(torch.autograd.Function):
    """y_l = sum_n C_l[n] h_l[n] with h from :func:`scan_states`; hand-written backward that recomputes the
    states (saves only the inputs).

    The (B, D, L, N) intermediates are produced block by block over (batch, channel): on a CPU a block that
    fits the cache makes each element-wise pass cheap (one pass over the whole tensor is memory-bound and
    several times slower); on CUDA the blocks are large, so there are few kernel launches.
    """

    @staticmethod
    def forward(ctx, u, delta, A, B, C):  # (B,D,L) (B,D,L) (D,N) (B,[G,]N,L) (B,[G,]N,L)
        ctx.save_for_backward(u, delta, A, B, C)
        blocks = _blocks(u, A.shape[1], _groups(B))
        if len(blocks) == 1:                                  # the usual case on CUDA: no block copies
            return _contract(scan_states(delta, A, _outer(delta * u, B)), C)
        y = u.new_empty(u.shape)
        for bs, ds, gs in blocks:
            delta_k, B_k = delta[bs, ds], B[bs] if gs is None else B[bs, gs]
            y[bs, ds] = _contract(scan_states(delta_k, A[ds], _outer(delta_k * u[bs, ds], B_k)),
                                  C[bs] if gs is None else C[bs, gs])
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_y):
        with torch.autocast(grad_y.device.type, enabled=False):   # fp32, as the forward
            return _ChunkedScan._backward(ctx, grad_y)

    @staticmethod
    def _backward(ctx, grad_y):
        u, delta, A, B, C = ctx.saved_tensors
        grad_u, grad_delta = torch.empty_like(u), torch.empty_like(delta)
        grad_A, grad_B, grad_C = torch.zeros_like(A), torch.zeros_like(B), torch.zeros_like(C)
        for bs, ds, gs in _blocks(u, A.shape[1], _groups(B)):
            u_k, delta_k, A_k, gy = u[bs, ds], delta[bs, ds], A[ds], grad_y[bs, ds]
            at = (bs,) if gs is None else (bs, gs)                # this block's rows of B, C and their grads
            B_k, C_k = B[at], C[at]
            x = _outer(delta_k * u_k, B_k)
            h = scan_states(delta_k, A_k, x)
            # Adjoint: g_l = C_l gy_l + A_bar_{l+1} g_{l+1}: the same scan over the reversed sequence, with
            # the decays shifted by one step (0 past the end).
            source_rev = _outer(gy, C_k).flip(2)
            next_delta_rev = F.pad(delta_k[..., 1:], (0, 1)).flip(-1)
            grad_h = scan_states(next_delta_rev, A_k, source_rev).flip(2)
            # d h_l / d log A_bar_l = A_bar_l h_{l-1} = h_l - x_l
            grad_log_decay = grad_h * (h - x)
            grad_x_B = _contract(grad_h, B_k)                                      # sum_n g B
            grad_u[bs, ds] = grad_x_B * delta_k
            grad_delta[bs, ds] = torch.einsum("bdln,dn->bdl", grad_log_decay, A_k) + grad_x_B * u_k
            grad_A[ds] += torch.einsum("bdln,bdl->dn", grad_log_decay, delta_k)
            grad_B[at] += _sum_channels(grad_h, delta_k * u_k, B_k)
            grad_C[at] += _sum_channels(h, gy, C_k)
        return grad_u, grad_delta, grad_A, grad_B, grad_C


# Elements of one (b, d, L, N) block: ~4 MB of float32 on a CPU (about cache-sized), far more on a GPU (and
# on the sync-free path wherever it runs, so that a CPU dry run of the CUDA path issues the same ops).
_BLOCK_ELEMENTS = {"cpu": 1 << 20, "cuda": 1 << 26}


def _groups(B: torch.Tensor) -> int:
    """G of a grouped B / C (B, G, N, L); 0 for the plain (B, N, L)."""
    return B.shape[1] if B.ndim == 4 else 0


def _blocks(u: torch.Tensor, states: int, groups: int = 0) -> list[tuple[slice, slice, slice | None]]:
    """(batch slice, channel slice, group slice or None) triples that tile (B, D) into blocks of about
    _BLOCK_ELEMENTS elements; with groups, a channel block is whole groups (at least one)."""
    batch, channels, length = u.shape
    kind = "cuda" if avoid_syncs(u.device) else u.device.type
    rows = max(1, _BLOCK_ELEMENTS.get(kind, 1 << 26) // max(1, length * states))
    d_step = min(channels, rows)
    if groups:
        per_group = channels // groups
        d_step = max(per_group, d_step // per_group * per_group)
    b_step = max(1, rows // channels) if d_step == channels else 1
    out = []
    for b0 in range(0, batch, b_step):
        for d0 in range(0, channels, d_step):
            d1 = min(channels, d0 + d_step)
            gs = slice(d0 // per_group, d1 // per_group) if groups else None
            out.append((slice(b0, min(batch, b0 + b_step)), slice(d0, d1), gs))
    return out


def _outer(w: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """w_l M_l per channel: w (B, D, L) and M (B, N, L) or grouped (B, G, N, L) -> (B, D, L, N); with groups,
    channel d takes M's group d // (D / G). ``_outer(delta * u, B)`` is the input term B_bar u."""
    if M.ndim == 3:
        return w[..., None] * M.transpose(1, 2)[:, None]
    return (w.unflatten(1, (M.shape[1], -1))[..., None] * M.transpose(2, 3)[:, :, None]).flatten(1, 2)


def _contract(h: torch.Tensor, M: torch.Tensor) -> torch.Tensor:
    """sum_n h_l[n] M_l[n]: h (B, D, L, N), M (B, N, L) or grouped (B, G, N, L) -> (B, D, L) (y = C h).

    On the accelerator path a product and a sum over the last axis (4 ops); on the CPU einsum (its batched
    matmul is faster there at batch 1, slower at batch 4, and keeps the CPU's numbers as they were)."""
    grouped = M.ndim == 4
    if grouped:
        h = h.unflatten(1, (M.shape[1], -1))                                  # (B, G, D/G, L, N)
    if avoid_syncs(h.device):
        y = (h * (M.transpose(2, 3)[:, :, None] if grouped else M.transpose(1, 2)[:, None])).sum(-1)
    else:
        y = torch.einsum("bgdln,bgnl->bgdl" if grouped else "bdln,bnl->bdl", h, M)
    return y.flatten(1, 2) if grouped else y


def _sum_channels(h: torch.Tensor, w: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """sum_d h_l[d, n] w_l[d] over each group's channels: h (B, D, L, N), w (B, D, L) -> the shape of ``like``,
    (B, N, L) or grouped (B, G, N, L) (the gradient of B or C)."""
    if like.ndim == 3:
        return torch.einsum("bdln,bdl->bnl", h, w)
    groups = like.shape[1]
    return torch.einsum("bgdln,bgdl->bgnl", h.unflatten(1, (groups, -1)), w.unflatten(1, (groups, -1)))


# ---------------------------------------------------------------------------------------------- helpers
def _discretisation_step(delta, delta_bias, delta_softplus):
    if delta_bias is not None:
        delta = delta + (delta_bias if delta_bias.ndim == 2 else delta_bias[:, None])
    if delta_softplus:
        delta = F.softplus(delta)
    return delta


def _finish(y, u, D, z):
    if D is not None:
        D = D if D.ndim == 2 else D[:, None]
        # One fused op on the accelerator path; on the CPU the product and the sum as they always were (an
        # addcmul may round differently there, and the CPU's numbers, the shipped weights' included, stay put).
        y = torch.addcmul(y, D, u) if avoid_syncs(y.device) else y + D * u
    if z is not None:
        y = y * F.silu(z)
    return y


def _upcast(*tensors):
    """The scan runs in float32 at least (half precision cannot hold the decays), float64 stays float64."""
    dtype = torch.float64 if any(t is not None and t.dtype == torch.float64 for t in tensors) else torch.float32
    return tuple(None if t is None else t.to(dtype) for t in tensors)


def _check_inputs(u, delta, A, B, C, D, z, delta_bias) -> None:
    if u.ndim != 3:
        raise ValueError(f"selective_scan: u must be (B, D, L), got {tuple(u.shape)}")
    batch, channels, length = u.shape
    if delta.shape != u.shape:
        raise ValueError(f"selective_scan: delta must be {tuple(u.shape)}, got {tuple(delta.shape)}")
    if A.ndim != 2 or A.shape[0] != channels:
        raise ValueError(f"selective_scan: A must be (D={channels}, N), got {tuple(A.shape)}")
    states = A.shape[1]
    for name, t in (("B", B), ("C", C)):
        grouped = t.ndim == 4 and t.shape[1] >= 1 and channels % t.shape[1] == 0
        if t.shape != ((batch, t.shape[1], states, length) if grouped else (batch, states, length)):
            raise ValueError(f"selective_scan: {name} must be (B, N, L) = {(batch, states, length)} or grouped "
                             f"(B, G, N, L) with G dividing D={channels}, got {tuple(t.shape)}")
    if B.ndim != C.ndim or (B.ndim == 4 and B.shape[1] != C.shape[1]):
        raise ValueError(f"selective_scan: B and C must be grouped alike, got {tuple(B.shape)} and {tuple(C.shape)}")
    for name, t in (("D", D), ("delta_bias", delta_bias)):
        if t is not None and t.shape not in ((channels,), (channels, 1)):
            raise ValueError(f"selective_scan: {name} must be (D,) = ({channels},), got {tuple(t.shape)}")
    if z is not None and z.shape != u.shape:
        raise ValueError(f"selective_scan: z must be {tuple(u.shape)}, got {tuple(z.shape)}")
