"""Radial distortion: the synthetic lens, re-undistortion of tracked frames, the camera metric and
the COLMAP cameras that carry an estimated distortion."""

import dataclasses

import numpy as np
import pycolmap
import pytest
import torch

from lgu_recon.eval.camera import Camera, chain_rays, ray_error_px, rays
from lgu_recon.geometry.grid import Grid
from lgu_recon.io import colmap
from lgu_recon.io.calib import Calibration
from lgu_recon.io.frames import Frame, sequence_from_frames
from lgu_recon.recon.lens import largest_shift_px, undistort_segment, undistort_sequence
from lgu_recon.synthetic import camera_path, intrinsics_for, make_scene
from lgu_recon.synthetic.render import distorted_rays, render, render_distorted

SIZE = (240, 320)
DIST = (-0.15, 0.02, 0.0, 0.0)


@pytest.fixture(scope="module")
def frames():
    """One pose of the room through a pinhole and through the distorting lens ``DIST``."""
    scene, K = make_scene(0), intrinsics_for(SIZE, 70.0)
    c2w = camera_path(5, "walk", 0)[2]
    return K, render(scene, c2w, K, SIZE), render_distorted(scene, c2w, K, SIZE, DIST)


def test_distorted_rays_are_the_lens_inverted():
    K = intrinsics_for(SIZE, 70.0)
    r = distorted_rays(K, SIZE, DIST)
    x, y = r[..., 0], r[..., 1]
    r2 = x * x + y * y
    factor = 1 + DIST[0] * r2 + DIST[1] * r2 * r2
    v, u = np.mgrid[0:SIZE[0], 0:SIZE[1]]
    np.testing.assert_allclose(x * factor * K[0] + K[2], u, atol=1e-9)
    np.testing.assert_allclose(y * factor * K[1] + K[3], v, atol=1e-9)
    # barrel distortion: the corner pixel sees further out than a pinhole's corner
    assert abs(x[0, 0]) > (K[2] / K[0]) * 1.05


def sequence(image, depth, K, valid=None):
    calib = Calibration(float(K[0]), float(K[1]), float(K[2]), float(K[3]), source="test")
    return sequence_from_frames([Frame(0, 0.0, image, depth)], name="t", intrinsics=K,
                                calibration=calib, original_size=SIZE,
                                timestamp_source="frame index", valid=valid)


def test_undistorting_the_lens_gives_the_pinhole_frame(frames):
    """The distorted frame undistorted with its own lens is the pinhole frame: depth to 0.03 %
    (nearest pixel), colour to within the resampling's blur."""
    K, (image, depth), (dimage, ddepth) = frames
    seq = undistort_sequence(sequence(dimage, ddepth, K), DIST)
    out = seq[0]
    assert seq.valid is None  # barrel distortion: the undistorted view is a crop of the lens's
    inner = depth > 0
    rel = np.abs(out.depth[inner] - depth[inner]) / depth[inner]
    assert np.median(rel) < 3.4e-4, np.median(rel)  # measured 2.3e-4
    before = np.abs(dimage[inner].astype(float) - image[inner]).mean()
    after = np.abs(out.image[inner].astype(float) - image[inner]).mean()
    assert after < 0.29 * before, (after, before)  # measured 6.6 against 34.3 grey levels
    np.testing.assert_array_equal(seq.intrinsics, K)  # the camera matrix is kept
    pincushion = undistort_sequence(sequence(dimage, ddepth, K), (0.15, 0.0, 0.0, 0.0))
    assert pincushion.valid[120, 160] and not pincushion.valid[0, 0]  # its corners come from
    assert pincushion[0].depth[0, 0] == 0  # outside the image: invalid


