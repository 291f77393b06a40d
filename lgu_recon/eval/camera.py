"""An estimated camera against the true one: how far apart their rays through each pixel are.

A focal length and a distortion trade off against each other (a shorter focal with less barrel
distortion images the middle of the frame alike), so comparing the coefficients one by one says
little.  What matters to every use of the camera is the ray it gives each pixel: the error here
is the distance, in pixels of the true camera, between the true ray of an input pixel and the ray
the estimate gives it, over a grid of pixels.  The estimate may be a chain of undistortions (the
input undistorted with one camera, then the exported images' own camera), as lgu-recon's export
is after it tracked the images a second time.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Camera:
    """``intrinsics (4,)`` ``[fx, fy, cx, cy]`` (pixel centres at integer coordinates) and OpenCV
    distortion ``dist`` (``k1 k2 p1 p2 [k3]``; empty: a pinhole)."""

    intrinsics: tuple[float, float, float, float]
    dist: tuple[float, ...] = ()

    def matrix(self) -> np.ndarray:
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    def coefficients(self) -> np.ndarray:
        return np.array((tuple(self.dist) + (0.0,) * 4)[:max(4, len(self.dist))], np.float64)


_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def rays(camera: Camera, uv: np.ndarray) -> np.ndarray:
    """Normalised ray coordinates ``(P, 2)`` of pixels ``uv (P, 2)`` of ``camera``."""
    points = np.ascontiguousarray(uv, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(points, camera.matrix(), camera.coefficients(),
                               criteria=_CRITERIA).reshape(-1, 2)


def chain_rays(stages: list[Camera], uv: np.ndarray) -> np.ndarray:
    """Rays ``(P, 2)`` of input pixels ``uv (P, 2)`` through ``stages``: every stage but the last
    undistorts the image into a pinhole with the same matrix (``cv2.undistort``'s convention),
    whose pixels the next stage takes; the last one gives the rays."""
    for stage in stages[:-1]:
        x = rays(stage, uv)
        fx, fy, cx, cy = stage.intrinsics
        uv = np.stack([x[:, 0] * fx + cx, x[:, 1] * fy + cy], axis=1)
    return rays(stages[-1], uv)


def ray_error_px(truth: Camera, stages: list[Camera], size: tuple[int, int],
                 step: int = 8) -> dict[str, float]:
    """``{"mean", "max"}``: the distance between the true and the estimated ray of the pixels of
    an ``(H, W)`` image on a ``step``-pixel grid (corners included), in pixels of the true focal
    length (``fx`` along x, ``fy`` along y)."""
    H, W = size
    us = np.unique(np.r_[np.arange(0, W, step), W - 1])
    vs = np.unique(np.r_[np.arange(0, H, step), H - 1])
    uv = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2).astype(np.float64)
    fx, fy = truth.intrinsics[:2]
    diff = (chain_rays(stages, uv) - rays(truth, uv)) * np.array([fx, fy])
    error = np.hypot(diff[:, 0], diff[:, 1])
    return {"mean": float(error.mean()), "max": float(error.max())}


def exported_cameras(report: dict) -> list[Camera] | None:
    """The chain of cameras from an input image to its rays that a run's ``report.json`` says its
    export holds (input pixels): the first pass's lens where the run tracked a second time (the
    exported images are the input undistorted with it), then segment 0's model camera; None
    without a sparse model."""
    sparse = report.get("sparse", {}).get("intrinsics")
    if sparse is None:
        return None
    chain = []
    first = report.get("calibration", {}).get("first_pass")
    if first is not None:
        start, f, k = report["calibration"]["initial"], first["model_focal"], first["distortion"]
        chain.append(Camera((f, f, start["cx"], start["cy"]), (k["k1"], k["k2"])))
    lens = sparse.get("distortion") or {"k1": 0.0, "k2": 0.0}
    # the model's camera is that of the export images: back to input pixels
    s = report["sparse"]["image_size"]["width"] / report["original_resolution"]["width"]
    chain.append(Camera((sparse["fx"] / s, sparse["fy"] / s, (sparse["cx"] + 0.5) / s - 0.5,
                         (sparse["cy"] + 0.5) / s - 0.5), (lens["k1"], lens["k2"])))
    return chain
