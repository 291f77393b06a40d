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

A third is a property of the recording, not of pixels: depth **not registered to the colour
camera** (or registered with a wrong calibration) lies shifted against the image.  Depth edges
are object boundaries, where the colour changes too; :func:`colour_offset` finds the shift that
puts a sample of frames' depth edges on the colour's gradients, and :func:`sensor_report` reports
it, with a warning where it is large.

Depth beyond the range is dropped as the frames load (``depth_max`` of
:func:`lgu_recon.io.frames.open_sequence`, counted in :func:`sensor_report`), for tracking and maps
alike.  Flying pixels (:func:`depth_edges`) are dropped from the depth the TSDF fuses
only (:class:`lgu_recon.recon.maps.EdgeFreeDepths`): tracking keeps them, as its robust BA outweighs them and the grid's
sensor prior needs the pixels beside the edges (measured on the synthetic room with flying
pixels at every edge, RGB-D ATE over the path: 0.071 % keeping them, 0.178 % dropping them).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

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


OFFSET_RADIUS = 6
"""Pixels of shift :func:`colour_offset` searches in each direction."""
OFFSET_FRAMES = 8
"""Frames :func:`depth_sample` takes for the check."""
OFFSET_WARN_PX = 1.5
OFFSET_WARN_CONTRAST = 1.03
"""A depth shift of at least ``OFFSET_WARN_PX`` whose edge agreement beats the unshifted one by
``OFFSET_WARN_CONTRAST`` is reported as misregistration.  Measured on eight frames of the
synthetic room: exact depth registered reads 0.04 px, shifted by 2-5 px within 0.05 px at
contrast 1.14-1.56; with Kinect-class noise (holes along every edge) registered reads 0.23 px at
contrast 1.00, shifted within 0.26 px at contrast 1.06-1.27."""


@dataclass(frozen=True)
class ColourOffset:
    """Where the depth lies against the colour: depth pixel ``(u, v)`` shows what colour pixel
    ``(u - dx, v - dy)`` shows (working pixels; sub-pixel by a parabola through the peak)."""

    dx: float
    dy: float
    contrast: float  # edge agreement at the shift over the agreement unshifted (1: no better)
    frames: int  # frames sampled

    @property
    def misregistered(self) -> bool:
        return bool(np.hypot(self.dx, self.dy) >= OFFSET_WARN_PX
                    and self.contrast >= OFFSET_WARN_CONTRAST)


def _filled(depth: np.ndarray) -> np.ndarray:
    """``depth (H, W)`` with every hole (0) taken from its nearest valid pixel: a sensor's holes
    sit along depth edges (shadows, grazing surfaces), and their own boundary would put the edge
    on one side of the hole; the nearest fill puts it in the middle."""
    valid = depth > 0
    if valid.all() or not valid.any():
        return depth
    _, labels = cv2.distanceTransformWithLabels((~valid).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    value = np.zeros(int(labels.max()) + 1, np.float32)
    value[labels[valid]] = depth[valid]
    return value[labels]


def _gradient(gray: np.ndarray) -> np.ndarray:
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    return np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))


def _peak(a: float, b: float, c: float) -> float:
    """Offset in (-0.5, 0.5) of the vertex of the parabola through ``(-1, a), (0, b), (1, c)``."""
    den = a - 2.0 * b + c
    return 0.0 if den >= 0 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))


def colour_offset(frames: Iterable[tuple[np.ndarray, np.ndarray]], options: SensorOptions,
                  radius: int = OFFSET_RADIUS) -> ColourOffset | None:
    """The shift of the depth against the colour over ``frames`` = ``(image (H, W, 3) uint8,
    depth (H, W) metres)``: the shift (within ``radius`` px) under which the depth edges
    (:func:`depth_edges` of the depth with its holes filled, :func:`_filled`) meet the strongest
    colour gradients, summed over the frames; None where no frame has a depth edge."""
    r = radius
    total = np.zeros((2 * r + 1, 2 * r + 1))
    count = 0
    for image, depth in frames:
        edges = depth_edges(_filled(depth), options)[r:-r, r:-r].astype(np.float32)
        if not edges.any():
            continue
        grad = _gradient(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
        H, W = grad.shape
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                total[dy + r, dx + r] += float((edges * grad[r + dy:H - r + dy, r + dx:W - r + dx]).sum()) / edges.sum()
        count += 1
    if count == 0:
        return None
    iy, ix = np.unravel_index(int(np.argmax(total)), total.shape)
    sx = _peak(*total[iy, ix - 1:ix + 2]) if 0 < ix < 2 * r else 0.0
    sy = _peak(*total[iy - 1:iy + 2, ix]) if 0 < iy < 2 * r else 0.0
    # the colour gradient at depth pixel p + s matches: the depth is displaced by -s
    return ColourOffset(dx=-float(ix - r + sx), dy=-float(iy - r + sy),
                        contrast=float(total[iy, ix] / max(total[r, r], 1e-12)), frames=count)


def depth_sample(seq, count: int = OFFSET_FRAMES) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(image, depth)`` of up to ``count`` frames of ``seq`` (a
    :class:`~lgu_recon.io.frames.Sequence`) with depth, evenly spread over them."""
    with_depth = np.flatnonzero(seq.depth_frames)
    if len(with_depth) == 0:
        return
    picks = np.unique(np.linspace(0, len(with_depth) - 1, count).round().astype(int))
    for k in with_depth[picks]:
        frame = seq[int(k)]
        yield frame.image, frame.depth


def offset_warning(offset: ColourOffset | None, source) -> str | None:
    """The warning for a misregistered depth (:attr:`ColourOffset.misregistered`), else None."""
    if offset is None or not offset.misregistered:
        return None
    return (f"{source}: the depth lies {offset.dx:+.1f}, {offset.dy:+.1f} px (x, y) off the colour "
            f"(its edges meet the image's {100 * (offset.contrast - 1):.0f} % better shifted, "
            f"{offset.frames} frames sampled): it may not be registered to the colour camera; "
            "register it (the sensor's align-depth-to-colour) before reconstructing")


def sensor_report(stats: DepthStats | None, options: SensorOptions,
                  offset: ColourOffset | None = None) -> dict | None:
    """The report's ``sensor_depth`` section from the depth as it loaded (``open_sequence`` with
    ``depth_max=options.range_max``): fractions of all depth frames' pixels, valid and dropped
    beyond the range, and the depth's ``offset`` against the colour where measured; None
    without depth."""
    if stats is None:
        return None
    report = {"frames": stats.frames, "valid_fraction": round(stats.valid / stats.pixels, 4),
              "range_max": options.range_max,
              "beyond_range_dropped": round(stats.beyond / stats.pixels, 4),
              "noise": {"sigma0": options.sigma0, "sigma2": options.sigma2}}
    if offset is not None:
        report["colour_offset"] = {"dx_px": round(offset.dx, 2), "dy_px": round(offset.dy, 2),
                                   "contrast": round(offset.contrast, 3), "frames": offset.frames,
                                   "misregistered": offset.misregistered}
    return report
