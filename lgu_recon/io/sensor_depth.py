"""A depth camera's depth made fit for use: depth it cannot have measured is dropped and counted.

Two kinds of sensor depth mislead rather than merely miss (missing depth, 0, is invalid
everywhere in the package):

- **flying pixels**: where a pixel's footprint straddles a depth edge, time-of-flight and
  structured-light sensors return a depth between the foreground and the background, on neither
  surface.  A pixel whose 3x3 neighbourhood spans more than ``max(edge_ratio * z, edge_sigmas *
  sigma(z))`` (``z`` its nearest depth, ``sigma`` the sensor's noise,
  :class:`~lgu_recon.config.options.SensorOptions`) lies on such an edge and is dropped, with the
  pixels on both sides of the edge: the noise term keeps far, noisy depth from reading as edges.
- **beyond the range**: depth past ``range_max`` (the sensor's own cutoff, where it is known).

Depth beyond the range is dropped as the frames load (``depth_max`` of
:func:`lgu_recon.io.frames.open_sequence`, counted in :func:`sensor_report`), for tracking and maps
alike.  Flying pixels (:func:`depth_edges`) are dropped from the depth the TSDF fuses
only (:class:`lgu_recon.recon.maps.EdgeFreeDepths`): tracking keeps them, as its robust BA outweighs them and the grid's
sensor prior needs the pixels beside the edges (measured on the synthetic room with flying
pixels at every edge, RGB-D ATE over the path: 0.071 % keeping them, 0.178 % dropping them).
"""

from __future__ import annotations

import cv2
import numpy as np

from lgu_recon.config.options import SensorOptions
from lgu_recon.io.frames import DepthStats

_KERNEL = np.ones((3, 3), np.uint8)
_NONE = 1e6  # metres: a missing neighbour never sets the nearest depth


def depth_edges(depth: np.ndarray, options: SensorOptions) -> np.ndarray:
    """``(H, W) bool``: valid pixels of ``depth (H, W)`` (metres, 0 = none) on a depth edge; the
    neighbourhood's missing pixels do not count (a hole is no edge).  All False where
    ``options.edge_ratio`` is None."""
    valid = depth > 0
    if options.edge_ratio is None:
        return np.zeros_like(valid)
    d = depth.astype(np.float32)
    hi = cv2.dilate(d, _KERNEL)
    lo = cv2.erode(np.where(valid, d, np.float32(_NONE)), _KERNEL)
    jump = np.maximum(options.edge_ratio * lo, options.edge_sigmas * options.sigma(lo))
    return valid & (hi - lo > jump)


def sensor_report(stats: DepthStats | None, options: SensorOptions) -> dict | None:
    """The report's ``sensor_depth`` section from the depth as it loaded (``open_sequence`` with
    ``depth_max=options.range_max``): fractions of all depth frames' pixels, valid and dropped
    beyond the range; None without depth."""
    if stats is None:
        return None
    return {"frames": stats.frames, "valid_fraction": round(stats.valid / stats.pixels, 4),
            "range_max": options.range_max,
            "beyond_range_dropped": round(stats.beyond / stats.pixels, 4),
            "noise": {"sigma0": options.sigma0, "sigma2": options.sigma2}}
