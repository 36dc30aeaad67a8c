"""FPS, KNN, grouping and interpolation against their naive twins, brute force and hand-built cases."""

import itertools

import pytest
import torch

from pdmcli.ops import (farthest_point_sample, farthest_point_sample_naive, gather_points, gather_points_naive,
                        group, group_naive, knn, knn_naive, pairwise_sqdist, three_nn_interpolate,
                        three_nn_interpolate_naive)


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------------------------------------- FPS
def test_fps_matches_naive_random_and_ties():
    g = _gen(1)
    pts = torch.rand(3, 150, 3, generator=g)
    assert torch.equal(farthest_point_sample(pts, 40), farthest_point_sample_naive(pts, 40))
    grid = torch.randint(0, 3, (2, 60, 3), generator=g).float()  # many exact ties and duplicates
    a = farthest_point_sample(grid, 40)
    assert torch.equal(a, farthest_point_sample_naive(grid, 40))
    for row in a:
        assert len(set(row.tolist())) == 40  # distinct even though only 27 distinct positions exist


def test_fps_random_start_uses_generator_and_matches_naive():
    pts = torch.rand(4, 80, 3, generator=_gen(2))
    a = farthest_point_sample(pts, 10, start="random", generator=_gen(7))
    b = farthest_point_sample_naive(pts, 10, start="random", generator=_gen(7))
    assert torch.equal(a, b)
    assert torch.equal(a[:, 0], torch.randint(80, (4,), generator=_gen(7)))


def test_fps_picks_cube_corners_first():
    corners = torch.tensor(list(itertools.product([-1.0, 1.0], repeat=3)))
    interior = torch.rand(40, 3, generator=_gen(3)) * 0.4 - 0.2
    pts = torch.cat([interior[:5], corners, interior[5:]])[None]  # corners at indices 5..12
    # Start at an interior point: any interior point is within 0.48 (squared) of it, any corner at least 1.92
    # from it and 4 from the other corners, so the next 8 picks must be the 8 corners.
    idx = farthest_point_sample(pts, 9, start="first")
    assert set(idx[0, 1:].tolist()) == set(range(5, 13))
    # Starting from a corner, the next pick is the opposite corner (distance^2 = 12).
    pts2 = torch.cat([corners, interior])[None]
    idx2 = farthest_point_sample(pts2, 2)
    assert torch.equal(pts2[0, idx2[0, 1]], -corners[0])


def test_fps_errors_and_empty_batch():
    with pytest.raises(ValueError, match="k <= N"):
        farthest_point_sample(torch.rand(1, 5, 3), 6)
    with pytest.raises(ValueError, match="1 <= k"):
        farthest_point_sample(torch.rand(1, 5, 3), 0)
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        farthest_point_sample(torch.rand(5, 3), 2)
    out = farthest_point_sample(torch.rand(0, 10, 3), 4)
    assert out.shape == (0, 4) and out.dtype == torch.int64


# ---------------------------------------------------------------------------------------------- KNN
def _brute_force(q, p, k):
    d = ((q[:, :, None, :].double() - p[:, None, :, :].double()) ** 2).sum(-1)
    return d.sort(dim=-1, stable=True)


@pytest.mark.parametrize("C", [3, 5, 32])
def test_knn_matches_brute_force_sort(C):
    g = _gen(4)
    q, p = torch.randn(2, 17, C, generator=g, dtype=torch.float64), torch.randn(2, 40, C, generator=g,
                                                                                dtype=torch.float64)
    res = knn(q, p, 7, chunk=5)
    d, i = _brute_force(q, p, 7)
    assert torch.equal(res.idx, i[..., :7])
    torch.testing.assert_close(res.dists, d[..., :7], rtol=1e-12, atol=1e-12)
    nv = knn_naive(q, p, 7)
    assert torch.equal(res.idx, nv.idx)


