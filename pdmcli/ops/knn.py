"""K nearest neighbours in pure PyTorch (replaces ``knn_cuda`` / PyTorch3D ``knn_points``).

Squared Euclidean distances in any feature dimension ``C`` (xyz, or token features). The query set is
processed in chunks so that the (chunk, N) distance block stays bounded (N up to ~100k on CPU).

Two ways to compute the distances (``exact``):

* exact (default for C <= 8): per-coordinate differences, ``sum_c (q_c - p_c)^2`` accumulated in coordinate
  order with separate multiply and add. Equal true distances give equal floats, so ties are real ties, and
  :func:`knn_naive` reproduces the values bit for bit.
* expanded (default for C > 8): ``|q|^2 + |p|^2 - 2 q.p`` through a matrix product, clamped at 0. Much faster
  for token features, but rounding (about ``1e-7 * |q|^2`` in float32) can reorder near ties.

``dists`` is differentiable in both inputs: in exact mode the indices are searched without autograd and the k
distances recomputed from the gathered neighbours; in expanded mode the k entries are gathered from the matrix
product (the (chunk, N) block itself is not kept for backward).

Tie order: neighbours are sorted by (distance, index) ascending, i.e. equal distances come in increasing point
index. :func:`knn_naive` uses the same order.

On CUDA (:func:`pdmcli.ops.sync.avoid_syncs`) the search reads nothing back from the device: large blocks, and
the top-k taken on (distance bits, index) keys instead of a float top-k with a data-dependent tie repair.
Same result, ties included.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .sync import avoid_syncs

__all__ = ["KNN", "knn", "knn_naive", "pairwise_sqdist"]

#: Default number of distance entries per block (B * chunk * N). Small on purpose: 2^18 float32 entries (1 MiB)
#: stay in cache through distance, top-k and tie check, where one big block would go out to memory at each.
_DEFAULT_BLOCK = 1 << 18
#: The same on the sync-free (CUDA) path: 2^24 entries (64 MiB of float32 distances, 128 MiB of int64 keys),
#: enough for PDM-B's grouping (16 x 4096 points, 128 queries) and HFINet (16 x 4096 queries, 128 centres) in
#: one block, i.e. a handful of kernel launches per call instead of one block per few queries.
_DEVICE_BLOCK = 1 << 24


class KNN(NamedTuple):
    """Result of :func:`knn`.

    dists: (B, M, k) squared distances, ascending along the last axis.
    idx: (B, M, k) int64 indices into ``points``' N axis.
    """

    dists: torch.Tensor
    idx: torch.Tensor


def _check(query: torch.Tensor, points: torch.Tensor, k: int) -> None:
    if query.ndim != 3 or points.ndim != 3:
        raise ValueError(f"knn: query and points must be (B, M, C) and (B, N, C), got {tuple(query.shape)} and "
                         f"{tuple(points.shape)}")
    if query.shape[0] != points.shape[0] or query.shape[2] != points.shape[2]:
        raise ValueError(f"knn: batch and feature sizes must match, got query {tuple(query.shape)} and points "
                         f"{tuple(points.shape)}")
    if not isinstance(k, int) or isinstance(k, bool):
        raise ValueError(f"knn: k must be an int, got {type(k).__name__}")
    n = points.shape[1]
    if k < 1 or k > n:
        raise ValueError(f"knn: need 1 <= k <= N, got k={k} for N={n} points")


def _sqdist_exact(q: torch.Tensor, p: torch.Tensor, p_planes: torch.Tensor | None = None) -> torch.Tensor:
    """q: (B, M, C), p: (B, N, C) -> (B, M, N), coordinate by coordinate (no FMA, no cancellation).

    p_planes: optional ``p.transpose(1, 2).contiguous()`` (B, C, N), reused across chunks (contiguous rows
    make the broadcast subtraction several times faster than strided ones)."""
    inplace = not (torch.is_grad_enabled() and (q.requires_grad or p.requires_grad))
    if p_planes is None:
        p_planes = p.transpose(1, 2).contiguous()
    out = None
    for c in range(q.shape[-1]):
        t = q[:, :, c:c + 1] - p_planes[:, c:c + 1, :]
        t = t.square_() if inplace else t.square()
        if out is None:
            out = t
        else:
            out = out.add_(t) if inplace else out + t
    return out


def _sqdist_exact_broadcast(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """:func:`_sqdist_exact`'s values (the same float operations, so the same bits) from one (B, M, N, C)
    difference tensor: a few ops instead of five per coordinate, C times the memory. The accelerator path,
    where the launches cost more than the memory; no autograd."""
    parts = (q[:, :, None, :] - p[:, None, :, :]).square_().unbind(-1)
    out = parts[0]
    for t in parts[1:]:
        out = out + t if out is parts[0] else out.add_(t)
    return out


def _sqdist_expanded_unclamped(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """q: (B, M, C), p: (B, N, C) -> (B, M, N) via ``|q|^2 + |p|^2 - 2 q.p`` (may be slightly negative)."""
    qn = q.square().sum(-1)
    pn = p.square().sum(-1)
    return torch.baddbmm(qn[:, :, None] + pn[:, None, :], q, p.transpose(1, 2), alpha=-2.0)


def _sqdist_expanded(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """q: (B, M, C), p: (B, N, C) -> (B, M, N) via ``|q|^2 + |p|^2 - 2 q.p``, clamped at 0."""
    return _sqdist_expanded_unclamped(q, p).clamp_min(0.0)


def pairwise_sqdist(q: torch.Tensor, p: torch.Tensor, *, exact: bool | None = None) -> torch.Tensor:
    """All squared distances: q (B, M, C), p (B, N, C) -> (B, M, N). See the module docstring for ``exact``
    (None: exact when C <= 8). Differentiable; no chunking (use :func:`knn` for large inputs)."""
    if exact is None:
        exact = q.shape[-1] <= 8
    return _sqdist_exact(q, p) if exact else _sqdist_expanded(q, p)


def _gathered_sqdist(q: torch.Tensor, p: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Exact squared distances of q (B, M, C) to its neighbours p[idx], idx (B, M, k) -> (B, M, k).

    Same float operations as :func:`_sqdist_exact`, so the values equal those the search saw."""
    B, M, k = idx.shape
    C = p.shape[-1]
    nb = torch.gather(p, 1, idx.reshape(B, M * k, 1).expand(B, M * k, C)).reshape(B, M, k, C)
    out = None
    for c in range(C):
        t = (q[:, :, None, c] - nb[..., c]).square()
        out = t if out is None else out + t
    return out


