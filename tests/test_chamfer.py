"""Chamfer distance / F-score: hand-computed tiny cases, symmetry, naive twin, torch vs KD-tree, gradients."""

import pytest
import torch

from pdmcli.ops import (NNDists, chamfer_and_f_score, chamfer_distance, chamfer_distance_naive, f_score,
                        metrics_from_nn, nn_sqdist, nn_sqdist_naive)


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _two_clouds():
    # x = {(0,0,0), (1,0,0)}, y = {(0,0,0.05), (3,0,0)}.
    x = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]], dtype=torch.float64)
    y = torch.tensor([[[0.0, 0, 0.05], [3.0, 0, 0]]], dtype=torch.float64)
    return x, y


@pytest.mark.parametrize("backend", ["torch", "kdtree"])
def test_hand_computed_two_point_clouds(backend):
    x, y = _two_clouds()
    nn = nn_sqdist(x, y, backend=backend)
    # x->y: 0.05^2 and 1 + 0.05^2 (to (0,0,0.05)); y->x: 0.05^2 and 4 (to (1,0,0)).
    torch.testing.assert_close(nn.x_to_y, torch.tensor([[0.0025, 1.0025]], dtype=torch.float64))
    torch.testing.assert_close(nn.y_to_x, torch.tensor([[0.0025, 4.0]], dtype=torch.float64))
    cd = chamfer_distance(x, y, backend=backend)
    torch.testing.assert_close(cd, torch.tensor([(0.0025 + 1.0025) / 2 + (0.0025 + 4.0) / 2], dtype=torch.float64))
    fs = f_score(x, y, threshold=0.01, backend=backend)  # squared distance 0.0025 < 0.01, the others not
    torch.testing.assert_close(fs.precision, torch.tensor([0.5], dtype=torch.float64))
    torch.testing.assert_close(fs.recall, torch.tensor([0.5], dtype=torch.float64))
    torch.testing.assert_close(fs.f, torch.tensor([0.5], dtype=torch.float64))
    # The threshold applies to the squared distance: 0.05^2 = 0.0025 is not < 0.002.
    assert float(f_score(x, y, threshold=0.002, backend=backend).f) == 0.0


def test_symmetry_and_naive_twin():
    g = _gen(1)
    x = torch.rand(3, 40, 3, generator=g, dtype=torch.float64)
    y = torch.rand(3, 55, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(chamfer_distance(x, y), chamfer_distance(y, x))
    torch.testing.assert_close(chamfer_distance(x, y, chunk=7), chamfer_distance_naive(x, y))
    a, b = nn_sqdist(x, y, chunk=3), nn_sqdist_naive(x, y)
    torch.testing.assert_close(a.x_to_y, b.x_to_y)
    torch.testing.assert_close(a.y_to_x, b.y_to_x)
    fxy, fyx = f_score(x, y, 0.005), f_score(y, x, 0.005)
    torch.testing.assert_close(fxy.precision, fyx.recall)
    torch.testing.assert_close(fxy.f, fyx.f)
    assert torch.all(chamfer_distance(x, x) == 0)


def test_torch_and_kdtree_agree_float64():
    g = _gen(2)
    x = torch.randn(2, 500, 3, generator=g, dtype=torch.float64) * 0.3
    y = torch.randn(2, 450, 3, generator=g, dtype=torch.float64) * 0.3 + 0.05
    a = chamfer_and_f_score(x, y, 0.01, backend="torch", center=True)
    b = chamfer_and_f_score(x, y, 0.01, backend="kdtree", center=True)
    torch.testing.assert_close(a.chamfer, b.chamfer, rtol=1e-6, atol=0)
    torch.testing.assert_close(a.f, b.f, rtol=1e-6, atol=0)
    na, nb = nn_sqdist(x, y), nn_sqdist(x, y, backend="kdtree")
    torch.testing.assert_close(na.x_to_y, nb.x_to_y, rtol=1e-6, atol=1e-15)


def test_center_option_removes_translation():
    g = _gen(3)
    x = torch.rand(1, 30, 3, generator=g, dtype=torch.float64)
    y = torch.rand(1, 30, 3, generator=g, dtype=torch.float64)
    shift = torch.tensor([5.0, -2.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(chamfer_distance(x + shift, y, center=True), chamfer_distance(x, y, center=True))
    assert float(chamfer_distance(x + shift, y)) > 10.0


def test_chamfer_gradcheck():
    g = _gen(4)
    x = torch.rand(2, 7, 3, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(2, 9, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: chamfer_distance(a, b, chunk=3), (x, y))


def test_errors_and_empty_batch():
    with pytest.raises(ValueError, match="backend"):
        chamfer_distance(torch.rand(1, 3, 3), torch.rand(1, 3, 3), backend="open3d")
    with pytest.raises(ValueError, match="empty"):
        chamfer_distance(torch.rand(1, 0, 3), torch.rand(1, 3, 3))
    with pytest.raises(ValueError, match="threshold"):
        f_score(torch.rand(1, 3, 3), torch.rand(1, 3, 3), threshold=0.0)
    assert chamfer_distance(torch.rand(0, 3, 3), torch.rand(0, 4, 3)).shape == (0,)


def test_metrics_from_nn_by_hand():
    """The one CD / F-score formula (pdmcli.eval.metrics scores through it), from given squared NN distances."""
    nn = NNDists(torch.tensor([[0.0, 0.02, 0.005], [0.5, 0.5, 0.5]], dtype=torch.float64),
                 torch.tensor([[0.5, 0.001], [0.01, 0.2]], dtype=torch.float64))
    m = metrics_from_nn(nn, 0.01)
    torch.testing.assert_close(m.chamfer, torch.tensor([0.025 / 3 + 0.501 / 2, 0.5 + 0.105], dtype=torch.float64))
    # Row 0: precision 2/3 (0 and 0.005 < 0.01), recall 1/2 -> F = 2 (2/3)(1/2) / (7/6) = 4/7. Row 1: nothing
    # is strictly below the threshold (0.01 is not < 0.01) -> 0, not NaN.
    torch.testing.assert_close(m.precision, torch.tensor([2 / 3, 0.0], dtype=torch.float64))
    torch.testing.assert_close(m.recall, torch.tensor([0.5, 0.0], dtype=torch.float64))
    torch.testing.assert_close(m.f, torch.tensor([4 / 7, 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="threshold"):
        metrics_from_nn(nn, 0.0)
    # chamfer_and_f_score is this formula over nn_sqdist.
    x, y = _two_clouds()
    got, want = chamfer_and_f_score(x, y, 0.01), metrics_from_nn(nn_sqdist(x, y), 0.01)
    for a, b in zip(got, want):
        assert torch.equal(a, b)
