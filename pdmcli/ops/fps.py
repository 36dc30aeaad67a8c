"""Farthest point sampling (FPS) in pure PyTorch.

FPS picks ``k`` of ``N`` points greedily: start from one point, then repeatedly take the point whose squared
distance to the already chosen set is largest. It replaces ``pointnet2_ops.furthest_point_sample`` of the
reference code (which starts from point 0, as ``start="first"`` does here).

Tie order: when several points are equally far from the chosen set, the one with the smallest index is taken
(``torch.argmax`` returns the first maximum), and a point already chosen is never chosen again (so the indices
are distinct even for clouds with duplicate points). :func:`farthest_point_sample_naive` follows the same rules,
and both compute the squared distance with the same float operations ``((x-cx)^2 + (y-cy)^2) + (z-cz)^2``
(separate multiply and add, no FMA), so the two agree exactly, ties included.

Two forms, the same indices: on the CPU a loop that computes each step's distances from the point chosen last
(O(B N) work per step, about a dozen small ops); on the sync-free path of an accelerator
(:func:`pdmcli.ops.sync.avoid_syncs`), when the (B, N, N) matrix of all squared distances fits
:data:`_MATRIX_ELEMENTS`, that matrix is computed once with the same float operations (its diagonal set to
-inf, which is what excludes a chosen point) and each step is three ops: pick the chosen point's row, take the
minimum, take the argmax. Host dispatch, not arithmetic, bounds FPS on a GPU: 128 steps of the loop are about
1,500 kernel launches, the matrix form about 400.
"""

from __future__ import annotations

import torch

from .knn import _sqdist_exact_broadcast
from .sync import avoid_syncs

__all__ = ["farthest_point_sample", "farthest_point_sample_naive"]


def _check(points: torch.Tensor, k: int, start: str) -> None:
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"farthest_point_sample: points must be (B, N, 3), got {tuple(points.shape)}")
    if not isinstance(k, int) or isinstance(k, bool):
        raise ValueError(f"farthest_point_sample: k must be an int, got {type(k).__name__}")
    n = points.shape[1]
    if k < 1 or k > n:
        raise ValueError(f"farthest_point_sample: need 1 <= k <= N, got k={k} for N={n} points")
    if start not in ("first", "random"):
        raise ValueError(f"farthest_point_sample: start must be 'first' or 'random', got {start!r}")


def _start_indices(B: int, N: int, start: str, generator: torch.Generator | None,
                   device: torch.device) -> torch.Tensor:
    if start == "first":
        return torch.zeros(B, dtype=torch.long, device=device)
    gen_device = generator.device if generator is not None else device
    return torch.randint(N, (B,), generator=generator, device=gen_device).to(device)


#: Largest B * N * N for the all-pairs form of the sync-free path: 2^26 float32 entries (256 MiB), e.g. four
#: clouds of 4096 points (sampling); a training batch of 16 such clouds takes the loop.
_MATRIX_ELEMENTS = 1 << 26


@torch.no_grad()
def farthest_point_sample(points: torch.Tensor, k: int, *, start: str = "first",
                          generator: torch.Generator | None = None) -> torch.Tensor:
    """Indices of ``k`` farthest-point samples of each cloud.

    points: (B, N, 3). k: number of samples, 1 <= k <= N. start: ``"first"`` begins at point 0 (the reference's
    behaviour, deterministic); ``"random"`` begins at a uniformly drawn point per cloud using ``generator``.
    Returns idx: (B, k) int64, distinct within each row, ``idx[:, 0]`` the start point. Not differentiable (the
    indices are discrete; gather the points with :func:`pdmcli.ops.gather_points` to get gradients).

    Vectorised over the batch; the loop runs over ``k`` only (the module docstring has the two forms).
    """
    _check(points, k, start)
    B, N, _ = points.shape
    device = points.device
    if B == 0:
        return torch.empty(B, k, dtype=torch.long, device=device)
    last = _start_indices(B, N, start, generator, device)
    points = points.detach() if points.requires_grad else points
    if avoid_syncs(device) and B * N * N <= _MATRIX_ELEMENTS:
        return _fps_all_pairs(points, k, last)
    return _fps_loop(points, k, last)


