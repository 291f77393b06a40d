"""The plain-torch correlation ops against independent scalar references and their identities."""

import math

import pytest
import torch

from lgu_recon.ops import correlation as C

D = torch.float64


def rand(*shape, seed=0):
    return torch.randn(*shape, generator=torch.Generator().manual_seed(seed), dtype=D)


def ref_bilinear(vol2d, x, y, border):
    """Scalar bilinear read of a 2-D map with zero padding (``border`` as in the module)."""
    H, W = vol2d.shape
    x0, y0 = math.floor(x), math.floor(y)
    fx, fy = x - x0, y - y0

    def ok(xi, yi):
        return 0 <= xi < W and 0 <= yi < H

    if border == "top_left" and not ok(x0, y0):
        return 0.0
    total = 0.0
    for ox, oy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        if ok(x0 + ox, y0 + oy):
            total += wgt * float(vol2d[y0 + oy, x0 + ox])
    return total


def droid_kernel_lookup(vol, coords, r):
    """DROID's corr_index_forward as written in its CUDA kernel: an (rd+1)^2 integer grid around
    floor(p), each grid value scattered into up to 4 window outputs.  -> (N, rd*rd, h, w)."""
    N, h, w, H, W = vol.shape
    rd = 2 * r + 1
    out = torch.zeros(N, rd, rd, h, w, dtype=vol.dtype)
    for n in range(N):
        for y in range(h):
            for x in range(w):
                x0, y0 = float(coords[n, y, x, 0]), float(coords[n, y, x, 1])
                dx, dy = x0 - math.floor(x0), y0 - math.floor(y0)
                for i in range(rd + 1):
                    for j in range(rd + 1):
                        x1, y1 = math.floor(x0) - r + i, math.floor(y0) - r + j
                        if 0 <= x1 < W and 0 <= y1 < H:
                            s = float(vol[n, y, x, y1, x1])
                            if i > 0 and j > 0:
                                out[n, i - 1, j - 1, y, x] += s * dx * dy
                            if i > 0 and j < rd:
                                out[n, i - 1, j, y, x] += s * dx * (1 - dy)
                            if i < rd and j > 0:
                                out[n, i, j - 1, y, x] += s * (1 - dx) * dy
                            if i < rd and j < rd:
                                out[n, i, j, y, x] += s * (1 - dx) * (1 - dy)
    return out.view(N, rd * rd, h, w)


def test_volume_is_scaled_dot_product():
    f1, f2 = rand(2, 5, 3, 4, seed=1), rand(2, 5, 3, 4, seed=2)
    vol = C.all_pairs_volume(f1, f2)
    assert vol.shape == (2, 3, 4, 3, 4)
    # measured 1.4e-17, float rounding
    assert torch.allclose(vol[1, 2, 0, 1, 3], (f1[1, :, 2, 0] * f2[1, :, 1, 3]).sum() / 16,
                          rtol=0, atol=1e-12)


