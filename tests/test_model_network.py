"""Network shapes at several resolutions, the update operator's pieces, convex upsampling."""

import pytest
import torch

from lgu_recon.model.network import build_network
from lgu_recon.config.model import LGUOptions, NetworkOptions
from lgu_recon.model.update import GradientClip, convex_upsample, scatter_mean, upsample_disparity


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    return {v: build_network(NetworkOptions(variant=v)).eval() for v in ("droid", "lgu")}


@pytest.mark.parametrize("variant,H,W,on_the_fly", [
    ("droid", 64, 64, False), ("droid", 80, 112, True), ("droid", 64, 96, False),
    ("lgu", 64, 64, True), ("lgu", 80, 112, False), ("lgu", 64, 96, False)])
def test_shapes(nets, variant, H, W, on_the_fly):
    net = nets[variant]
    h, w = H // 8, W // 8
    images = torch.randint(0, 256, (2, 3, H, W), dtype=torch.uint8)
    with torch.no_grad():
        f = net.encode_features(images)
        hid, inp = net.encode_context(images)
        assert f.shape == (2, 128, h, w) and hid.shape == inp.shape == (2, 128, h, w)
        assert hid.abs().max() <= 1 and inp.min() >= 0
        ii, jj = torch.tensor([0, 1, 1]), torch.tensor([1, 0, 1])
        state = net.correlation(f[ii], f[jj], on_the_fly=on_the_fly)
        coords = torch.rand(3, h, w, 2) * torch.tensor([w, h]) * 1.2 - 1
        corr, state = net.lookup(state, coords)
        assert corr.shape == (3, 196, h, w)
        out = net.update(hid[ii], inp[ii], corr, torch.randn(3, 4, h, w) * 100, ii)
    assert out.net.shape == (3, 128, h, w)
    assert out.delta.shape == out.weight.shape == (3, h, w, 2)
    assert out.eta.shape == (2, h, w) and out.upmask.shape == (2, 576, h, w)
    assert out.frames.tolist() == [0, 1]
    assert ((out.weight > 0) & (out.weight < 1)).all() and (out.eta > 0).all()
    for t in out:
        assert torch.isfinite(t.float()).all()


def test_too_small_grid_is_refused(nets):
    f = torch.randn(1, 128, 4, 8)
    with pytest.raises(ValueError, match="at least 8x8"):
        nets["droid"].correlation(f, f)


def test_lgu_options_change_the_volume():
    torch.manual_seed(1)
    f1, f2 = torch.randn(1, 128, 8, 8), torch.randn(1, 128, 8, 8)
    base = build_network(NetworkOptions(variant="lgu")).eval()
    sd = base.state_dict()
    off = build_network(NetworkOptions(variant="lgu", lgu=LGUOptions(gaussian_strength=0.0))).eval()
    off.load_state_dict(sd)
    with torch.no_grad():
        masked = base.correlation(f1, f2).levels[0]
        plain = off.correlation(f1, f2).levels[0]
    assert not torch.allclose(masked, plain)
    # measured 0; the tolerance is float32 rounding of a 128-term sum
    assert torch.allclose(plain, (f1.flatten(2).transpose(1, 2) @ f2.flatten(2)).view(1, 8, 8, 8, 8) / 16,
                          rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError):
        LGUOptions(border="zeros")
    up = LGUOptions.upstream(before_2024_11_27=True)
    assert (up.gaussian_radius, up.theta_radius, up.border, up.decay_level1_offsets) == (6, 2, "top_left", True)


def test_decaying_offsets_flag():
    torch.manual_seed(2)
    opts = NetworkOptions(variant="lgu", lgu=LGUOptions(decay_level1_offsets=True))
    net = build_network(opts).eval()
    with torch.no_grad():
        torch.nn.init.normal_(net.ofs_residual.weight, std=0.1)
        f = torch.randn(2, 128, 8, 8)
        state = net.correlation(f[:1], f[1:])
        coords = torch.rand(1, 8, 8, 2) * 7
        first = state.offsets[1].abs().sum()
        _, state = net.lookup(state, coords)
        _, state = net.lookup(state, coords)
    assert state.offsets[1].abs().sum() < 0.38 * first  # shrinks with every lookup: measured 0.26
    keep = build_network(NetworkOptions(variant="lgu")).eval()
    keep.load_state_dict(net.state_dict())
    with torch.no_grad():
        s = keep.correlation(f[:1], f[1:])
        _, s2 = keep.lookup(s, coords)
    assert torch.equal(s2.offsets[1], s.offsets[1])


def test_gradient_clip_zeroes_large_and_nan():
    x = torch.zeros(4, requires_grad=True)
    y = GradientClip()(x)
    y.backward(torch.tensor([0.005, -0.02, float("nan"), -0.01]))
    assert x.grad.tolist() == pytest.approx([0.005, 0.0, 0.0, -0.01])


def test_scatter_mean():
    x = torch.tensor([[1.0], [3.0], [10.0]])
    assert scatter_mean(x, torch.tensor([1, 1, 0]), 2).tolist() == [[10.0], [2.0]]


def test_convex_upsampling():
    B, h, w = 2, 3, 4
    data = torch.randn(B, h, w, 1)
    mask = torch.randn(B, 576, h, w)
    up = convex_upsample(data, mask)
    assert up.shape == (B, 24, 32, 1)
    # measured 2.4e-7 (one float32 ulp of 3.0)
    assert torch.allclose(convex_upsample(torch.full((B, h, w, 2), 3.0), torch.zeros(B, 576, h, w))[:, 8:16, 8:24],
                          torch.full((B, 8, 16, 2), 3.0), rtol=0, atol=1e-6)
    # a mask that picks the centre neighbour copies each grid value into its 8x8 block
    centre = torch.full((B, 9, 8, 8, h, w), -1e4)
    centre[:, 4] = 1e4
    disp = torch.rand(B, h, w)
    nearest = disp.repeat_interleave(8, 1).repeat_interleave(8, 2)
    # measured 0 here and below, float32 rounding
    assert torch.allclose(upsample_disparity(disp, centre.view(B, 576, h, w)), nearest, rtol=0,
                          atol=1e-6)
    # a mask that picks the right-hand neighbour (k = 5: row 1, column 2) of sub-pixel (a=2, b=7)
    pick = torch.full((B, 9, 8, 8, h, w), -1e4)
    pick[:, 4] = 1e4
    pick[:, 4, 2, 7] = -1e4
    pick[:, 5, 2, 7] = 1e4
    out = upsample_disparity(disp, pick.view(B, 576, h, w))
    assert torch.allclose(out[:, 8 * 1 + 2, 8 * 1 + 7], disp[:, 1, 2], rtol=0, atol=1e-6)
    # zero padding at the border
    assert torch.allclose(out[:, 8 * 1 + 2, 8 * 3 + 7], torch.zeros(B), rtol=0, atol=1e-6)
