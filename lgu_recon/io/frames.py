"""Input loading: image folders, TUM-style folders and video files become a :class:`Sequence`.

:func:`open_sequence` is the entry point, assembling the steps of the other modules of ``io/``.  It
finds the images and their timestamps (:mod:`lgu_recon.io.sources`), selects
``frames[start:end:stride]`` (only selected frames are decoded), finds the calibration
(:mod:`lgu_recon.io.calib`), and preprocesses every frame (:mod:`lgu_recon.io.decode`): undistortion, then resize to the working resolution, then a centre crop
to multiples of 8.  The intrinsics are scaled to match (pixel-centre convention,
``x' = (x + 0.5) * s - 0.5``, minus the crop offset).

Input layouts:

- image folder: ``*.png *.jpg *.jpeg``, natural sort; optional ``times.txt`` (a timestamp per line);
- TUM-style folder: ``rgb.txt`` (``timestamp rgb/file``), ``calib.txt``, optional ``depth.txt``;
  a folder with ``rgb/`` but no ``rgb.txt`` is read as the image folder ``rgb/``;
- video file: ``.mp4 .avi .mov .mkv .webm .m4v`` read with OpenCV, timestamps ``index / fps``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import cv2
import numpy as np

from lgu_recon.errors import InputError
from lgu_recon.io.calib import Calibration, calibration_warnings, find_calibration
from lgu_recon.io.decode import (DEFAULT_TARGET_AREA, image_size_text, preprocess_depth,
                                 preprocess_image, scale_intrinsics, undistortion_maps, valid_region,
                                 working_resolution)
from lgu_recon.io.sources import (RGB_DIR_NAME, RGB_LIST_NAME, VIDEO_SUFFIXES, RawFrame,
                                  check_depth_associated, empty_selection_error, frame_selection,
                                  image_folder_input, iter_folder_frames, iter_video_frames,
                                  open_video, selected_indices, tum_folder_input)


PHOTO_INTERVAL_S = 0.5
"""Frames at least this far apart (median), or images with no capture times at all, are photos:
interpolating a pose in time between them means nothing, so every one is a keyframe candidate.
A video file, and frames closer in time, are a video."""


@dataclass(eq=False)
class Frame:
    """One preprocessed frame.

    ``image`` is ``(H, W, 3) uint8`` RGB at the working resolution, undistorted; ``depth`` is
    ``(H, W) float32`` metres at the working resolution with 0 where invalid, or None.
    ``index`` is the position in the selected sequence (0..n-1).
    """

    index: int
    timestamp: float
    image: np.ndarray
    depth: np.ndarray | None


@dataclass(eq=False)
class Sequence:
    """All selected frames of an input, decoded and preprocessed, with their camera.

    ``intrinsics`` is ``(4,) float64`` ``[fx, fy, cx, cy]`` at the working resolution;
    ``calibration`` is for the original images of size ``original_size`` ``(H, W)``.
    ``image_paths`` holds the input file of each selected frame (None for video frames);
    ``video_selection`` the frames of the video ``source`` that were selected (None: not a video),
    so that they can be decoded again at the input's resolution.
    """

    name: str
    source: Path
    frames: list[Frame]
    intrinsics: np.ndarray
    calibration: Calibration
    original_size: tuple[int, int]
    image_paths: list[Path | None]
    timestamp_source: str
    warnings: list[str]
    has_depth: bool
    valid: np.ndarray | None = None  # (H, W) bool: outside undistortion's black border (None: all)
    video_selection: slice | None = None

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> Frame:
        return self.frames[i]

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    @property
    def size(self) -> tuple[int, int]:
        """Working resolution ``(H, W)``."""
        height, width = self.frames[0].image.shape[:2]
        return height, width

    @property
    def kind(self) -> str:
        """``video`` or ``photos``, from the capture times (see :data:`PHOTO_INTERVAL_S`)."""
        if self.source.is_file() or (self.timestamp_source != "frame index" and len(self) > 1
                                     and np.median(np.diff(self.timestamps)) < PHOTO_INTERVAL_S):
            return "video"
        return "photos"

    @property
    def timestamps(self) -> np.ndarray:
        """Frame timestamps in seconds, ``(n,) float64``."""
        return np.array([frame.timestamp for frame in self.frames], dtype=np.float64)


# --- sequence assembly -----------------------------------------------------------------------


def build_sequence(
    raw_frames: Iterator[RawFrame],
    total: int,
    *,
    source: Path,
    name: str,
    timestamp_source: str,
    calib: Path | None,
    calib_dirs: list[Path],
    working_size: tuple[int, int] | None,
    target_area: int,
    progress: Callable[[int, int], None] | None,
) -> Sequence:
    """Preprocess decoded frames into a :class:`Sequence`.

    The first frame fixes the original size, the calibration (its file is used for EXIF), the
    undistortion maps and the working resolution.  ``total`` (the expected frame count, possibly
    an estimate for videos) is reported to ``progress(done, total)`` after each frame.
    """
    first = next(raw_frames)
    original_size = (first.image.shape[0], first.image.shape[1])
    calibration = find_calibration(calib, calib_dirs, first.image_path, original_size)
    maps = undistortion_maps(calibration, original_size)
    resolution = working_resolution(original_size, working_size, target_area)
    frames: list[Frame] = []
    image_paths: list[Path | None] = []
    for raw in chain([first], raw_frames):
        if raw.image.shape != first.image.shape:
            raise InputError(
                f"image {raw.image_path} is {image_size_text(raw.image)} but {first.image_path} is "
                f"{image_size_text(first.image)}; all images must have the same size"
            )
        image = preprocess_image(raw.image, maps, resolution)
        depth = preprocess_depth(raw.depth, maps, resolution) if raw.depth is not None else None
        frames.append(Frame(len(frames), raw.timestamp, image, depth))
        image_paths.append(raw.image_path)
        if progress is not None:
            progress(len(frames), max(total, len(frames)))
    intrinsics = np.array([calibration.fx, calibration.fy, calibration.cx, calibration.cy])
    return Sequence(
        name=name,
        source=source,
        frames=frames,
        intrinsics=scale_intrinsics(intrinsics, resolution),
        calibration=calibration,
        original_size=original_size,
        image_paths=image_paths,
        timestamp_source=timestamp_source,
        warnings=calibration_warnings(calibration, original_size, calib_dirs),
        has_depth=any(frame.depth is not None for frame in frames),
        valid=valid_region(maps, original_size, resolution),
    )


def open_sequence(
    path: Path,
    *,
    calib: Path | None = None,
    depth_dir: Path | None = None,
    depth_scale: float = 5000.0,
    use_depth: bool = True,
    start: int = 0,
    end: int | None = None,
    stride: int = 1,
    working_size: tuple[int, int] | None = None,
    target_area: int = DEFAULT_TARGET_AREA,
    progress: Callable[[int, int], None] | None = None,
) -> Sequence:
    """Load ``frames[start:end:stride]`` of an image folder, TUM-style folder or video file.

    ``calib`` overrides any ``calib.txt``; ``depth_dir`` gives 16-bit depth PNGs (value /
    ``depth_scale`` = metres) matched to the images in order; ``use_depth=False`` ignores all
    depth.  ``working_size`` ``(H, W)`` fixes the working resolution, else images are shrunk to
    about ``target_area`` pixels.  ``progress(done, total)`` is called after each decoded frame.
    Raises :class:`InputError` for every problem with the input.
    """
    path = Path(path)
    selection = frame_selection(start, end, stride)
    if not (math.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(
            f"depth scale must be a positive number (depth PNG units per metre), got {depth_scale}"
        )
    if not path.exists():
        raise InputError(
            f"input {path} not found; pass a folder of images, a TUM-style folder or a video file"
        )
    if path.is_file():
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            raise InputError(
                f"input {path} is not a video ({' '.join(VIDEO_SUFFIXES)}); "
                "pass a video file or the folder holding the images"
            )
        if use_depth and depth_dir is not None:
            raise InputError(
                f"depth folder {depth_dir} needs an image-folder input, not the video {path}"
            )
        return open_video_sequence(path, selection, calib, working_size, target_area, progress)
    if (path / RGB_LIST_NAME).is_file():
        folder = tum_folder_input(path, depth_dir, use_depth)
    elif (path / RGB_DIR_NAME).is_dir():
        folder = image_folder_input(path / RGB_DIR_NAME, path, depth_dir, use_depth)
    else:
        folder = image_folder_input(path, path, depth_dir, use_depth)
    indices = selected_indices(len(folder.images), selection)
    if not indices:
        raise empty_selection_error(path, selection, len(folder.images))
    check_depth_associated(folder, indices)
    seq = build_sequence(
        iter_folder_frames(folder, indices, depth_scale),
        len(indices),
        source=path,
        name=path.resolve().name,
        timestamp_source=folder.timestamp_source,
        calib=calib,
        calib_dirs=folder.calib_dirs,
        working_size=working_size,
        target_area=target_area,
        progress=progress,
    )
    check_depth_scale(seq, depth_scale)
    return seq


DEPTH_RANGE_M = (0.1, 100.0)
"""Depth cameras see from about 10 cm (structured light) to tens of metres (time of flight,
stereo); a median outside this range means the depth PNG units are not what ``--depth-scale``
says."""


def check_depth_scale(seq: Sequence, depth_scale: float) -> None:
    """InputError naming ``--depth-scale`` when the median valid sensor depth is outside
    :data:`DEPTH_RANGE_M`."""
    valid = [frame.depth[frame.depth > 0] for frame in seq.frames if frame.depth is not None]
    values = np.concatenate(valid) if valid else np.zeros(0)
    if len(values) == 0:
        return
    median = float(np.median(values))
    low, high = DEPTH_RANGE_M
    if not low <= median <= high:
        raise InputError(
            f"{seq.source}: the sensor depth's median is {median:.3g} m with --depth-scale "
            f"{depth_scale:g} (PNG units per metre), outside the {low:g}-{high:g} m a depth camera "
            "sees; pass the sensor's --depth-scale (TUM and Kinect: 5000, RealSense: 1000)"
        )


def open_video_sequence(
    path: Path,
    selection: slice,
    calib: Path | None,
    working_size: tuple[int, int] | None,
    target_area: int,
    progress: Callable[[int, int], None] | None,
) -> Sequence:
    """Load the selected frames of a video file (see :func:`open_sequence`)."""
    capture = open_video(path)
    try:
        fps = capture.get(cv2.CAP_PROP_FPS)
        frame_count = max(int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
        seq = build_sequence(
            iter_video_frames(capture, path, selection, fps),
            len(selected_indices(frame_count, selection)),
            source=path,
            name=path.stem,
            timestamp_source="video fps" if fps > 0 else "frame index",
            calib=calib,
            calib_dirs=[path.resolve().parent],
            working_size=working_size,
            target_area=target_area,
            progress=progress,
        )
    finally:
        capture.release()
    return dataclasses.replace(seq, video_selection=selection)