def test_undistort_segment_moves_the_keyframe_depth_with_the_images(frames):
    """The keyframes' inverse depth on the 1/8 grid is remapped with the same lens: it agrees with
    the pinhole frame's, pooled to the grid, where both are valid."""
    K, (_, depth), (dimage, ddepth) = frames
    grid = Grid()
    disp = grid.pool(torch.from_numpy(1.0 / np.maximum(ddepth, 1e-6))[None].float(),
                     torch.from_numpy(ddepth > 0)[None])
    truth = grid.pool(torch.from_numpy(1.0 / np.maximum(depth, 1e-6))[None].float(),
                      torch.from_numpy(depth > 0)[None])[0].numpy()

    @dataclasses.dataclass
    class Result:
        keyframe_disps: torch.Tensor
        grid: Grid

    result, seq = undistort_segment(Result(disp, grid), sequence(dimage, ddepth, K), DIST)
    after = result.keyframe_disps[0].numpy()
    # the outer ring, where the lens moves points by more than a grid pixel
    h, w = truth.shape
    v, u = np.mgrid[0:h, 0:w]
    ring = np.hypot(u - (w - 1) / 2, v - (h - 1) / 2) > 0.6 * np.hypot(w / 2, h / 2)
    both = ring & (after > 0) & (truth > 0)
    assert both.sum() > 200
    before = np.median(np.abs(disp[0].numpy() - truth)[both] / truth[both])
    err = np.median(np.abs(after - truth)[both] / truth[both])
    assert err < 7.3e-4 and before > 0.05, (err, before)  # measured 4.9e-4 against 0.072


def test_largest_shift_is_the_corner_displacement():
    K = np.array([200.0, 200.0, 159.5, 119.5])
    corner = np.hypot(159.5, 119.5) / 200.0
    want = 200.0 * corner * abs(-0.1 * corner**2)
    assert largest_shift_px(K, SIZE, (-0.1, 0.0, 0.0, 0.0)) == pytest.approx(want, rel=1e-12)
    assert largest_shift_px(K, SIZE, ()) == 0.0


def test_ray_error_measures_the_camera_against_the_truth():
    truth = Camera((200.0, 200.0, 159.5, 119.5), DIST)
    assert ray_error_px(truth, [truth], SIZE)["max"] < 1e-6
    # a pinhole 1 % long on a pinhole: the rays differ by 1 % of each pixel's radius, 0.99 %
    # measured at the true focal
    pinhole = Camera((200.0, 200.0, 159.5, 119.5))
    long = Camera((202.0, 202.0, 159.5, 119.5))
    corner = np.hypot(159.5, 119.5)
    assert ray_error_px(pinhole, [long], SIZE)["max"] == pytest.approx(corner * (1 - 1 / 1.01))
    # undistorting with the lens, then a pinhole: the chain gives the lens's own rays
    uv = np.array([[0.0, 0.0], [300.0, 20.0], [159.5, 119.5]])
    np.testing.assert_allclose(chain_rays([truth, pinhole], uv), rays(truth, uv), atol=1e-9)
    assert ray_error_px(truth, [pinhole], SIZE)["max"] > 10  # ignoring the lens


@pytest.mark.parametrize("lens,model,terms", [("k1", "SIMPLE_RADIAL", 1), ("k1k2", "RADIAL", 2),
                                              ("none", "PINHOLE", 0)])
def test_one_focal_cameras_keep_their_lens(lens, model, terms):
    camera = colmap.pinhole_camera(np.array([300.0, 302.0, 159.5, 119.5]), SIZE)
    with colmap.single_focal(camera, lens):
        assert camera.params[0] == pytest.approx(301.0) and len(camera.extra_params_idxs()) == terms
        for i in camera.extra_params_idxs():
            camera.params = [*camera.params[:i], -0.05 * (i - 2), *camera.params[i + 1:]]
    assert camera.model.name == model
    want = {"k1": (-0.05, 0.0, 0.0, 0.0), "k1k2": (-0.05, -0.1, 0.0, 0.0), "none": ()}[lens]
    assert colmap.camera_distortion(camera) == pytest.approx(want)
    np.testing.assert_allclose(colmap.camera_intrinsics(camera), [301.0, 301.0, 159.5, 119.5])
    assert isinstance(camera, pycolmap.Camera)
