"""Tracks measured in the images: the depth prior's splat, the prediction into the next frame,
Lucas-Kanade from it, and the export images and their camera.  Truth: the synthetic room's poses, depth
and true correspondences."""

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from lgu_recon import synthetic as syn
from lgu_recon.config.options import TrackOptions
from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.io.export import (ExportView, check_export_size, export_view, to_working,
                                 to_working_intrinsics)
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
    got, ahead = tracks.predict(uv, depth, np.asarray(scene.intrinsics), _relative(scene, 3, 1))
    xyz = syn.backproject(scene.depths[1], scene.c2w_matrices()[1], scene.intrinsics)[row, col]
    fx, fy, cx, cy = scene.intrinsics
    # the ray through uv, not through the pixel centre: shift xyz along the image plane
    want, _ = syn.project(_ray_point(uv, depth, scene.intrinsics, scene.c2w_matrices()[1]),
                          scene.c2w_matrices()[3], scene.intrinsics)
    assert ahead.all()
    np.testing.assert_allclose(got, want, atol=1e-9)
    assert xyz.shape == (3, 3)


def _ray_point(uv, depth, intrinsics, T):
    fx, fy, cx, cy = intrinsics
    cam = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], 1) * depth[:, None]
    return cam @ T[:3, :3].T + T[:3, 3]


def _true_prior(scene, step: int = 1) -> tracks.DepthPrior:
    """The true depth on a lattice of every ``step``-th pixel."""
    return tracks.DepthPrior(np.asarray(scene.depths)[:, ::step, ::step], np.zeros(2), np.full(2, float(step)))


def _relative(scene, t, a):
    T = scene.c2w_matrices()
    return np.linalg.inv(T[t]) @ T[a]


def _field(prior: tracks.DepthPrior, n: int, intrinsics, t_from_n, size) -> np.ndarray:
    """The warp field ``(2, H, W)`` of frame ``n``'s pixels into the frame at ``t_from_n``."""
    warp = tracks.Warp.of(prior, prior.rays(intrinsics), prior.extended()[n], intrinsics, t_from_n)
    return warp.field(*tracks.Warp.axes(prior, size))


def test_warp_field_is_the_true_correspondence(scene):
    """With the true depth on every pixel, the warp of frame 1's pixels into frame 5 is the
    renderer's projection of the surface point each one sees."""
    field = _field(_true_prior(scene), 1, np.asarray(scene.intrinsics), _relative(scene, 5, 1), SIZE)
    rows, cols = np.mgrid[0:SIZE[0]:7, 0:SIZE[1]:7]
    uv = np.stack([cols.ravel(), rows.ravel()], 1).astype(np.float64)
    xyz = _ray_point(uv, scene.depths[1][rows.ravel(), cols.ravel()], scene.intrinsics,
                     scene.c2w_matrices()[1])
    want, _ = syn.project(xyz, scene.c2w_matrices()[5], scene.intrinsics)
    np.testing.assert_allclose(field[:, rows.ravel(), cols.ravel()].T, want, atol=2e-3)


def test_warp_field_extrapolates_beyond_the_lattice():
    """A wall facing the camera, the camera sliding along it: the warp is a shift of the same
    amount everywhere, also at the pixels beyond the outermost lattice points (a lattice of
    every 8th pixel ends 7 px before the image's right and bottom edges)."""
    H, W, depth, fx = 40, 64, 2.0, 50.0
    prior = tracks.DepthPrior(np.full((1, 5, 8), depth), np.zeros(2), np.full(2, 8.0))
    moved = np.eye(4)
    moved[0, 3] = -0.1  # the camera moved 0.1 to the right
    field = _field(prior, 0, np.array([fx, fx, 31.5, 19.5]), moved, (H, W))
    rows, cols = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(field[0], cols - fx * 0.1 / depth, atol=1e-4)
    np.testing.assert_allclose(field[1], rows, atol=1e-4)