def test_knn_ties_stable_by_index_and_equal_to_naive():
    g = _gen(5)
    q = torch.randint(0, 3, (2, 25, 3), generator=g).float()
    p = torch.randint(0, 3, (2, 30, 3), generator=g).float()
    for chunk in (None, 1, 7):
        res = knn(q, p, 6, chunk=chunk)
        nv = knn_naive(q, p, 6)
        assert torch.equal(res.idx, nv.idx) and torch.equal(res.dists, nv.dists)
    # Within equal distances, indices increase.
    same = res.dists[..., 1:] == res.dists[..., :-1]
    assert bool((res.idx[..., 1:] > res.idx[..., :-1])[same].all())


def test_knn_expanded_mode_matches_and_is_differentiable():
    g = _gen(6)
    q = torch.randn(2, 9, 40, generator=g, dtype=torch.float64, requires_grad=True)
    p = torch.randn(2, 20, 40, generator=g, dtype=torch.float64, requires_grad=True)
    res = knn(q, p, 4)  # C > 8: expanded formula
    d, i = _brute_force(q.detach(), p.detach(), 4)
    assert torch.equal(res.idx, i[..., :4])
    torch.testing.assert_close(res.dists, d[..., :4], rtol=1e-10, atol=1e-10)
    qs = q.detach()[:1, :4, :12].clone().requires_grad_(True)  # small: gradcheck is O(inputs)
    ps = p.detach()[:1, :8, :12].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: knn(a, b, 3).dists, (qs, ps))
    q3 = q.detach()[:1, :4, :3].clone().requires_grad_(True)
    p3 = p.detach()[:1, :8, :3].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: knn(a, b, 3).dists, (q3, p3))


def test_pairwise_sqdist_modes_agree():
    g = _gen(7)
    q, p = torch.randn(1, 6, 3, generator=g, dtype=torch.float64), torch.randn(1, 8, 3, generator=g,
                                                                               dtype=torch.float64)
    torch.testing.assert_close(pairwise_sqdist(q, p, exact=True), pairwise_sqdist(q, p, exact=False))
    torch.testing.assert_close(pairwise_sqdist(q, p), torch.cdist(q, p) ** 2)


def test_knn_errors_and_empty():
    with pytest.raises(ValueError, match="k <= N"):
        knn(torch.rand(1, 4, 3), torch.rand(1, 3, 3), 4)
    with pytest.raises(ValueError, match="must match"):
        knn(torch.rand(1, 4, 3), torch.rand(2, 5, 3), 2)
    res = knn(torch.rand(0, 4, 3), torch.rand(0, 5, 3), 2)
    assert res.idx.shape == (0, 4, 2) and res.dists.shape == (0, 4, 2)


# ---------------------------------------------------------------------------------------------- grouping
def test_gather_points_matches_naive_and_grad():
    g = _gen(8)
    x = torch.randn(2, 10, 4, generator=g, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 10, (2, 3, 5), generator=g)
    out = gather_points(x, idx)
    assert out.shape == (2, 3, 5, 4)
    assert torch.equal(out, gather_points_naive(x, idx))
    out.sum().backward()
    counts = torch.stack([torch.bincount(idx[b].reshape(-1), minlength=10) for b in range(2)])
    torch.testing.assert_close(x.grad, counts[..., None].double().expand(2, 10, 4))


def test_group_matches_naive():
    g = _gen(9)
    pts = torch.rand(2, 50, 3, generator=g)
    feats = torch.randn(2, 50, 6, generator=g)
    centers = gather_points(pts, farthest_point_sample(pts, 8))
    a, b = group(pts, feats, centers, 5), group_naive(pts, feats, centers, 5)
    for fa, fb in zip(a, b):
        assert torch.equal(fa, fb)
    assert torch.allclose(a.rel_xyz[:, :, 0], torch.zeros(2, 8, 3))  # each centre is its own nearest point
    assert group(pts, None, centers, 5).features is None