@pytest.mark.parametrize("h,w", [(8, 12), (30, 40), (9, 17)])
def test_pyramid_shapes(h, w):
    vol = rand(1, 2, 3, h, w)
    shapes = [tuple(v.shape[-2:]) for v in C.volume_pyramid(vol)]
    assert shapes == [(h, w), (h // 2, w // 2), (h // 4, w // 4), (h // 8, w // 8)]
    # measured 2.8e-17, float rounding
    assert torch.allclose(C.volume_pyramid(vol)[1][0, 1, 2, 0, 0], vol[0, 1, 2, :2, :2].mean(),
                          rtol=0, atol=1e-12)


def test_lookup_matches_droid_kernel_including_borders():
    vol = rand(2, 3, 4, 6, 7)
    coords = torch.stack([rand(2, 3, 4, seed=3) * 4 + 3, rand(2, 3, 4, seed=4) * 4 + 2], -1)
    coords[0, 0, 0] = torch.tensor([-2.3, 5.6], dtype=D)  # window hangs over the borders
    coords[1, 2, 3] = torch.tensor([6.7, -0.4], dtype=D)
    got = C.lookup([vol], coords, radius=3)
    assert got.shape == (2, 49, 3, 4)
    # measured 1.3e-15, float rounding
    assert torch.allclose(got, droid_kernel_lookup(vol, coords, 3), rtol=0, atol=1e-12)


def test_window_order_is_x_major():
    H, W = 9, 10
    X = torch.arange(W, dtype=D)
    Y = torch.arange(H, dtype=D)
    vol = (100 * X[None, :] + Y[:, None]).expand(1, 1, 1, H, W).contiguous()
    coords = torch.tensor([[[[5.0, 4.0]]]], dtype=D)
    got = C.lookup([vol], coords, radius=1)[0, :, 0, 0]
    expect = [100 * (5 + i - 1) + (4 + j - 1) for i in range(3) for j in range(3)]
    assert got.tolist() == expect


@pytest.mark.parametrize("border", ["corner", "top_left"])
def test_deformable_lookup_matches_scalar_reference(border):
    N, h, w, H, W, r = 1, 2, 3, 5, 6, 1
    vol = rand(N, h, w, H, W, seed=5)
    coords = torch.stack([rand(N, h, w, seed=6) * 3 + 2, rand(N, h, w, seed=7) * 2 + 2], -1)
    coords[0, 0, 0] = torch.tensor([-0.5, 1.25], dtype=D)  # top-left corners outside at x = -1
    off = rand(N, h, w, 3, 3, 2, seed=8)
    got = C.lookup([vol], coords, radius=r, offsets=[off], border=border)
    for y in range(h):
        for x in range(w):
            for i in range(3):
                for j in range(3):
                    o = off[0, y, x, i, j] if (i, j) != (1, 1) else torch.zeros(2, dtype=D)
                    px = float(coords[0, y, x, 0]) + i - 1 + float(o[0])
                    py = float(coords[0, y, x, 1]) + j - 1 + float(o[1])
                    ref = ref_bilinear(vol[0, y, x], px, py, border)
                    assert abs(float(got[0, i * 3 + j, y, x]) - ref) < 1e-12  # measured 5.0e-16


def test_border_rules_differ_only_when_top_left_is_outside():
    vol = torch.ones(1, 1, 1, 4, 4, dtype=D)
    pts = torch.tensor([[[[[-0.5, 1.0], [0.5, 1.5], [3.5, 3.5]]]]], dtype=D)
    corner = C.sample_volume(vol, pts, "corner")[0, 0, 0]
    top_left = C.sample_volume(vol, pts, "top_left")[0, 0, 0]
    assert corner.tolist() == [0.5, 1.0, 0.25]
    assert top_left.tolist() == [0.0, 1.0, 0.25]


def test_zero_offsets_equal_plain_lookup_and_centre_is_ignored():
    pyr = C.volume_pyramid(rand(2, 4, 5, 8, 10, seed=9))
    coords = rand(2, 4, 5, 2, seed=10) * 3 + 4
    plain = C.lookup(pyr, coords)
    zeros = [torch.zeros(2, 4, 5, 7, 7, 2, dtype=D) for _ in pyr]
    assert torch.equal(C.lookup(pyr, coords, offsets=zeros), plain)
    centre = torch.zeros(2, 4, 5, 7, 7, 2, dtype=D)
    centre[..., 3, 3, :] = 5.0
    before = centre.clone()
    got = C.lookup(pyr, coords, offsets=[centre, None, None, None])
    assert torch.equal(got, plain)
    assert torch.equal(centre, before)  # the caller's offsets are not modified


@pytest.mark.parametrize("deform", [False, True])
def test_on_the_fly_equals_all_pairs(deform):
    f1, f2 = rand(2, 16, 8, 12, seed=11), rand(2, 16, 8, 12, seed=12)
    coords = torch.stack([rand(2, 8, 12, seed=13) * 5 + 6, rand(2, 8, 12, seed=14) * 4 + 4], -1)
    offsets = [rand(2, 8, 12, 7, 7, 2, seed=15 + l) for l in range(4)] if deform else None
    a = C.lookup(C.volume_pyramid(C.all_pairs_volume(f1, f2)), coords, offsets=offsets)
    b = C.lookup_on_the_fly(f1, C.feature_pyramid(f2), coords, offsets=offsets)
    assert torch.allclose(a, b, rtol=0, atol=1e-12)  # measured 1.7e-16, float rounding
    pyr = C.volume_pyramid(C.all_pairs_volume(f1, f2))
    va = C.window_variance(pyr[1], coords, 1, 1)
    vb = C.window_variance_on_the_fly(f1, C.feature_pyramid(f2)[1], coords, 1, 1)
    assert torch.allclose(va, vb, rtol=0, atol=1e-12)  # measured 5.2e-18, float rounding


def test_non_finite_points_read_zero():
    vol = torch.ones(1, 1, 1, 4, 4, dtype=D)
    pts = torch.tensor([[[[[float("nan"), 1.0], [float("inf"), 1.0], [1e30, -1e30]]]]], dtype=D)
    assert C.sample_volume(vol, pts).abs().sum() == 0


def test_gaussian_mask_formula_window_and_identity():
    N, h, w, H, W = 1, 2, 3, 12, 14
    vol = rand(N, h, w, H, W, seed=20)
    mean = torch.stack([rand(N, h, w, seed=21) * 2 + 6, rand(N, h, w, seed=22) * 2 + 5], -1)
    cov = 0.5 + torch.rand(N, h, w, 2, generator=torch.Generator().manual_seed(23), dtype=D) * 4
    r, s = 2, 3.0
    out = C.gaussian_mask(vol, mean, cov, radius=r, strength=s, two_pi=6.28)
    for y in range(h):
        for x in range(w):
            mx, my = mean[0, y, x].tolist()
            vx, vy = cov[0, y, x].tolist()
            for Y in range(H):
                for X in range(W):
                    c = float(vol[0, y, x, Y, X])
                    if abs(X - math.floor(mx)) <= r and abs(Y - math.floor(my)) <= r:
                        g = math.exp(-0.5 * ((X - mx) ** 2 / vx + (Y - my) ** 2 / vy)) / (6.28 * math.sqrt(vx * vy))
                        ref = c * (1 + s * g)
                    else:
                        ref = c
                    assert abs(float(out[0, y, x, Y, X]) - ref) < 1e-12  # measured 4.4e-16
    assert torch.equal(C.gaussian_mask(vol, mean, cov, radius=r, strength=0.0), vol)


def test_gaussian_mask_gradcheck():
    N, h, w, H, W = 1, 2, 2, 5, 6
    vol = rand(N, h, w, H, W, seed=30).requires_grad_()
    frac = torch.tensor([0.3, 0.6], dtype=D)
    mean = (torch.tensor([[[[2.0, 1.0], [3.0, 2.0]], [[1.0, 3.0], [4.0, 1.0]]]], dtype=D) + frac).requires_grad_()
    cov = (0.6 + torch.rand(N, h, w, 2, generator=torch.Generator().manual_seed(31), dtype=D)).requires_grad_()
    # finite-difference error measured 3.2e-10 (float64, eps 1e-6)
    assert torch.autograd.gradcheck(
        lambda v, m, c: C.gaussian_mask(v, m, c, radius=1, strength=3.0), (vol, mean, cov),
        atol=4.5e-10, rtol=0)


def test_deformable_lookup_gradcheck():
    N, h, w, H, W = 1, 2, 2, 4, 5
    vol = rand(N, h, w, H, W, seed=40).requires_grad_()
    coords = (torch.tensor([[[[1.0, 1.0], [2.0, 1.0]], [[1.0, 2.0], [3.0, 2.0]]]], dtype=D) + 0.3).requires_grad_()
    g = torch.Generator().manual_seed(41)
    off = (torch.randint(-1, 2, (N, h, w, 3, 3, 2), generator=g).to(D)
           + 0.35 * torch.rand(N, h, w, 3, 3, 2, generator=g, dtype=D)).requires_grad_()
    for border in ("corner", "top_left"):  # finite-difference error measured 7.0e-10 (worst border)
        assert torch.autograd.gradcheck(
            lambda v, c, o: C.lookup([v], c, radius=1, offsets=[o], border=border), (vol, coords, off),
            atol=1e-9, rtol=0)
