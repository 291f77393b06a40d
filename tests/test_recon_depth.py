"""Dense depth: upsampling under the grid convention, convex masks, depth export."""

import cv2
import numpy as np
import pytest
import torch

from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.recon import depth as dense

H, W = 48, 64
h, w = H // 8, W // 8


def _plane_disp(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Inverse depth of a slanted plane: affine in the pixel."""
    return 0.5 + 0.004 * x - 0.003 * y


def _grid_plane() -> torch.Tensor:
    """The plane sampled at the block centres ``8u + 3.5`` (the grid convention), ``(1, h, w)``."""
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64),
                          torch.arange(w, dtype=torch.float64), indexing="ij")
    return _plane_disp(8 * u + 3.5, 8 * v + 3.5)[None]


def _full_plane() -> torch.Tensor:
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float64),
                          torch.arange(W, dtype=torch.float64), indexing="ij")
    return _plane_disp(x, y)[None]


def test_bilinear_is_exact_on_a_plane_inside_the_block_centres():
    up = dense.bilinear_upsample(_grid_plane(), BLOCKS)
    inner = (slice(None), slice(4, H - 4), slice(4, W - 4))  # between the outermost block centres
    torch.testing.assert_close(up[inner], _full_plane()[inner], atol=1e-12, rtol=0)  # measured 2.2e-16


def test_bilateral_keeps_a_plane_whatever_the_texture():
    rng = np.random.default_rng(0)
    image = torch.from_numpy(rng.random((1, 3, H, W)))  # colour weights all over the place
    up = dense.joint_bilateral_upsample(_grid_plane(), image, BLOCKS)
    inner = (slice(None), slice(4, H - 4), slice(4, W - 4))
    # first-order fit: exact up to the slope ridge where the weights leave the taps collinear
    rel = ((up[inner] - _full_plane()[inner]).abs() / _full_plane()[inner])
    assert rel.max() < 3.1e-3 and rel.median() < 6.8e-5  # measured 2.09e-3 and 4.56e-5
    # uniform colour: exactly bilinear, borders included
    flat = torch.full((1, 3, H, W), 0.5, dtype=torch.float64)
    torch.testing.assert_close(dense.joint_bilateral_upsample(_grid_plane(), flat, BLOCKS),
                               dense.bilinear_upsample(_grid_plane(), BLOCKS), atol=1e-12, rtol=0)  # measured 5.9e-14


def test_bilateral_follows_a_colour_edge_at_a_depth_step():
    # left half near (disp 1), right half far (disp 0.25); the colour edge sits on the depth edge
    # inside a block, so the straddling block's mean is mixed
    x = torch.arange(W, dtype=torch.float64)
    edge = 28  # inside block 3 (pixels 24..31)
    truth = torch.where(x < edge, 1.0, 0.25).expand(H, W)[None]
    grid = truth.reshape(1, h, 8, w, 8).mean((2, 4))
    image = torch.where(x < edge, 0.9, 0.1).expand(1, 3, H, W).clone()
    err_bilinear = (dense.bilinear_upsample(grid, BLOCKS) - truth).abs().mean()
    err_bilateral = (dense.joint_bilateral_upsample(grid, image, BLOCKS) - truth).abs().mean()
    # measured: bilinear 0.047; bilateral 0, the weights across the edge being exp(-43) (float
    # rounding)
    assert err_bilateral < 1e-12 and err_bilinear > 0.031


def test_invalid_taps_are_ignored():
    grid = _grid_plane().clone()
    grid[0, 2, 3] = 0.0
    image = torch.full((1, 3, H, W), 0.5, dtype=torch.float64)
    for up in (dense.bilinear_upsample(grid, BLOCKS), dense.joint_bilateral_upsample(grid, image, BLOCKS)):
        assert (up > 0).all()
        # no zero leaks into the pixels around the hole
        assert up[0, 16:24, 24:32].min() > 0.35  # measured 0.516 (bilinear), 0.527 (bilateral)
    assert (dense.bilinear_upsample(torch.zeros(1, h, w), BLOCKS) == 0).all()


def test_smooth_mask_drops_blocks_next_to_a_step():
    grid = torch.ones(1, h, w)
    grid[:, :, 4:] = 0.5
    mask = dense.smooth_mask(grid, 1.3, BLOCKS)
    assert mask.shape == (1, H, W)
    assert mask[0, :, :24].all() and mask[0, :, 48:].all()
    assert not mask[0, :, 24:40].any()  # blocks 3 and 4 see both sides
    assert dense.smooth_mask(grid, 2.5, BLOCKS).all()


def test_convex_upsample_layout():
    disps = torch.rand(2, h, w, dtype=torch.float64) + 0.1
    # a one-hot mask on tap 4 (the block itself) is nearest-block upsampling
    mask = torch.full((2, 9, 8, 8, h, w), -1e4, dtype=torch.float64)
    mask[:, 4] = 0
    up = dense.convex_upsample(disps, mask.reshape(2, 576, h, w))
    torch.testing.assert_close(up, disps.repeat_interleave(8, 1).repeat_interleave(8, 2))
    # tap 5 (right neighbour) for pixel (py, px) = (2, 7) only, elsewhere tap 4
    mask[:, 5, 2, 7] = 1e4
    up = dense.convex_upsample(disps, mask.reshape(2, 576, h, w))
    torch.testing.assert_close(up[:, 8 * 1 + 2, 8 * 3 + 7], disps[:, 1, 4])
    torch.testing.assert_close(up[:, 8 * 1 + 2, 8 * 3 + 6], disps[:, 1, 3])
    # uniform weights: the 3x3 mean (zero padded)
    up = dense.convex_upsample(disps, torch.zeros(2, 576, h, w, dtype=torch.float64))
    mean = torch.nn.functional.avg_pool2d(disps[:, None], 3, 1, 1, count_include_pad=True)[:, 0]
    torch.testing.assert_close(up[:, ::8, ::8], mean, atol=1e-12, rtol=0)  # measured 3.3e-16


def test_png_scale():
    assert dense.png_depth_scale(10.0, metric=True) == 1000.0
    assert dense.png_depth_scale(80.0, metric=True) == 819.0
    scale = dense.png_depth_scale(3.21, metric=False)
    assert 3.21 * scale <= 65535 < 3.21 * scale * 1.01


@pytest.mark.parametrize("fmt", ["png", "npy"])
def test_save_depth_maps_round_trip(tmp_path, fmt):
    rng = np.random.default_rng(1)
    depths = rng.uniform(0.5, 4.0, (2, H, W)).astype(np.float32)
    depths[0, :3] = 0
    info = dense.save_depth_maps(tmp_path / "depth", ["a", "b"], depths, fmt, metric=False)
    assert info["count"] == 2
    assert sorted(p.name for p in (tmp_path / "depth").iterdir()) == [f"a.{fmt}", f"b.{fmt}"]
    if fmt == "npy":
        np.testing.assert_array_equal(np.load(tmp_path / "depth" / "a.npy"), depths[0])
        return
    stored = cv2.imread(str(tmp_path / "depth" / "a.png"), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint16 and stored.shape == (H, W)
    back = stored / info["scale"]
    # measured 0.4998 of a step: the bound is the half-step quantisation itself
    np.testing.assert_allclose(back, depths[0], atol=0.51 / info["scale"])
    assert (stored[:3] == 0).all()
