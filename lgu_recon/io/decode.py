"""Decoding and preprocessing of frames: image and depth files to arrays, and the working
resolution (undistortion, resize, centre crop to multiples of 8) with the intrinsics to match."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from lgu_recon.errors import InputError
from lgu_recon.io.calib import Calibration

SIZE_MULTIPLE = 8
"""The working resolution's height and width are multiples of this."""

DEFAULT_TARGET_AREA = 384 * 512
"""Default working-resolution pixel count (images are only ever shrunk to reach it)."""


@dataclass(frozen=True)
class WorkingResolution:
    """How original images of size ``original`` become working images of size ``size``.

    Images are resized to ``scaled`` and then cropped at ``crop_offset`` ``(top, left)``.
    All sizes are ``(H, W)``.
    """

    original: tuple[int, int]
    scaled: tuple[int, int]
    crop_offset: tuple[int, int]
    size: tuple[int, int]

    @property
    def scale_xy(self) -> tuple[float, float]:
        """Resize factors ``(sx, sy)`` = scaled size / original size."""
        return self.scaled[1] / self.original[1], self.scaled[0] / self.original[0]



# --- decoding --------------------------------------------------------------------------------


def to_rgb8(image: np.ndarray) -> np.ndarray:
    """An OpenCV-decoded image as ``(H, W, 3) uint8`` RGB.

    Accepts ``(H, W)`` or ``(H, W, 1)`` grayscale (replicated), ``(H, W, 3)`` BGR and
    ``(H, W, 4)`` BGRA (alpha dropped), ``uint8`` or ``uint16`` (scaled by 255/65535).
    Raises ValueError for other layouts or pixel types.
    """
    if image.dtype == np.uint16:
        image = ((image.astype(np.uint32) + 128) // 257).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ValueError(f"unsupported pixel type {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 2:
        return np.ascontiguousarray(np.repeat(image[:, :, None], 3, axis=2))
    if image.ndim == 3 and image.shape[2] in (3, 4):
        return cv2.cvtColor(image[:, :, :3], cv2.COLOR_BGR2RGB)
    raise ValueError(f"unsupported image layout {image.shape}")


EXIF_ORIENTATION_TAG = 0x0112


EXIF_SUFFIXES = (".jpg", ".jpeg")
"""The format cameras write EXIF orientations into (reading it costs about 6 ms a file; OpenCV
turns TIFFs upright itself)."""


def exif_orientation(path: Path) -> int:
    """The EXIF orientation of an image file (1-8; 1, upright, when it has none or is not a
    JPEG, :data:`EXIF_SUFFIXES`)."""
    if path.suffix.lower() not in EXIF_SUFFIXES:
        return 1
    try:
        with Image.open(path) as image:
            value = image.getexif().get(EXIF_ORIENTATION_TAG, 1)
    except (OSError, ValueError):
        return 1
    return value if isinstance(value, int) and 1 <= value <= 8 else 1


def apply_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """``(H, W, ...)`` as stored -> as a viewer shows it under EXIF ``orientation``."""
    ops = {
        1: lambda x: x,
        2: lambda x: x[:, ::-1],
        3: lambda x: x[::-1, ::-1],
        4: lambda x: x[::-1],
        5: lambda x: np.swapaxes(x, 0, 1),
        6: lambda x: np.rot90(x, -1),
        7: lambda x: np.swapaxes(x, 0, 1)[::-1, ::-1],
        8: lambda x: np.rot90(x, 1),
    }
    return np.ascontiguousarray(ops[orientation](image))


def decode_image(path: Path) -> np.ndarray:
    """Decode an image file to ``(H, W, 3) uint8`` RGB, upright as its EXIF orientation says
    (phones store portrait photos sideways); InputError naming it when that fails."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(
            f"cannot decode image {path}: corrupt or not an image; remove or replace it"
        )
    try:
        rgb = to_rgb8(raw)
    except ValueError as exc:
        raise InputError(f"cannot use image {path}: {exc}; convert it to 8-bit RGB") from None
    return apply_orientation(rgb, exif_orientation(path))


def decode_depth(path: Path, depth_scale: float) -> np.ndarray:
    """A 16-bit depth PNG as ``(H, W) float32`` metres: value / ``depth_scale``; 0 = invalid."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(
            f"cannot decode depth image {path}: missing, corrupt or not a PNG; replace it"
        )
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise InputError(
            f"depth image {path} is {raw.dtype} with shape {raw.shape}; "
            "depth must be single-channel 16-bit PNG"
        )
    return raw.astype(np.float32) / np.float32(depth_scale)


def image_size_text(image: np.ndarray) -> str:
    """``"WxH"`` of an ``(H, W, ...)`` array, for messages."""
    return f"{image.shape[1]}x{image.shape[0]}"



# --- preprocessing geometry ------------------------------------------------------------------


