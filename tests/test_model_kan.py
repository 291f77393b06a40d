"""KANLinear against a direct scalar B-spline evaluation."""

import math

import torch

from lgu_recon.model.kan import KANLinear, b_spline_bases, uniform_knots

D = torch.float64


def cox_de_boor(k: int, p: int, x: float, t: list[float]) -> float:
    """The k-th B-spline of order p at x on knots t (textbook recursion, 0/0 := 0)."""
    if p == 0:
        return 1.0 if t[k] <= x < t[k + 1] else 0.0
    left = 0.0 if t[k + p] == t[k] else (x - t[k]) / (t[k + p] - t[k]) * cox_de_boor(k, p - 1, x, t)
    right = (0.0 if t[k + p + 1] == t[k + 1]
             else (t[k + p + 1] - x) / (t[k + p + 1] - t[k + 1]) * cox_de_boor(k + 1, p - 1, x, t))
    return left + right


def test_knots():
    g = uniform_knots(4, dtype=D)
    assert g.shape == (4, 10)
    h = 2 / 3
    # measured 0, float rounding
    assert torch.allclose(g[2], torch.tensor([-1 + h * k for k in range(-3, 7)], dtype=D), rtol=0,
                          atol=1e-12)


def test_bases_match_scalar_recursion_and_partition_unity():
    t = uniform_knots(1, dtype=D)
    xs = torch.linspace(-1.4, 1.4, 57, dtype=D)
    got = b_spline_bases(xs[:, None], t)[:, 0]
    assert got.shape == (57, 6)
    tl = t[0].tolist()
    for n, x in enumerate(xs.tolist()):
        for k in range(6):
            assert abs(float(got[n, k]) - cox_de_boor(k, 3, x, tl)) < 1e-12  # measured 0
    inside = (xs >= -1) & (xs <= 1)
    # measured 2.2e-16, float rounding
    assert torch.allclose(got[inside].sum(-1), torch.ones(int(inside.sum()), dtype=D), rtol=0,
                          atol=1e-12)


def test_forward_matches_direct_sum():
    torch.manual_seed(0)
    layer = KANLinear(3, 2).double()
    x = torch.rand(5, 3, dtype=D) * 1.8 - 0.9
    with torch.no_grad():
        y = layer(x)
    bw, sw, sc = layer.base_weight.detach(), layer.spline_weight.detach(), layer.spline_scaler.detach()
    tl = layer.grid[0].tolist()
    for m in range(5):
        for o in range(2):
            ref = 0.0
            for i in range(3):
                xi = float(x[m, i])
                ref += float(bw[o, i]) * xi / (1 + math.exp(-xi))
                for k in range(6):
                    ref += float(sw[o, i, k]) * float(sc[o, i]) * cox_de_boor(k, 3, xi, tl)
            assert abs(float(y[m, o]) - ref) < 1e-12  # measured 2.8e-17, float rounding


def test_set_affine_reproduces_linear_map_on_grid_range():
    torch.manual_seed(1)
    layer = KANLinear(6, 4).double()
    W, b = torch.randn(4, 6, dtype=D), torch.randn(4, dtype=D)
    layer.set_affine(W, b)
    x = torch.rand(50, 6, dtype=D) * 1.98 - 0.99
    with torch.no_grad():
        assert torch.allclose(layer(x), x @ W.T + b, rtol=0, atol=1e-12)  # measured 2.7e-15
