"""The images of the export (``OUT/images/``) and their camera, at the size the user asked for.

Tracking works on small images; MVS, splatting and NeRF users want the input's resolution.  The
export images are the input images undistorted with the calibration's own camera matrix (as the
working images are) and then, unless ``full``, shrunk to the asked long side; ``working`` reuses
the working images.  Input images are decoded again, one at a time; a video is decoded again
from its start, only the frames the export needs converted.

Pixel-centre convention as in :mod:`lgu_recon.io.decode`: an image scaled by ``s`` maps
``x' = (x + 0.5) s - 0.5``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from lgu_recon.io.decode import decode_image, undistort, undistortion_maps
from lgu_recon.io.sources import VideoReader

EXPORT_SIZES = ("full", "working")
"""``export_size`` is one of these or a long side in pixels (``"1600"``)."""


@dataclass(frozen=True)
class ExportView:
    """``size (H, W)`` and ``intrinsics (4,)`` of the export images; ``scale``: export pixels per
    original pixel (None: the working images); ``valid (H, W) bool`` outside undistortion's border
    (None: all valid)."""

    size: tuple[int, int]
    intrinsics: np.ndarray
    scale: float | None
    valid: np.ndarray | None


def check_export_size(value: str) -> None:
    """ValueError unless ``value`` is ``full``, ``working`` or a positive integer."""
    if value not in EXPORT_SIZES and not (value.isdigit() and int(value) > 0):
        raise ValueError(f"export size {value!r}: use full, working or a long side in pixels")


def export_view(seq, export_size: str) -> ExportView:
    """The export images' view of ``seq`` for ``export_size`` (see :data:`EXPORT_SIZES`).
    Never larger than the input."""
    check_export_size(export_size)
    working = ExportView(seq.size, np.asarray(seq.intrinsics, np.float64), None, seq.valid)
    if export_size == "working":
        return working
    H, W = seq.original_size
    scale = 1.0 if export_size == "full" else min(1.0, int(export_size) / max(H, W))
    size = (round(H * scale), round(W * scale))
    c = seq.calibration
    intrinsics = np.array([c.fx * scale, c.fy * scale, (c.cx + 0.5) * scale - 0.5,
                           (c.cy + 0.5) * scale - 0.5])
    maps = undistortion_maps(c, (H, W))
    valid = None
    if maps is not None:
        valid = _resize(undistort(np.ones((H, W), np.float32), maps), size, cv2.INTER_AREA) > 0.999
        valid = None if valid.all() else valid
    return ExportView(size, intrinsics, scale, valid)


def _resize(image: np.ndarray, size: tuple[int, int], interpolation: int) -> np.ndarray:
    if image.shape[:2] == tuple(size):
        return image
    return cv2.resize(image, (size[1], size[0]), interpolation=interpolation)


def to_working(view: ExportView, working_intrinsics: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Export pixels ``uv (P, 2)`` -> working-image pixels ``(P, 2)`` (both undistorted pinholes
    of the same camera, so the map is affine)."""
    fx, fy, cx, cy = view.intrinsics
    wx, wy, wcx, wcy = working_intrinsics
    return np.stack([(uv[:, 0] - cx) * wx / fx + wcx, (uv[:, 1] - cy) * wy / fy + wcy], axis=1)


def to_working_intrinsics(view: ExportView, working_intrinsics: np.ndarray,
                          intrinsics: np.ndarray) -> np.ndarray:
    """A camera ``intrinsics (4,)`` of the export images -> the same camera for the working images
    ``(4,)``, the pixels of both related as :func:`to_working` relates them for ``view``'s own
    camera (``working_intrinsics``)."""
    fx, fy = view.intrinsics[:2]
    wx, wy = working_intrinsics[:2]
    centre = to_working(view, working_intrinsics, np.asarray(intrinsics[2:], np.float64)[None])[0]
    return np.array([intrinsics[0] * wx / fx, intrinsics[1] * wy / fy, *centre])


def export_images(seq, frames: np.ndarray, view: ExportView) -> Iterator[np.ndarray]:
    """The export image ``(H, W, 3) uint8`` RGB of each frame index in ``frames`` (ascending), one
    at a time (full-resolution images are decoded again, never all held)."""
    if view.scale is None:
        for i in frames:
            yield seq[int(i)].image
        return
    maps = undistortion_maps(seq.calibration, seq.original_size)
    for image in _originals(seq, frames):
        yield _resize(undistort(image, maps), view.size, cv2.INTER_AREA)


def _originals(seq, frames: np.ndarray) -> Iterator[np.ndarray]:
    """The input's own RGB image of each frame index in ``frames`` (ascending)."""
    if seq.video_selection is None:
        for i in frames:
            yield decode_image(seq.image_paths[int(i)])
        return
    reader = VideoReader(seq.source, seq.video_selection, 0.0)
    for i in frames:
        yield reader.read(int(i)).image
