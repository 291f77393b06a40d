"""The trajectory filler's starting point for a frame between two keyframes: the pose
interpolated in time, and a depth from the frame's sensor or the keyframe nearer in time."""

import torch

from lgu_recon.geometry import se3
from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.slam.filler import bracket, initial_disparity, interpolate_pose

H, W = 64, 96


def test_interpolation_follows_the_geodesic_in_time():
    p0 = se3.identity((), dtype=torch.float64)
    xi = torch.tensor([0.4, -0.2, 0.1, 0.0, 0.3, 0.0], dtype=torch.float64)
    p1 = se3.exp(xi)
    assert torch.allclose(interpolate_pose(p0, p1, 1.0, 3.0, 1.0), p0)
    assert torch.allclose(interpolate_pose(p0, p1, 1.0, 3.0, 3.0), p1)
    half = interpolate_pose(p0, p1, 1.0, 3.0, 2.0)
    assert torch.allclose(se3.log(half), xi / 2, atol=1e-12)
    assert torch.allclose(interpolate_pose(p0, p1, 2.0, 2.0, 2.0), p0)  # no time between them


def test_bracket_finds_the_keyframes_around_a_time():
    times = torch.tensor([0.0, 1.0, 2.5], dtype=torch.float64)
    assert bracket(times, 0.5) == (0, 1)
    assert bracket(times, 1.0) == (1, 2)  # at a keyframe: it and the next
    assert bracket(times, 2.0) == (1, 2)
    assert bracket(times, 3.0) == (2, 2)  # after the last: the last twice


def test_filled_depth_is_the_sensors_else_the_nearer_keyframes():
    buf = KeyframeBuffer(3, (H, W), torch.tensor([80.0, 80.0, 47.5, 31.5]), BLOCKS)
    for k, t in enumerate((0.0, 1.0)):
        buf.append(k, t, torch.zeros(3, H, W, dtype=torch.uint8), {})
    h, w = buf.grid_size
    buf.disps[0] = torch.linspace(0.2, 0.4, w).expand(h, w)
    buf.disps[1] = 0.75
    assert torch.equal(initial_disparity(buf, 0, 1, 0.4, None), buf.disps[0])
    assert torch.equal(initial_disparity(buf, 0, 1, 0.6, None), buf.disps[1])
    sens = torch.zeros(h, w)
    sens[:, : w // 2] = 0.25  # the sensor sees the left half only
    got = initial_disparity(buf, 0, 1, 0.6, sens)
    assert torch.equal(got[:, : w // 2], sens[:, : w // 2])
    assert torch.equal(got[:, w // 2:], buf.disps[1][:, w // 2:])
    got[:] = 0  # a copy: the keyframe's map is left alone
    assert float(buf.disps[1].min()) == 0.75
