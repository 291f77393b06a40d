"""Tracks measured in the images: the depth prior's splat, the prediction into the next frame,
Lucas-Kanade from it, and the export images' camera.  Truth: the synthetic room's poses, depth
and true correspondences."""

import dataclasses

import numpy as np
import pytest
import torch

from lgu_recon import synthetic as syn
from lgu_recon.config.options import TrackOptions
from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.io.export import ExportView, check_export_size, export_view, to_working
from lgu_recon.recon import tracks
from helpers.oracle import ground_truth_inputs

SIZE = (120, 160)


@pytest.fixture(scope="module")
def scene():
    return syn.render_sequence(n_frames=8, size=SIZE, seed=2)


def test_depth_prior_of_a_keyframe_is_its_own_depth(scene):
    result, seq = ground_truth_inputs(scene, np.array([0, 4]), metric=True)
    c2w = torch.as_tensor(result.keyframe_poses_c2w)
    prior = tracks.depth_priors(c2w, result.keyframe_disps, BLOCKS, torch.as_tensor(seq.intrinsics),
                                c2w, torch.tensor([0, 1])).numpy()
    own = 1.0 / result.keyframe_disps.double().numpy()
    hit = np.isfinite(own)
    # the splat of a keyframe into itself lands each grid pixel on itself
    np.testing.assert_allclose(prior[hit], own[hit], rtol=1e-9)


def test_depth_prior_of_a_frame_between_keyframes(scene):
    result, seq = ground_truth_inputs(scene, np.array([0, 6]), metric=True)
    poses = torch.as_tensor(scene.poses_c2w[[2]])
    prior = tracks.depth_priors(torch.as_tensor(result.keyframe_poses_c2w), result.keyframe_disps,
                                BLOCKS, torch.as_tensor(seq.intrinsics), poses, torch.tensor([0]))[0]
    true = BLOCKS.pick(torch.as_tensor(scene.depths[2])).numpy()
    rel = np.abs(prior.numpy() / true - 1)
    # measured median 0.033, 90th percentile 0.215: the splat rounds to grid pixels (8 working
    # pixels, a few % of depth on a slanted wall) and is wrong at depth edges; a prior for
    # Lucas-Kanade's start, which only needs to be in its basin
    assert np.median(rel) < 0.05 and np.percentile(rel, 90) < 0.32, (np.median(rel), np.percentile(rel, 90))


def test_prediction_is_the_true_correspondence(scene):
    """With the true depth, the prediction of a pixel into another frame is exactly the renderer's
    projection of the surface point it sees."""
    uv = np.array([[20.0, 30.0], [80.5, 60.25], [140.0, 100.0]])
    col, row = uv.round().astype(int).T
    depth = scene.depths[1][row, col]
    got, ahead = tracks.predict(uv, depth, np.asarray(scene.intrinsics), scene.poses_c2w[1],
                                _w2c(scene.poses_c2w[3]))
    xyz = syn.backproject(scene.depths[1], scene.c2w_matrices()[1], scene.intrinsics)[row, col]
    fx, fy, cx, cy = scene.intrinsics
    # the ray through uv, not through the pixel centre: shift xyz along the image plane
    want, _ = syn.project(_ray_point(uv, depth, scene.intrinsics, scene.c2w_matrices()[1]),
                          scene.c2w_matrices()[3], scene.intrinsics)
    assert ahead.all()
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert xyz.shape == (3, 3)


def _w2c(c2w):
    from lgu_recon.geometry import se3

    return se3.inv(torch.as_tensor(c2w)).numpy()


def _ray_point(uv, depth, intrinsics, T):
    fx, fy, cx, cy = intrinsics
    cam = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], 1) * depth[:, None]
    return cam @ T[:3, :3].T + T[:3, 3]


def test_measured_tracks_follow_the_true_flow(scene):
    """Tracks over the room with the true poses and depth as the prior: each observation after a
    track's first is within a pixel of the true correspondence of the first."""
    T = scene.c2w_matrices()

    def depth_of(n, uv):
        col, row = np.clip(np.rint(uv), 0, [SIZE[1] - 1, SIZE[0] - 1]).astype(int).T
        return scene.depths[n][row, col]

    obs, rgb = tracks.measure_tracks(iter(scene.images), scene.poses_c2w, np.asarray(scene.intrinsics),
                                     depth_of, TrackOptions(), None)
    assert len(obs) == len(rgb) and (obs.lengths() >= 2).all()
    first = np.unique(obs.point, return_index=True)[1]
    errors = []
    for p, i in zip(obs.point[first], first):
        rows = np.flatnonzero(obs.point == p)
        uv0, n0 = obs.uv[i], obs.image[i]
        xyz = _ray_point(uv0[None], depth_of(n0, uv0[None]), scene.intrinsics, T[n0])
        for r in rows[1:]:
            want, _ = syn.project(xyz, T[obs.image[r]], scene.intrinsics)
            errors.append(np.linalg.norm(obs.uv[r] - want[0]))
    errors = np.asarray(errors)
    # measured median 0.33 px, 75th percentile 0.74 px (160x120: texture aliasing, drift)
    assert np.median(errors) < 0.47 and np.percentile(errors, 75) < 1.1, \
        (np.median(errors), np.percentile(errors, 75))
    first_colour = rgb[first[0]]
    col, row = np.rint(obs.uv[first[0]]).astype(int)
    np.testing.assert_array_equal(first_colour, scene.images[obs.image[first[0]]][row, col])


def test_export_view_scales_with_the_pixel_centre_convention(scene):
    _, seq = ground_truth_inputs(scene, np.array([0, 4]), metric=False)
    seq.original_size = (240, 320)
    c = seq.calibration
    assert (c.cx, c.cy) == (79.5, 59.5)  # the working images are these images at half size
    seq.calibration = dataclasses.replace(c, fx=2 * c.fx, fy=2 * c.fy, cx=159.5, cy=119.5)
    full = export_view(seq, "full")
    assert full.size == (240, 320) and full.scale == 1.0
    half = export_view(seq, "160")
    assert half.size == (120, 160)
    np.testing.assert_allclose(half.intrinsics[2:], [(159.5 + 0.5) * 0.5 - 0.5, (119.5 + 0.5) * 0.5 - 0.5])
    working = export_view(seq, "working")
    assert working.scale is None and working.size == seq.size
    # the export pixel of a ray maps to the working pixel of the same ray
    uv = np.array([[0.0, 0.0], [319.0, 239.0]])
    np.testing.assert_allclose(to_working(full, seq.intrinsics, uv),
                               [[-0.25, -0.25], [159.25, 119.25]], atol=1e-9)
    seq.image_paths = [None] * len(seq)  # video: only the working images exist
    video = export_view(seq, "full")
    assert video.scale is None and "video" in video.note
    assert isinstance(video, ExportView)


@pytest.mark.parametrize("value", ["fullres", "0", "-5", ""])
def test_bad_export_size_is_named(value):
    with pytest.raises(ValueError, match="export size"):
        check_export_size(value)
