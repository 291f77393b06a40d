"""The grid conventions: intrinsics, induced flow of a known motion, depth sampling and upsampling
positions, and the training unroll and the runtime network matcher on one grid."""

import pytest
import torch
import torch.nn.functional as F

from lgu_recon.geometry import projective, se3
from lgu_recon.geometry.grid import BLOCKS, NETWORK, Grid
from lgu_recon.matchers.classical import ClassicalMatcher
from lgu_recon.matchers.network import NetworkMatcher
from lgu_recon.model.network import build_network
from lgu_recon.config.model import NetworkOptions
from lgu_recon.recon import depth as dense
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.slam.system import sensor_disparity
from lgu_recon.train.unroll import unroll

D = torch.float64
K = torch.tensor([120.0, 110.0, 63.7, 47.2], dtype=D)  # working intrinsics of a 96x128 image
H, W = 96, 128


def test_each_matcher_declares_its_grid():
    assert NetworkMatcher.grid == NETWORK == Grid(8, 0.0)
    assert ClassicalMatcher.grid == BLOCKS == Grid(8, 3.5)


def test_grid_intrinsics():
    torch.testing.assert_close(NETWORK.intrinsics(K), K / 8)  # upstream DROID-SLAM
    torch.testing.assert_close(BLOCKS.intrinsics(K), torch.tensor([15.0, 13.75, 7.525, 5.4625], dtype=D))


def _working_projection(grid: Grid, depth: float, T_ji: torch.Tensor) -> torch.Tensor:
    """Where the grid pixels of frame i land in frame j, in grid pixels, projected at the working
    resolution: grid pixel -> working pixel -> 3D at ``depth`` -> frame j -> working -> grid."""
    h, w = grid.size((H, W))
    uv = projective.coords_grid(h, w, dtype=D)
    x, y = grid.to_working(uv[..., 0]), grid.to_working(uv[..., 1])
    fx, fy, cx, cy = K
    pts = torch.stack([(x - cx) / fx * depth, (y - cy) / fy * depth, torch.full_like(x, depth)], -1)
    q = se3.act(T_ji[None], pts.reshape(-1, 3)).reshape(h, w, 3)
    xj, yj = fx * q[..., 0] / q[..., 2] + cx, fy * q[..., 1] / q[..., 2] + cy
    return torch.stack([grid.to_grid(xj), grid.to_grid(yj)], -1)


@pytest.mark.parametrize("grid", [NETWORK, BLOCKS], ids=["network", "blocks"])
def test_induced_flow_of_a_known_motion(grid):
    depth = 3.0
    poses = torch.stack([se3.identity((), dtype=D), se3.exp(torch.tensor([0.1, -0.05, 0.2, 0.02, -0.03, 0.05], dtype=D))])
    h, w = grid.size((H, W))
    disps = torch.full((2, h, w), 1.0 / depth, dtype=D)
    ii, jj = torch.tensor([0]), torch.tensor([1])
    truth = _working_projection(grid, depth, se3.compose(poses[1], se3.inv(poses[0])))
    coords = projective.projective_transform(poses, disps, grid.intrinsics(K), ii, jj).coords[0]
    torch.testing.assert_close(coords, truth, atol=1e-9, rtol=0)
    # the other convention's intrinsics put the principal point 0.44 grid px off: a visible error
    other = BLOCKS if grid == NETWORK else NETWORK
    wrong = projective.projective_transform(poses, disps, other.intrinsics(K), ii, jj).coords[0]
    assert (wrong - truth).abs().max() > 0.01


def test_depth_sampling_positions():
    ys, xs = torch.meshgrid(torch.arange(H, dtype=D), torch.arange(W, dtype=D), indexing="ij")
    ramp = 0.5 + 0.01 * xs + 0.002 * ys  # affine: a box mean is its value at the box centre
    for grid in (NETWORK, BLOCKS):
        h, w = grid.size((H, W))
        u = projective.coords_grid(h, w, dtype=D)
        at = 0.5 + 0.01 * grid.to_working(u[..., 0]) + 0.002 * grid.to_working(u[..., 1])
        pooled = grid.pool(ramp, torch.ones(H, W, dtype=torch.bool))
        torch.testing.assert_close(pooled[1:-1, 1:-1], at[1:-1, 1:-1], atol=1e-12, rtol=0)
    # point samples: DROID's 3::8 under the block centres, 8u under the network's grid
    assert torch.equal(BLOCKS.pick(xs)[0], torch.arange(3, W, 8, dtype=D))
    assert torch.equal(NETWORK.pick(xs)[0], torch.arange(0, W, 8, dtype=D))


