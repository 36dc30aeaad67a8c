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
``mamba_ssm.ops.selective_scan_interface.selective_scan_fn``.

The fast path (:func:`selective_scan_parallel`) solves the recurrence with chunked cumulative sums: inside a
chunk, with ``S_l = sum_{k<=l} a_k`` (``a = delta * A``), ``h_l = exp(S_l) * sum_{k<=l} exp(-S_k) x_k``, so a
chunk is a handful of element-wise ops and two ``cumsum`` calls; the state is carried across chunks by a short
loop over chunks. The chunk length is chosen from the data so that ``|S|`` stays under a per-dtype bound
(exp of it cannot overflow), which makes the formulation exact up to rounding: no clamping, no approximation.
Its backward is written by hand (the adjoint recurrence is the same scan run backwards) and recomputes the
states instead of storing them, so the memory of a layer is that of its inputs, as in the fused kernel.

Choosing the chunk length from the data reads a number back from the device. On CUDA (any non-CPU device,
:func:`pdmcli.ops.sync.avoid_syncs`) the states come instead from a form with a fixed chunk length and no
exponentiated sums (:func:`_scan_states_sync_free`), so a training step queues its kernels without waiting.
"""

from __future__ import annotations

import functools
import math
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
    ys = []
    for step in range(length):
        d_l = delta[:, :, step, None]                          # (B, D, 1)
        A_bar = torch.exp(d_l * A)                             # (B, D, N)  ZOH
        B_bar = d_l * B[:, None, :, step]                      # (B, D, N)  Euler/first-order ZOH for B
        h = A_bar * h + B_bar * u[:, :, step, None]
        ys.append((h * C[:, None, :, step]).sum(-1))           # (B, D)
    y = torch.stack(ys, dim=-1)
    return _finish(y, u, D, z).to(out_dtype)


def fused_scan_available(u: torch.Tensor) -> bool:
    """True when mamba_ssm's fused kernel can run on ``u`` (installed and ``u`` on CUDA)."""
    if not u.is_cuda:
        return False
    return _mamba_ssm_importable()


@functools.lru_cache(maxsize=1)
def _mamba_ssm_importable() -> bool:
    """Whether mamba_ssm's scan imports; tried once per process (a failed import is not cached by Python,
    and ``auto`` asks at every scan of every step)."""
    try:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn  # noqa: F401
    except Exception:  # ImportError, or a broken CUDA extension raising at import
        return False
    return True