# ---------------------------------------------------------------------------------------------- interpolation
def test_three_nn_interpolate_matches_naive_and_hand_value():
    g = _gen(10)
    t, s = torch.rand(2, 30, 3, generator=g), torch.rand(2, 12, 3, generator=g)
    f = torch.randn(2, 12, 5, generator=g)
    torch.testing.assert_close(three_nn_interpolate(t, s, f), three_nn_interpolate_naive(t, s, f))
    # The gather path (used when B * N * S is large) gives the same result as the dense one.
    import sys
    mod = sys.modules["pdmcli.ops.interpolate"]
    limit, mod._DENSE_LIMIT = mod._DENSE_LIMIT, 0
    try:
        torch.testing.assert_close(three_nn_interpolate(t, s, f), three_nn_interpolate_naive(t, s, f))
    finally:
        mod._DENSE_LIMIT = limit
    # Hand-computed: target at the origin, sources at squared distances 1, 4, 4 (and one farther).
    src = torch.tensor([[[1.0, 0, 0], [0, 2.0, 0], [0, 0, 2.0], [5.0, 0, 0]]])
    feat = torch.tensor([[[1.0], [2.0], [3.0], [100.0]]])
    w = torch.tensor([1.0, 0.25, 0.25])
    expected = (w * torch.tensor([1.0, 2.0, 3.0])).sum() / w.sum()
    out = three_nn_interpolate(torch.zeros(1, 1, 3), src, feat, eps=0.0)
    torch.testing.assert_close(out[0, 0, 0], expected)
    # A target on a source takes that source's feature.
    on = three_nn_interpolate(src[:, :1], src, feat)
    torch.testing.assert_close(on[0, 0, 0], torch.tensor(1.0), rtol=1e-6, atol=1e-6)


def test_three_nn_interpolate_grad_and_errors():
    g = _gen(11)
    t = torch.rand(1, 6, 3, generator=g, dtype=torch.float64, requires_grad=True)
    s = torch.rand(1, 5, 3, generator=g, dtype=torch.float64, requires_grad=True)
    f = torch.randn(1, 5, 2, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(three_nn_interpolate, (t, s, f))
    import sys
    mod = sys.modules["pdmcli.ops.interpolate"]
    limit, mod._DENSE_LIMIT = mod._DENSE_LIMIT, 0
    try:
        assert torch.autograd.gradcheck(three_nn_interpolate, (t, s, f))
    finally:
        mod._DENSE_LIMIT = limit
    with pytest.raises(ValueError, match="k <= S"):
        three_nn_interpolate(torch.rand(1, 4, 3), torch.rand(1, 2, 3), torch.rand(1, 2, 1))


# ---------------------------------------------------------------------------------------------- accelerator path
def test_fps_and_knn_on_the_accelerator_path_equal_the_naive_twins_exactly():
    """The all-pairs FPS (the shipped demo weights' scores depend on these indices) and the one-tensor KNN of
    the sync-free path give the CPU path's indices and distances bit for bit: random clouds, exact ties,
    duplicates; and past the matrix budget the FPS loop takes over with the same result."""
    from pdmcli.ops import fps as fps_mod
    from pdmcli.ops.sync import forced

    g = _gen(7)
    clouds = [torch.randn(2, 400, 3, generator=g), torch.randint(0, 4, (3, 120, 3), generator=g).float(),
              torch.zeros(1, 40, 3), torch.randn(1, 4096, 3, generator=g)]
    for pts in clouds:
        k = min(32, pts.shape[1])
        naive = farthest_point_sample_naive(pts, k) if pts.shape[1] <= 400 else farthest_point_sample(pts, k)
        with forced():
            assert torch.equal(farthest_point_sample(pts, k), naive)
            start = farthest_point_sample(pts, k, start="random", generator=_gen(3))
        assert torch.equal(start, farthest_point_sample_naive(pts, k, start="random", generator=_gen(3))
                           if pts.shape[1] <= 400 else farthest_point_sample(pts, k, start="random", generator=_gen(3)))
    pts = clouds[0]
    old = fps_mod._MATRIX_ELEMENTS
    try:
        fps_mod._MATRIX_ELEMENTS = 0
        with forced():
            assert torch.equal(farthest_point_sample(pts, 20), farthest_point_sample_naive(pts, 20))
    finally:
        fps_mod._MATRIX_ELEMENTS = old
    q, p = clouds[1][:, :30], clouds[1]
    ref = knn_naive(q, p, 9)
    with forced():
        fast = knn(q, p, 9)
    assert torch.equal(fast.idx, ref.idx) and torch.equal(fast.dists, ref.dists)