def test_sensor_depth_follows_the_grid():
    depth = torch.zeros(H, W, dtype=torch.float32)
    depth[:, 40:] = 2.0  # valid from column 40 on
    for grid, first in ((BLOCKS, 5), (NETWORK, 5)):
        disp = sensor_disparity(depth.numpy(), grid, "cpu", torch.float32)
        cols = (disp[0] > 0).nonzero()[:, 0]
        assert int(cols[0]) == first and torch.allclose(disp[0, first:], torch.tensor(0.5))
    # column 40 is the first pixel of block 5 (BLOCKS: all valid) and the middle of the network
    # grid pixel 5's box 36..44 (half valid, which is enough); pixel 4's box 28..36 has none
    depth[:, 40] = 0.0  # now the network's box of pixel 5 is under half valid, block 5 is not
    assert sensor_disparity(depth.numpy(), NETWORK, "cpu", torch.float32)[0, 5] == 0
    assert sensor_disparity(depth.numpy(), BLOCKS, "cpu", torch.float32)[0, 5] > 0


def test_upsampling_puts_grid_values_at_their_working_pixels():
    for grid in (NETWORK, BLOCKS):
        h, w = grid.size((H, W))
        u = projective.coords_grid(h, w, dtype=D)
        plane = lambda x, y: 0.5 + 0.004 * x - 0.003 * y  # noqa: E731
        disps = plane(grid.to_working(u[..., 0]), grid.to_working(u[..., 1]))[None]
        ys, xs = torch.meshgrid(torch.arange(H, dtype=D), torch.arange(W, dtype=D), indexing="ij")
        truth = plane(xs, ys)
        inner = (slice(None), slice(8, -8), slice(8, -8))
        image = torch.full((1, 3, H, W), 0.5, dtype=D)  # no colour edges: the fit is exact on a plane
        for up in (dense.bilinear_upsample(disps, grid), dense.joint_bilateral_upsample(disps, image, grid)):
            torch.testing.assert_close(up[inner], truth.expand(1, H, W)[inner], atol=1e-9, rtol=0)
    # under the block centres, bilinear is torch's align_corners=False interpolation
    disps = torch.rand(2, 6, 8, dtype=D)
    torch.testing.assert_close(dense.bilinear_upsample(disps, BLOCKS),
                               F.interpolate(disps[:, None], scale_factor=8, mode="bilinear")[:, 0])


@pytest.mark.parametrize("variant", ["droid", "lgu"])
def test_training_unroll_and_runtime_matcher_agree(variant):
    """One clip through the training unroll and through the SLAM's buffer and network matcher:
    the same reprojection (induced flow) and the same revised targets."""
    torch.manual_seed(0)
    net = build_network(NetworkOptions(variant=variant)).eval()
    Hc, Wc = 128, 160  # the network needs 16 grid pixels a side
    g = torch.Generator().manual_seed(1)
    base = torch.randint(0, 256, (3, Hc, Wc + 16), generator=g, dtype=torch.uint8)
    images = torch.stack([base[:, :, 8 * k:8 * k + Wc] for k in range(2)]).contiguous()
    intr = torch.tensor([140.0, 140.0, 79.5, 63.5])
    poses = torch.stack([se3.identity(()), se3.exp(torch.tensor([-0.1, 0.02, 0.05, 0.01, 0.02, -0.01]))])
    h, w = NETWORK.size((Hc, Wc))
    disps = 0.3 + 0.1 * torch.rand(2, h, w, generator=g)
    ii, jj = torch.tensor([0, 1]), torch.tensor([1, 0])
    with torch.no_grad():
        it = unroll(net, images, intr, poses, disps, ii, jj, iters=1).iterations[0]
        start = projective.projective_transform(poses, disps, NETWORK.intrinsics(intr), ii, jj).coords

    matcher = NetworkMatcher(net)
    buf = KeyframeBuffer(4, (Hc, Wc), intr, matcher.grid)
    for k in range(2):
        buf.append(k, float(k), matcher.features(images[k]))
        buf.poses[k], buf.disps[k] = poses[k], disps[k]
    coords = buf.reproject(ii, jj).coords
    torch.testing.assert_close(coords, start, atol=1e-5, rtol=0)
    out = matcher.match(buf, ii, jj, coords)
    torch.testing.assert_close(out.targets, it.target, atol=1e-5, rtol=0)
