"""The trajectory filler: its starting point for a frame between two keyframes (the pose
interpolated in time, and a depth from the frame's sensor or the keyframe nearer in time), and
a frame placed with its own sensor depth."""

import numpy as np
import torch

from lgu_recon.geometry import se3
from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.slam.filler import bracket, fill_trajectory, initial_disparity, interpolate_pose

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
        buf.append(k, t, {})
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


def _filled_errors(with_depth: bool, depth_weight: float = 0.0, coarse: bool = False,
                   tolerance: float = 0.0) -> np.ndarray:
    """Translation errors (m) of frames 1-5 of the room filled between keyframes 0 and 6 whose
    depth is 15 % too near (a keyframe map the BA got wrong), the filled frames carrying their
    true sensor depth or none; ``depth_weight`` that of the point-to-plane term; ``coarse``: by
    the flow at half resolution (:meth:`ClassicalMatcher.for_filling`, ``filler.flow_scale``);
    ``tolerance`` the filler's (0: all six updates)."""
    from lgu_recon import synthetic
    from lgu_recon.config.options import BAOptions
    from lgu_recon.geometry import se3
    from lgu_recon.matchers.classical import ClassicalMatcher
    from lgu_recon.slam.system import sensor_disparity

    seq = synthetic.render_sequence(n_frames=7, size=(240, 320), seed=0)
    matcher = ClassicalMatcher().for_filling(0.5 if coarse else 1.0)
    buf = KeyframeBuffer(16, (240, 320), torch.as_tensor(seq.intrinsics, dtype=torch.float32), matcher.grid)
    w2c = se3.inv(torch.as_tensor(seq.poses_c2w, dtype=torch.float32))
    images = [torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1).contiguous() for im in seq.images]
    sens = [sensor_disparity(d, buf.grid, "cpu", torch.float32) for d in seq.depths]
    for k in (0, 6):
        slot = buf.append(k, float(seq.timestamps[k]), matcher.features(images[k]), sens[k])
        buf.poses[slot] = w2c[k]
        buf.disps[slot] = sens[k] * 1.15
    frames = [(k, float(seq.timestamps[k])) for k in range(7)]
    out, _ = fill_trajectory(buf, matcher, frames, lambda k: (images[k], sens[k] if with_depth else None),
                             iters=6, ba=BAOptions(depth_weight=depth_weight), chunk=8,
                             tolerance=tolerance)
    centres = se3.inv(out)[:, :3].numpy()
    return np.linalg.norm(centres - seq.poses_c2w[:, :3], axis=1)[1:6]


def test_filled_frames_are_placed_with_their_own_depth():
    """A filled frame with sensor depth is measured against its keyframes both ways, its own
    depth in the edges from it: the keyframes' wrong depth moves it less.  Measured mean error
    11.2 mm, 0.63 of the 17.7 mm without sensor depth; with the sensor depth only as the seed
    of the flow (edges from the keyframes alone) 17.0 mm, 0.96."""
    own, without = _filled_errors(True), _filled_errors(False)
    assert own.mean() < 0.0168, own
    assert own.mean() < 0.95 * without.mean(), (own, without)


def test_the_filling_matchers_half_resolution_flow_places_frames_as_well():
    """``filler.flow_scale: 0.5``, the flow at half the tracking resolution (a quarter of the
    pixels), places these frames as well: measured mean error 7.9 mm, against 11.2 mm at full
    resolution (on examples/room end to end it costs accuracy, see FillerConfig)."""
    assert _filled_errors(True, coarse=True).mean() < 0.0118
    from lgu_recon.config.options import ClassicalOptions
    from lgu_recon.matchers.classical import ClassicalMatcher
    for scale, filling in ((1.0, 0.5), (0.5, 0.25), (0.25, 0.25)):
        assert ClassicalMatcher(ClassicalOptions(remeasure=1.0, scale=scale)).for_filling(0.5).options.scale == filling
    same = ClassicalMatcher()
    assert same.for_filling(1.0) is same


def test_filling_stops_once_an_update_moves_nothing(monkeypatch):
    """With a tolerance of 1e-3 grid px the chunk takes 2 of its 6 updates here (measured; 2-3
    on the room's 400-frame walk and KITTI 07, where the first moves the reprojection 0.5-1.5
    grid px, the second ~0.01, the third under 1e-4) and places the frames where all six do
    (measured 2.3e-8 m apart: round-off)."""
    from lgu_recon.slam.graph import FactorGraph

    calls = []
    update = FactorGraph.update
    monkeypatch.setattr(FactorGraph, "update", lambda self, *a, **k: calls.append(1) or update(self, *a, **k))
    early = _filled_errors(True, tolerance=1e-3)
    stopped = len(calls)
    calls.clear()
    full = _filled_errors(True)
    assert len(calls) == 6 and stopped <= 3, stopped
    assert np.abs(early - full).max() < 1e-6, (early, full)


def test_filled_frames_meet_their_keyframes_surfaces():
    """With the point-to-plane term, the filled frames' sensor depth is also aligned with the
    keyframes' sensor depth, which the keyframes' wrong maps do not enter: measured mean error
    7.5 mm, 0.67 of the 11.2 mm of the flow alone."""
    own = _filled_errors(True, depth_weight=3.0)
    assert own.mean() < 0.0113, own
    assert own.mean() < 0.8 * _filled_errors(True).mean()