def test_warp_field_is_bilinear_between_lattice_points(scene):
    """The field at the pixels between lattice points is the bilinear interpolation of the lattice
    points' own targets, in floating point (:meth:`Warp.at` in float64)."""
    prior = tracks.DepthPrior(np.asarray(scene.depths)[:, 3::8, 3::8], np.full(2, 3.0), np.full(2, 8.0))
    intrinsics = np.asarray(scene.intrinsics)
    warp = tracks.Warp.of(prior, prior.rays(intrinsics), prior.extended()[1], intrinsics,
                          _relative(scene, 5, 1))
    field = warp.field(*tracks.Warp.axes(prior, SIZE))
    rows, cols = np.mgrid[0:SIZE[0], 0:SIZE[1]]
    uv = np.stack([cols.ravel(), rows.ravel()], 1).astype(np.float64)
    # float32 field against the float64 interpolation: rounding of pixel coordinates near 200
    np.testing.assert_allclose(field.reshape(2, -1).T, warp.at(uv), atol=1e-4)
    corners = np.array([[3.0, 3.0], [11.0, 3.0], [3.0, 11.0], [11.0, 11.0]])
    middle = warp.at(np.array([[7.0, 7.0]]))[0]
    np.testing.assert_allclose(middle, warp.at(corners).mean(0), atol=1e-9)


def test_warp_inverse_finds_the_preimage_in_one_newton_step():
    """On an affine warp one Newton step with the exact Jacobian lands on the preimage."""
    A = np.array([[1.1, 0.2], [-0.1, 0.9]])
    prior = tracks.DepthPrior(np.ones((1, 6, 7)), np.array([2.0, 1.0]), np.array([10.0, 8.0]))
    h, w = prior.depth.shape[1:]
    j, i = np.meshgrid(np.arange(w + 2) - 1.0, np.arange(h + 2) - 1.0)
    uv = prior.origin + prior.step * np.stack([j, i], -1)
    warp = tracks.Warp(np.moveaxis(uv @ A.T + [3, -2], -1, 0), prior)
    x = np.array([[20.3, 10.7], [41.0, 33.2], [69.5, 47.0]])  # the last beyond the last lattice point
    target = x @ A.T + [3, -2]
    np.testing.assert_allclose(warp.at(x), target, atol=1e-9)
    np.testing.assert_allclose(warp.inverse(target, x - 2.5, iterations=1), x, atol=1e-9)


def _track_errors(scene, obs):
    """Each observation's distance from the true correspondence of its track's first one."""
    T = scene.c2w_matrices()
    first = np.unique(obs.point, return_index=True)[1]
    errors = []
    for i in first:
        rows = np.flatnonzero(obs.point == obs.point[i])
        uv0, n0 = obs.uv[i], obs.image[i]
        col, row = np.clip(np.rint(uv0), 0, [SIZE[1] - 1, SIZE[0] - 1]).astype(int)
        xyz = _ray_point(uv0[None], np.array([scene.depths[n0][row, col]]), scene.intrinsics, T[n0])
        for r in rows[1:]:
            want, _ = syn.project(xyz, T[obs.image[r]], scene.intrinsics)
            errors.append(np.linalg.norm(obs.uv[r] - want[0]))
    return np.asarray(errors)


# measured (median, 75th percentile) px: 0.056, 0.125 with the true depth at every pixel; 0.136,
# 0.347 with it on every 8th (as coarse as the SLAM's grid, which blurs the room's depth edges and
# so the warp).  The chained frame-to-frame tracker this replaced measured 0.33, 0.74 on the latter.
@pytest.mark.parametrize("step,bounds", [(1, (0.085, 0.19)), (8, (0.2, 0.5))])
def test_measured_tracks_follow_the_true_flow(scene, step, bounds):
    """Tracks over the room with the true poses and depth as the prior: each observation is
    within a fraction of a pixel of the true correspondence of its track's first."""
    obs, rgb = tracks.measure_tracks(iter(scene.images), scene.poses_c2w, np.asarray(scene.intrinsics),
                                     _true_prior(scene, step), TrackOptions(), None)
    assert len(obs) == len(rgb) and (obs.lengths()[np.unique(obs.point)] >= 3).all()
    assert (np.diff(obs.image) >= 0).all()
    errors = _track_errors(scene, obs)
    assert np.median(errors) < bounds[0] and np.percentile(errors, 75) < bounds[1], \
        (np.median(errors), np.percentile(errors, 75))
    i = np.flatnonzero(obs.point == obs.point[0])
    assert len(np.unique(obs.image[i])) == len(i)  # one observation per frame
    # a track has its anchor's colour: the image's at one of its observations
    assert (rgb[i] == rgb[i[0]]).all()
    seen = [scene.images[n][r, c] for n, (c, r) in zip(obs.image[i], np.rint(obs.uv[i]).astype(int))]
    assert any((colour == rgb[i[0]]).all() for colour in seen)


