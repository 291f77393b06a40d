"""Re-undistortion of a tracked segment with the lens distortion that its sparse model estimated.

Tracking takes the camera for a pinhole.  Where the sparse model's adjustment finds radial
distortion (``calibration.distortion``), the maps stage must not fuse distorted images and depth
with pinhole rays: the segment's working images, their valid region, sensor depth and the
keyframes' inverse depth on the matcher's grid are remapped with the estimate, keeping each
one's camera matrix (as :mod:`lgu_recon.io.decode` undistorts a given calibration's images).
"""

from __future__ import annotations

import dataclasses
import functools

import cv2
import numpy as np
import torch

from lgu_recon.io.calib import Calibration
from lgu_recon.io.decode import undistort, undistortion_maps


def lens_maps(intrinsics: np.ndarray, dist: tuple[float, ...],
              size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Remap tables ``(map_x, map_y)``, each ``(H, W) float32``, that undistort ``size (H, W)``
    images of the camera ``intrinsics (4,)`` with OpenCV distortion ``dist``, keeping its matrix."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    maps = undistortion_maps(Calibration(fx, fy, cx, cy, tuple(dist)), size)
    if maps is None:
        raise ValueError("lens_maps needs a non-zero distortion")
    return maps


def largest_shift_px(intrinsics: np.ndarray, size: tuple[int, int],
                     dist: tuple[float, ...]) -> float:
    """How far, in pixels, the radial distortion ``dist`` (OpenCV order; ``k1``, ``k2`` used) moves
    a point of an ``(H, W)`` image of the camera ``intrinsics (4,)`` at most: ``f r |k1 r^2 +
    k2 r^4|`` over the corners and the edges' midpoints (``r`` their normalised radius)."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    H, W = size
    u = np.array([0.0, W - 1, 0.0, W - 1, (W - 1) / 2, (W - 1) / 2, 0.0, W - 1])
    v = np.array([0.0, 0.0, H - 1, H - 1, 0.0, H - 1, (H - 1) / 2, (H - 1) / 2])
    x, y = (u - cx) / fx, (v - cy) / fy
    r2 = x * x + y * y
    k1, k2 = (tuple(dist) + (0.0, 0.0))[:2]
    factor = np.abs(k1 * r2 + k2 * r2 * r2)
    return float((factor * np.hypot(x * fx, y * fy)).max())


def undistort_sequence(seq, dist: tuple[float, ...], calibration: Calibration | None = None,
                       intrinsics: np.ndarray | None = None):
    """``seq`` with its working images (and sensor depth, valid region) undistorted by ``dist``
    (OpenCV order) for the working camera ``intrinsics (4,)`` (default ``seq.intrinsics``), which
    becomes its camera; where given, ``calibration`` (that camera at the input's resolution, with
    ``dist``: the images are the input's, undistorted with it) becomes its calibration.

    Images are remapped bilinearly, sensor depth from the nearest pixel (never blended across an
    edge); what the remap takes from outside an image is invalid (0, and off ``seq.valid``).
    """
    size = seq.size
    intrinsics = np.asarray(seq.intrinsics if intrinsics is None else intrinsics, np.float64)
    maps = lens_maps(intrinsics, dist, size)
    inside = undistort(np.ones(size, np.float32), maps) > 0.999
    valid = inside if seq.valid is None else inside & (
        undistort(seq.valid.astype(np.float32), maps) > 0.999)
    valid = None if valid.all() else valid  # barrel distortion: the undistorted view is a crop
    return seq.with_transform(functools.partial(_undistort_frame, maps=maps), valid=valid,
                              intrinsics=intrinsics, calibration=calibration or seq.calibration)


def _undistort_frame(frame, maps):
    """``frame`` (:class:`~lgu_recon.io.frames.Frame`) remapped by ``maps``: its image bilinearly,
    its depth from the nearest pixel."""
    return dataclasses.replace(
        frame, image=undistort(frame.image, maps),
        depth=None if frame.depth is None else undistort(frame.depth, maps, cv2.INTER_NEAREST))


def undistort_segment(result, seq, dist: tuple[float, ...]):
    """``(result, seq)`` with ``seq`` undistorted by ``dist`` (:func:`undistort_sequence`) and the
    keyframe inverse depth of ``result`` on its grid too (bilinear, as the maps stage upsamples
    it; 0 where the remap takes it from outside the grid, which ``seq.valid`` leaves out)."""
    seq = undistort_sequence(seq, dist)
    disps = result.keyframe_disps
    grid_camera = result.grid.intrinsics(torch.as_tensor(np.asarray(seq.intrinsics))).numpy()
    grid_maps = lens_maps(grid_camera, dist, tuple(disps.shape[1:]))
    remapped = np.stack([undistort(d, grid_maps) for d in disps.detach().cpu().numpy()])
    result = dataclasses.replace(result, keyframe_disps=torch.from_numpy(remapped).to(disps))
    return result, seq