def _fps_loop(points: torch.Tensor, k: int, last: torch.Tensor) -> torch.Tensor:
    """The step-by-step form: (B, N, 3), k, start indices (B,) -> (B, k)."""
    B, N, _ = points.shape
    # Coordinates as three contiguous (B, N) planes: the per-step update is then a few fused-size elementwise
    # ops on contiguous memory, which is what makes this loop fast on CPU.
    planes = points.permute(2, 0, 1).contiguous()                      # (3, B, N)
    flat = planes.view(3, B * N)
    offsets = torch.arange(B, device=points.device) * N if B > 1 else None
    dist = torch.full((B, N), float("inf"), dtype=points.dtype, device=points.device)
    flat_dist = dist.view(-1)
    sq = torch.empty_like(planes)
    d = torch.empty_like(dist)
    chosen = [last]
    for _ in range(k - 1):
        rows = last if offsets is None else last + offsets
        # A chosen point is never chosen again, even when duplicates make every distance 0.
        flat_dist.index_fill_(0, rows, float("-inf"))
        torch.sub(planes, flat.index_select(1, rows)[:, :, None], out=sq).square_()   # (3, B, N)
        x2, y2, z2 = sq.unbind(0)
        torch.add(x2, y2, out=d).add_(z2)   # (dx^2 + dy^2) + dz^2, separate ops: bit-identical to the naive twin
        torch.minimum(dist, d, out=dist)
        last = dist.argmax(dim=1)  # first maximum on ties
        chosen.append(last)
    return torch.stack(chosen, dim=1)


def _fps_all_pairs(points: torch.Tensor, k: int, last: torch.Tensor) -> torch.Tensor:
    """The all-pairs form (module docstring): (B, N, 3), k, start indices (B,) -> (B, k); B N^2 memory."""
    B, N, _ = points.shape
    # ((dx^2 + dy^2) + dz^2) as the loop computes it ((x_i - x_j)^2 = (x_j - x_i)^2 exactly): the same bits.
    matrix = _sqdist_exact_broadcast(points, points)                  # (B, N, N)
    matrix.diagonal(dim1=1, dim2=2).fill_(float("-inf"))             # a chosen point is never chosen again
    rows = matrix.view(B * N, N)
    offsets = torch.arange(B, device=points.device) * N if B > 1 else None
    chosen = [last]
    dist = None
    for _ in range(k - 1):
        row = rows.index_select(0, last if offsets is None else last + offsets)   # (B, N): to the point chosen last
        dist = row if dist is None else torch.minimum(dist, row)
        last = dist.argmax(dim=1)                                     # first maximum on ties
        chosen.append(last)
    return torch.stack(chosen, dim=1)


@torch.no_grad()
def farthest_point_sample_naive(points: torch.Tensor, k: int, *, start: str = "first",
                                generator: torch.Generator | None = None) -> torch.Tensor:
    """Reference twin of :func:`farthest_point_sample` with plain Python loops (slow; for tests).

    Same arguments, same result (the same start index is drawn from ``generator`` for ``start="random"``).
    """
    _check(points, k, start)
    B, N, _ = points.shape
    idx = torch.empty(B, k, dtype=torch.long, device=points.device)
    if B == 0:
        return idx
    starts = _start_indices(B, N, start, generator, points.device).tolist()
    # Compute in the input dtype, one coordinate at a time, exactly like the fast version.
    pts = points.detach().cpu()
    for b in range(B):
        P = pts[b]
        dist = [float("inf")] * N
        last = starts[b]
        chosen = [last]
        for _ in range(k - 1):
            dist[last] = float("-inf")
            c = P[last]
            d = (P[:, 0] - c[0]).square()
            d = d + (P[:, 1] - c[1]).square()
            d = d + (P[:, 2] - c[2]).square()
            d = d.tolist()
            best, best_j = -1.0, -1
            for j in range(N):
                if d[j] < dist[j]:
                    dist[j] = d[j]
                if dist[j] > best:  # strict: the first maximum wins
                    best, best_j = dist[j], j
            last = best_j
            chosen.append(last)
        idx[b] = torch.tensor(chosen, dtype=torch.long)
    return idx