def working_resolution(
    original_size: tuple[int, int],
    working_size: tuple[int, int] | None = None,
    target_area: int = DEFAULT_TARGET_AREA,
) -> WorkingResolution:
    """How images of ``original_size`` ``(H, W)`` are resized and cropped.

    With ``working_size`` ``(H, W)`` (multiples of 8) images are resized exactly to it.  Otherwise
    they are shrunk by ``s = min(1, sqrt(target_area / (H * W)))`` to ``(round(H*s), round(W*s))``
    and centre-cropped to multiples of 8 (KITTI 1226x370 -> 807x244 -> 800x240).
    """
    height, width = original_size
    if working_size is not None:
        work_h, work_w = working_size
        if work_h <= 0 or work_w <= 0 or work_h % SIZE_MULTIPLE or work_w % SIZE_MULTIPLE:
            raise InputError(
                f"working size {work_h}x{work_w} (HxW) must be positive multiples of "
                f"{SIZE_MULTIPLE}"
            )
        return WorkingResolution(original_size, (work_h, work_w), (0, 0), (work_h, work_w))
    if target_area <= 0:
        raise InputError(f"target area must be a positive number of pixels, got {target_area}")
    scale = min(1.0, math.sqrt(target_area / (height * width)))
    scaled_h, scaled_w = round(height * scale), round(width * scale)
    crop_h = scaled_h // SIZE_MULTIPLE * SIZE_MULTIPLE
    crop_w = scaled_w // SIZE_MULTIPLE * SIZE_MULTIPLE
    if crop_h == 0 or crop_w == 0:
        raise InputError(
            f"images of {width}x{height} are too small: the working resolution needs at least "
            f"{SIZE_MULTIPLE}x{SIZE_MULTIPLE} pixels; use larger images or a larger target area"
        )
    offset = ((scaled_h - crop_h) // 2, (scaled_w - crop_w) // 2)
    return WorkingResolution(original_size, (scaled_h, scaled_w), offset, (crop_h, crop_w))


def scale_intrinsics(intrinsics: np.ndarray, resolution: WorkingResolution) -> np.ndarray:
    """``(4,) [fx, fy, cx, cy]`` of the original images mapped to the working images.

    Pixel-centre convention: ``x' = (x + 0.5) * sx - 0.5 - left`` (and likewise for y), so
    ``fx' = fx * sx`` and ``cx' = (cx + 0.5) * sx - 0.5 - left``.  Returns ``(4,) float64``.
    """
    fx, fy, cx, cy = np.asarray(intrinsics, dtype=np.float64)
    sx, sy = resolution.scale_xy
    top, left = resolution.crop_offset
    return np.array(
        [fx * sx, fy * sy, (cx + 0.5) * sx - 0.5 - left, (cy + 0.5) * sy - 0.5 - top],
        dtype=np.float64,
    )


def undistortion_maps(
    calibration: Calibration, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray] | None:
    """OpenCV remap tables ``(map_x, map_y)``, each ``(H, W) float32``, that undistort images of
    size ``(H, W)`` keeping the calibrated K as the camera matrix; None without distortion."""
    if not calibration.has_distortion:
        return None
    height, width = size
    camera = calibration.matrix()
    dist = np.array(calibration.dist, dtype=np.float64)
    return cv2.initUndistortRectifyMap(camera, dist, None, camera, (width, height), cv2.CV_32FC1)


def undistort(image: np.ndarray, maps: tuple[np.ndarray, np.ndarray] | None,
              interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """``image`` remapped by :func:`undistortion_maps` ``maps`` (unchanged when None); pixels from
    outside the image become 0."""
    if maps is None:
        return image
    return cv2.remap(image, maps[0], maps[1], interpolation, borderMode=cv2.BORDER_CONSTANT)


def valid_region(
    maps: tuple[np.ndarray, np.ndarray] | None,
    size: tuple[int, int],
    resolution: WorkingResolution,
) -> np.ndarray | None:
    """``(H, W) bool`` at the working resolution: the pixels undistortion fills entirely from
    inside the original image of size ``(H, W)`` (the rest is the black border it leaves, which
    must not be matched or mapped); None when every pixel is valid."""
    if maps is None:
        return None
    inside = undistort(np.ones(size, np.float32), maps)
    valid = resize_and_crop(inside, resolution, cv2.INTER_AREA) > 0.999
    return None if valid.all() else valid


def preprocess_image(
    image: np.ndarray,
    maps: tuple[np.ndarray, np.ndarray] | None,
    resolution: WorkingResolution,
) -> np.ndarray:
    """Undistort (bilinear), resize (area) and crop an ``(H, W, 3) uint8`` image to working size."""
    return resize_and_crop(undistort(image, maps), resolution, cv2.INTER_AREA)


def preprocess_depth(
    depth: np.ndarray,
    maps: tuple[np.ndarray, np.ndarray] | None,
    resolution: WorkingResolution,
) -> np.ndarray:
    """Undistort, resize and crop an ``(H, W) float32`` depth map with nearest-neighbour sampling
    (depths are never blended); pixels that come from outside the image become 0 (invalid)."""
    return resize_and_crop(undistort(depth, maps, cv2.INTER_NEAREST), resolution,
                           cv2.INTER_NEAREST_EXACT)


def resize_and_crop(
    image: np.ndarray, resolution: WorkingResolution, interpolation: int
) -> np.ndarray:
    """Resize an ``(H, W, ...)`` array to ``resolution.scaled``, crop it to ``resolution.size``."""
    scaled_h, scaled_w = resolution.scaled
    if image.shape[:2] != (scaled_h, scaled_w):
        image = cv2.resize(image, (scaled_w, scaled_h), interpolation=interpolation)
    top, left = resolution.crop_offset
    height, width = resolution.size
    return np.ascontiguousarray(image[top : top + height, left : left + width])
