"""What a depth sensor does to the true depth: flying pixels at depth edges.

Time-of-flight and structured-light sensors mix the foreground and the background where one
pixel's footprint straddles a depth edge, and return a depth somewhere between them that lies on
neither surface ("flying pixels").  :func:`flying_pixels` puts such depths on the true depth maps
of :func:`lgu_recon.synthetic.render_sequence`, so the handling of sensor depth can be measured
against the room's true surfaces.
"""

from __future__ import annotations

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