def selective_scan_fused(u: torch.Tensor, delta: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor,
                         D: torch.Tensor | None = None, z: torch.Tensor | None = None,
                         delta_bias: torch.Tensor | None = None, delta_softplus: bool = False) -> torch.Tensor:
    """mamba_ssm's fused CUDA selective scan (same arguments and result as :func:`selective_scan_ref`)."""
    if not fused_scan_available(u):
        raise ConfigError("model.scan_impl: 'fused' needs the mamba_ssm package and CUDA tensors; install "
                          "pdm-recon[fast] on a CUDA machine or set scan_impl: auto")
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn

    _check_inputs(u, delta, A, B, C, D, z, delta_bias)
    as_f32 = (lambda t: None if t is None else t.float())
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

    The cumsum form needs a chunk length sized from the data (:func:`_chunk_length`, a host sync); this form
    has a fixed one, T = ceil(sqrt(L)), and never exponentiates a sum: inside every chunk the plain recurrence
    ``h_t = A_bar_t h_{t-1} + x_t`` runs for T steps on all chunks at once, then the state is carried across
    the ~sqrt(L) chunks with the cumulative product of the decays. Every factor is a decay exp(delta A) <= 1
    (for A <= 0), so nothing can overflow whatever delta is: exact up to rounding, 2 sqrt(L) short steps.
    Non-finite inputs are not checked (that would be a sync); they propagate.
    """
    batch, channels, length, states = x.shape
    chunk = max(1, math.isqrt(length - 1) + 1) if length > 1 else 1   # ceil(sqrt(L))
    num_chunks = -(-length // chunk)
    pad = num_chunks * chunk - length
    decay = torch.exp(delta[..., None] * A[:, None, :])                # (B, D, L, N): A_bar per step
    if pad:
        decay = F.pad(decay, (0, 0, 0, pad), value=1.0)
        x = F.pad(x, (0, 0, 0, pad))
    decay = decay.reshape(batch, channels, num_chunks, chunk, states)
    x = x.reshape(batch, channels, num_chunks, chunk, states)
    h = torch.empty_like(x)
    h[:, :, :, 0] = x[:, :, :, 0]
    for t in range(1, chunk):                                           # all chunks at once
        torch.addcmul(x[:, :, :, t], decay[:, :, :, t], h[:, :, :, t - 1], out=h[:, :, :, t])
    if num_chunks > 1:
        h = _carry_across_chunks(h, torch.cumprod(decay, dim=3))      # decay from the chunk start to t
    h = h.reshape(batch, channels, num_chunks * chunk, states)
    return h[:, :, :length] if pad else h


def _carry_across_chunks(h: torch.Tensor, through: torch.Tensor) -> torch.Tensor:
    """Chunk-local states h (B, D, c, T, N), each chunk started from zero, plus the state carried in from the
    chunks before: ``through`` (B, D, c, T, N) is the decay from a chunk's start to each step. A short loop over
    the c chunks."""
    carried = [h.new_zeros(h.shape[0], h.shape[1], h.shape[4])]      # state entering each chunk
    for c in range(1, h.shape[2]):
        carried.append(h[:, :, c - 1, -1] + through[:, :, c - 1, -1] * carried[-1])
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
    def forward(ctx, u, delta, A, B, C):  # (B,D,L) (B,D,L) (D,N) (B,N,L) (B,N,L)
        y = u.new_empty(u.shape)
        for bs, ds in _blocks(u, A.shape[1]):
            delta_k = delta[bs, ds]
            h = scan_states(delta_k, A[ds], _input_term(u[bs, ds], delta_k, B[bs]))
            y[bs, ds] = torch.einsum("bdln,bnl->bdl", h, C[bs])
        ctx.save_for_backward(u, delta, A, B, C)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_y):
        u, delta, A, B, C = ctx.saved_tensors
        grad_u, grad_delta = torch.empty_like(u), torch.empty_like(delta)
        grad_A, grad_B, grad_C = torch.zeros_like(A), torch.zeros_like(B), torch.zeros_like(C)
        for bs, ds in _blocks(u, A.shape[1]):
            u_k, delta_k, A_k, B_k, C_k, gy = u[bs, ds], delta[bs, ds], A[ds], B[bs], C[bs], grad_y[bs, ds]
            x = _input_term(u_k, delta_k, B_k)
            h = scan_states(delta_k, A_k, x)
            # Adjoint: g_l = C_l gy_l + A_bar_{l+1} g_{l+1}: the same scan over the reversed sequence, with
            # the decays shifted by one step (0 past the end).
            source_rev = gy.flip(-1)[..., None] * C_k.flip(-1).transpose(1, 2)[:, None]
            next_delta_rev = F.pad(delta_k[..., 1:], (0, 1)).flip(-1)
            grad_h = scan_states(next_delta_rev, A_k, source_rev).flip(2)
            # d h_l / d log A_bar_l = A_bar_l h_{l-1} = h_l - x_l
            grad_log_decay = grad_h * (h - x)
            grad_x_B = torch.einsum("bdln,bnl->bdl", grad_h, B_k)                 # sum_n g B
            grad_u[bs, ds] = grad_x_B * delta_k
            grad_delta[bs, ds] = torch.einsum("bdln,dn->bdl", grad_log_decay, A_k) + grad_x_B * u_k
            grad_A[ds] += torch.einsum("bdln,bdl->dn", grad_log_decay, delta_k)
            grad_B[bs] += torch.einsum("bdln,bdl->bnl", grad_h, delta_k * u_k)
            grad_C[bs] += torch.einsum("bdln,bdl->bnl", h, gy)
        return grad_u, grad_delta, grad_A, grad_B, grad_C


# Elements of one (b, d, L, N) block: ~4 MB of float32 on a CPU (about cache-sized), far more on a GPU.
_BLOCK_ELEMENTS = {"cpu": 1 << 20, "cuda": 1 << 26}


def _blocks(u: torch.Tensor, states: int) -> list[tuple[slice, slice]]:
    """(batch slice, channel slice) pairs that tile (B, D) into blocks of about _BLOCK_ELEMENTS elements."""
    batch, channels, length = u.shape
    rows = max(1, _BLOCK_ELEMENTS.get(u.device.type, 1 << 26) // max(1, length * states))
    d_step = min(channels, rows)
    b_step = max(1, rows // channels) if d_step == channels else 1
    return [(slice(b0, min(batch, b0 + b_step)), slice(d0, min(channels, d0 + d_step)))
            for b0 in range(0, batch, b_step) for d0 in range(0, channels, d_step)]


def _input_term(u, delta, B):
    """B_bar u = delta B u: (B, D, L, N) from u, delta (B, D, L) and B (B, N, L)."""
    return (delta * u)[..., None] * B.transpose(1, 2)[:, None]


# ---------------------------------------------------------------------------------------------- helpers
def _discretisation_step(delta, delta_bias, delta_softplus):
    if delta_bias is not None:
        delta = delta + delta_bias[:, None]
    if delta_softplus:
        delta = F.softplus(delta)
    return delta


def _finish(y, u, D, z):
    if D is not None:
        y = y + D[:, None] * u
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
        if t.shape != (batch, states, length):
            raise ValueError(f"selective_scan: {name} must be (B, N, L) = {(batch, states, length)}, "
                             f"got {tuple(t.shape)}")
    for name, t in (("D", D), ("delta_bias", delta_bias)):
        if t is not None and t.shape != (channels,):
            raise ValueError(f"selective_scan: {name} must be (D,) = ({channels},), got {tuple(t.shape)}")
    if z is not None and z.shape != u.shape:
        raise ValueError(f"selective_scan: z must be {tuple(u.shape)}, got {tuple(z.shape)}")
