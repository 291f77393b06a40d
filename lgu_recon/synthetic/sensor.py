"""What a depth sensor does to the true depth: noise that grows with depth, holes, flying pixels.

Time-of-flight and structured-light sensors mix the foreground and the background where one
pixel's footprint straddles a depth edge, and return a depth somewhere between them that lies on
neither surface ("flying pixels", :func:`flying_pixels`).  Their random error grows with the
depth (for structured light and stereo quadratically: the disparity's error is constant), they
return nothing where the surface is seen at a grazing angle or lies beyond their range
(:func:`sensor_depth` with a :class:`DepthNoise`).  Both apply to the true depth maps of
:func:`lgu_recon.synthetic.render_sequence`, so the handling of sensor depth can be measured
against the room's true surfaces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

EDGE_JUMP = 0.1
"""A pixel lies on a depth edge when its 3x3 neighbourhood spans more than this fraction of its
nearest depth (the room's slanted surfaces stay well under it)."""


def flying_pixels(depth: np.ndarray, rng: np.random.Generator, jump: float = EDGE_JUMP) -> np.ndarray:
    """``depth (H, W)`` with every pixel on a depth edge (see :data:`EDGE_JUMP`) replaced by a
    depth drawn uniformly between the nearest and the farthest of its 3x3 neighbourhood."""
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(depth.astype(np.float32), kernel)
    lo = cv2.erode(depth.astype(np.float32), kernel)
    edge = (depth > 0) & (hi - lo > jump * lo)
    mixed = lo + rng.uniform(0.0, 1.0, depth.shape) * (hi - lo)
    return np.where(edge, mixed, depth).astype(depth.dtype)


@dataclass(frozen=True)
class DepthNoise:
    """A depth sensor's errors: Gaussian noise of deviation ``sigma_0 + sigma_2 * z^2`` metres at
    depth ``z``, and no return (0) where the ray meets the surface more than ``grazing_deg`` off
    its normal or where ``z > range_max``.

    The defaults are of a Kinect-class structured-light sensor: Khoshelham and Elberink (Sensors
    2012) measured a random error growing quadratically to about 4 cm at 5 m (``sigma_2`` 1.6e-3);
    the 1 mm floor is the quantisation near the sensor.
    """

    sigma_0: float = 0.001
    sigma_2: float = 0.0016
    grazing_deg: float = 75.0
    range_max: float = math.inf

    def sigma(self, depth: np.ndarray) -> np.ndarray:
        """Deviation ``(...)`` in metres of the depth ``(...)`` in metres."""
        return self.sigma_0 + self.sigma_2 * np.square(depth)


def incidence_cosine(depth: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """``(H, W)`` float64: ``|cos|`` of the angle between each pixel's ray and the normal of the
    surface there, the normal from central differences of the back-projected ``depth (H, W)``
    (one-sided at the image border); 0 where the neighbourhood has no depth.  ``intrinsics``
    ``[fx fy cx cy]``."""
    H, W = depth.shape
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    z = depth.astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    points = rays * z[..., None]
    du = np.gradient(points, axis=1)
    dv = np.gradient(points, axis=0)
    normal = np.cross(du, dv)
    norm = np.linalg.norm(normal, axis=-1) * np.linalg.norm(rays, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs((normal * rays).sum(-1)) / norm
    return np.where(np.isfinite(cos) & (z > 0), cos, 0.0)


def sensor_depth(depth: np.ndarray, intrinsics: np.ndarray, rng: np.random.Generator,
                 noise: DepthNoise = DepthNoise()) -> np.ndarray:
    """What a sensor with ``noise`` returns for the true ``depth (H, W)`` (metres, 0: none), in its
    dtype: the depth plus Gaussian noise of :meth:`DepthNoise.sigma`, 0 at grazing incidence
    (:func:`incidence_cosine` below ``cos(grazing_deg)``), beyond ``range_max`` and where the
    noise would make it non-positive."""
    z = depth.astype(np.float64)
    noisy = z + rng.standard_normal(z.shape) * noise.sigma(z)
    grazing = incidence_cosine(depth, intrinsics) < math.cos(math.radians(noise.grazing_deg))
    lost = grazing | (z <= 0) | (z > noise.range_max) | (noisy <= 0)
    return np.where(lost, 0.0, noisy).astype(depth.dtype)