def test_new_tracks_are_searched_back(scene):
    """A corner found in frame 4 is also measured in the frames before it: with the search back
    off, no track starts before the frame where its corner was found."""
    prior = _true_prior(scene, 8)
    intr = np.asarray(scene.intrinsics)
    on, _ = tracks.measure_tracks(iter(scene.images), scene.poses_c2w, intr, prior, TrackOptions(), None)
    off, _ = tracks.measure_tracks(iter(scene.images), scene.poses_c2w, intr, prior,
                                   TrackOptions(back=0), None)
    assert len(on) > len(off)
    starts_on = np.array([on.image[on.point == p].min() for p in np.unique(on.point)])
    # measured: mean first frame 0.53 with the search, 1.38 without (3.4x the observations)
    mean_off = np.mean([off.image[off.point == p].min() for p in np.unique(off.point)])
    assert starts_on.mean() < mean_off, (starts_on.mean(), mean_off)


def test_tracks_do_not_depend_on_the_threads(scene):
    """Measured on one thread and on three (more threads than this VM's cores, so that searches
    back and the next frames' groups really overlap): the same observations, in the same order."""
    prior, intr = _true_prior(scene, 8), np.asarray(scene.intrinsics)
    one, rgb1 = tracks.measure_tracks(iter(scene.images), scene.poses_c2w, intr, prior,
                                      TrackOptions(workers=1), None)
    three, rgb3 = tracks.measure_tracks(iter(scene.images), scene.poses_c2w, intr, prior,
                                        TrackOptions(workers=3), None)
    assert len(one) > 1000
    for a, b in ((one.point, three.point), (one.image, three.image), (one.uv, three.uv), (rgb1, rgb3)):
        assert np.array_equal(a, b)


def test_negative_workers_are_refused():
    with pytest.raises(ValueError, match="workers"):
        TrackOptions(workers=-1)


@pytest.mark.parametrize("frames,kept", [(2, True), (8, False)])
def test_two_view_tracks_are_dropped_unless_two_views_is_all(scene, frames, kept):
    obs, _ = tracks.measure_tracks(iter(scene.images[:frames]), scene.poses_c2w[:frames],
                                   np.asarray(scene.intrinsics), _true_prior(scene, 8), TrackOptions(), None)
    lengths = obs.lengths()[np.unique(obs.point)]
    assert len(obs) and ((lengths == 2).any() == kept) and (lengths >= 2).all()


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
    # another camera of the export images (a refined one) and its working twin see a ray at
    # pixels that to_working relates
    export_camera = full.intrinsics * np.array([1.02, 1.01, 1.0, 1.0]) + np.array([0, 0, 1.5, -0.5])
    working_camera = to_working_intrinsics(full, seq.intrinsics, export_camera)
    ray = np.array([[0.3, -0.2], [-0.1, 0.25]])
    in_export = ray * export_camera[:2] + export_camera[2:]
    np.testing.assert_allclose(to_working(full, seq.intrinsics, in_export),
                               ray * working_camera[:2] + working_camera[2:], atol=1e-9)


def test_video_export_is_decoded_again_at_the_input_resolution(tmp_path):
    """The export of a video holds its selected frames as the file has them, not the working
    images."""
    from lgu_recon.io.export import export_images
    from lgu_recon.io.frames import open_sequence

    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (128, 96))
    rng = np.random.default_rng(0)
    for _ in range(7):
        writer.write(cv2.GaussianBlur(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8), (5, 5), 0))
    writer.release()
    (tmp_path / "calib.txt").write_text("100 100 63.5 47.5")
    seq = open_sequence(path, stride=2, working_size=(48, 64))
    view = export_view(seq, "full")
    assert view.size == (96, 128) and view.scale == 1.0 and isinstance(view, ExportView)
    capture, decoded = cv2.VideoCapture(str(path)), []
    for _ in range(7):
        decoded.append(cv2.cvtColor(capture.read()[1], cv2.COLOR_BGR2RGB))
    exported = list(export_images(seq, np.array([1, 3]), view))  # video frames 2 and 6
    assert len(exported) == 2
    for image, want in zip(exported, [decoded[2], decoded[6]]):
        np.testing.assert_array_equal(image, want)


@pytest.mark.parametrize("value", ["fullres", "0", "-5", ""])
def test_bad_export_size_is_named(value):
    with pytest.raises(ValueError, match="export size"):
        check_export_size(value)