def _sort_by_dist_then_index(d: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Order the last axis by (d, idx) ascending: sort by index, then stable-sort by distance."""
    idx, perm = idx.sort(dim=-1)
    d = d.gather(-1, perm)
    d, perm = d.sort(dim=-1, stable=True)
    return d, idx.gather(-1, perm)


def _topk_stable(d: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k smallest entries of each row of d (R, N), ties broken by the smaller index.

    ``torch.topk`` picks an arbitrary subset among entries equal to the k-th value. Taking k + 1 candidates tells
    which rows that matters for (the k-th and (k+1)-th smallest are equal) without another pass over the row;
    those rows, rare on real data, are redone with a stable full sort."""
    R, N = d.shape
    if k == N:
        return torch.arange(N, device=d.device).expand(R, N).clone()
    vals, idx = d.topk(k + 1, dim=-1, largest=False, sorted=False)
    top2 = vals.topk(2, dim=-1).values  # the (k+1)-th and k-th smallest
    ambiguous = top2[:, 0] == top2[:, 1]
    keep = torch.arange(k + 1, device=d.device) != vals.argmax(dim=-1, keepdim=True)
    idx = idx[keep].reshape(R, k)
    if bool(ambiguous.any()):
        rows = ambiguous.nonzero()[:, 0]
        idx[rows] = d[rows].sort(dim=-1, stable=True).indices[:, :k]
    return idx


_SIGN_MASK = {torch.float32: (torch.int32, 0x7FFFFFFF), torch.float16: (torch.int16, 0x7FFF),
              torch.bfloat16: (torch.int16, 0x7FFF)}


def _topk_keyed(d: torch.Tensor, k: int, nonnegative_zero: bool = False) -> torch.Tensor:
    """:func:`_topk_stable` without a host sync (the CUDA path): the same indices, sorted by (d, index).

    d (R, N) must be >= 0 (squared distances). The bit pattern of a non-negative float orders like its value,
    so ``bits << 32 | index`` is an int64 key whose order is (distance, index): one ``topk`` on distinct keys,
    no tie repair to decide on the host. The sign bit is masked off so that -0.0 orders as 0 (and a NaN of
    either sign after every number, as ``topk`` orders NaN). float64 (no room beside the index) falls back to
    a stable full sort, also sync-free. nonnegative_zero: d has no -0.0 (sums of squares: (-0)^2 = +0), so the
    mask is not needed."""
    R, N = d.shape
    spec = _SIGN_MASK.get(d.dtype)
    if spec is None:
        return d.sort(dim=-1, stable=True).indices[:, :k]
    int_dtype, mask = spec
    bits = d.contiguous().view(int_dtype).to(torch.int64)
    if not nonnegative_zero:
        bits = bits & mask
    key = (bits << 32) | torch.arange(N, device=d.device)
    return key.topk(k, dim=-1, largest=False, sorted=True).indices


def knn(query: torch.Tensor, points: torch.Tensor, k: int, *, chunk: int | None = None,
        exact: bool | None = None) -> KNN:
    """The k nearest ``points`` of every ``query`` point.

    query: (B, M, C); points: (B, N, C); k: 1 <= k <= N. chunk: queries per block (default: as many as keep
    B * chunk * N <= 2^18 distance entries, cache sized). exact: distance formula (module docstring; None = exact for
    C <= 8). Returns KNN(dists (B, M, k) squared distances ascending, idx (B, M, k) int64), ties in increasing
    index. ``dists`` is differentiable in query and points; ``idx`` is discrete.
    """
    _check(query, points, k)
    B, M, C = query.shape
    N = points.shape[1]
    if exact is None:
        exact = C <= 8
    if B == 0 or M == 0:
        empty = torch.empty(B, M, k, dtype=query.dtype, device=query.device)
        return KNN(empty, torch.empty(B, M, k, dtype=torch.long, device=query.device))
    sync_free = avoid_syncs(query.device)
    topk = _topk_keyed if sync_free else _topk_stable
    if chunk is None:
        chunk = max(1, (_DEVICE_BLOCK if sync_free else _DEFAULT_BLOCK) // max(1, B * N))
    if chunk < 1:
        raise ValueError(f"knn: chunk must be >= 1, got {chunk}")
    idx_parts, dist_parts = [], []
    single_block = chunk >= M
    p_planes = points.detach().transpose(1, 2).contiguous() if exact and not sync_free else None
    for s in range(0, M, chunk):
        q = query[:, s:s + chunk] if not single_block else query
        m = q.shape[1]
        if exact:
            with torch.no_grad():
                d = (_sqdist_exact_broadcast(q, points) if sync_free
                     else _sqdist_exact(q.detach(), points.detach(), p_planes))  # (B, m, N)
                flat = d.reshape(B * m, N)
                idx_parts.append((_topk_keyed(flat, k, nonnegative_zero=True) if sync_free else topk(flat, k))
                                 .reshape(B, m, k))
        else:
            # Keep the matrix product in the graph (its backward needs only q and points, not the (m, N)
            # block) and gather the k selected entries from it; clamp after the gather.
            d = _sqdist_expanded_unclamped(q, points)
            with torch.no_grad():
                i = topk(d.detach().clamp_min(0.0).reshape(B * m, N), k).reshape(B, m, k)
            idx_parts.append(i)
            dist_parts.append(d.gather(-1, i).clamp_min(0.0))
    idx = idx_parts[0] if len(idx_parts) == 1 else torch.cat(idx_parts, dim=1)
    if exact and single_block and not (torch.is_grad_enabled() and (query.requires_grad or points.requires_grad)):
        dists = d.reshape(B, M, N).gather(-1, idx)         # the searched values themselves: no graph needed
    elif exact:
        dists = _gathered_sqdist(query, points, idx)
    else:
        dists = dist_parts[0] if len(dist_parts) == 1 else torch.cat(dist_parts, dim=1)
    if not sync_free:
        # _topk_stable's k are unordered; _topk_keyed's come sorted by (distance, index) already.
        dists, idx = _sort_by_dist_then_index(dists, idx)
    return KNN(dists, idx)


def knn_naive(query: torch.Tensor, points: torch.Tensor, k: int) -> KNN:
    """Reference twin of :func:`knn` (exact distances, Python loops over batch and queries; for tests).

    Same shapes and tie order; distances are computed with the same float operations as the exact mode.
    Not differentiable.
    """
    _check(query, points, k)
    B, M, C = query.shape
    dists = torch.empty(B, M, k, dtype=query.dtype, device=query.device)
    idx = torch.empty(B, M, k, dtype=torch.long, device=query.device)
    q_all, p_all = query.detach().cpu(), points.detach().cpu()
    for b in range(B):
        P = p_all[b]
        for m in range(M):
            q = q_all[b, m]
            d = (P[:, 0] - q[0]).square()
            for c in range(1, C):
                d = d + (P[:, c] - q[c]).square()
            d = d.tolist()
            order = sorted(range(len(d)), key=lambda j: (d[j], j))[:k]
            idx[b, m] = torch.tensor(order, dtype=torch.long)
            dists[b, m] = torch.tensor([d[j] for j in order], dtype=query.dtype)
    return KNN(dists, idx)
