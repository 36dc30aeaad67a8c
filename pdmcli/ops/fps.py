"""Farthest point sampling (FPS) in pure PyTorch.

FPS picks ``k`` of ``N`` points greedily: start from one point, then repeatedly take the point whose squared
distance to the already chosen set is largest. It replaces ``pointnet2_ops.furthest_point_sample`` of the
reference code (which starts from point 0, as ``start="first"`` does here).

Tie order: when several points are equally far from the chosen set, the one with the smallest index is taken
(``torch.argmax`` returns the first maximum), and a point already chosen is never chosen again (so the indices
are distinct even for clouds with duplicate points). :func:`farthest_point_sample_naive` follows the same rules,
and both compute the squared distance with the same float operations ``((x-cx)^2 + (y-cy)^2) + (z-cz)^2``
(separate multiply and add, no FMA), so the two agree exactly, ties included.
"""

from __future__ import annotations

import torch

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


@torch.no_grad()
def farthest_point_sample(points: torch.Tensor, k: int, *, start: str = "first",
                          generator: torch.Generator | None = None) -> torch.Tensor:
    """Indices of ``k`` farthest-point samples of each cloud.

    points: (B, N, 3). k: number of samples, 1 <= k <= N. start: ``"first"`` begins at point 0 (the reference's
    behaviour, deterministic); ``"random"`` begins at a uniformly drawn point per cloud using ``generator``.
    Returns idx: (B, k) int64, distinct within each row, ``idx[:, 0]`` the start point. Not differentiable (the
    indices are discrete; gather the points with :func:`pdmcli.ops.gather_points` to get gradients).

    Vectorised over the batch; the loop runs over ``k`` only. Each step costs O(B N).
    """
    _check(points, k, start)
    B, N, _ = points.shape
    device = points.device
    idx = torch.empty(B, k, dtype=torch.long, device=device)
    if B == 0:
        return idx
    last = _start_indices(B, N, start, generator, device)
    # Coordinates as three contiguous (B, N) planes: the per-step update is then a few fused-size elementwise
    # ops on contiguous memory, which is what makes this loop fast on CPU.
    planes = points.detach().permute(2, 0, 1).contiguous()
    x, y, z = planes[0], planes[1], planes[2]
    flat = points.detach().reshape(B * N, 3)
    offsets = torch.arange(B, device=device) * N
    dist = torch.full((B, N), float("inf"), dtype=points.dtype, device=device)
    d = torch.empty_like(dist)
    tmp = torch.empty_like(dist)
    flat_dist = dist.view(-1)
    for i in range(k):
        idx[:, i] = last
        if i == k - 1:
            break
        # A chosen point is never chosen again, even when duplicates make every distance 0.
        flat_dist.index_fill_(0, last + offsets, float("-inf"))
        c = flat.index_select(0, last + offsets)  # (B, 3): the point chosen last
        torch.sub(x, c[:, 0:1], out=d)
        d.square_()
        torch.sub(y, c[:, 1:2], out=tmp)
        d.add_(tmp.square_())  # separate square and add (no FMA), bit-identical to the naive twin
        torch.sub(z, c[:, 2:3], out=tmp)
        d.add_(tmp.square_())
        torch.minimum(dist, d, out=dist)
        last = dist.argmax(dim=1)  # first maximum on ties
    return idx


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
