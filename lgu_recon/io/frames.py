"""Input loading: image folders, TUM-style folders and video files become a :class:`Sequence`.

:func:`open_sequence` is the entry point, assembling the steps of the other modules of ``io/``.  It
finds the images and their timestamps (:mod:`lgu_recon.io.sources`), selects
``frames[start:end:stride]`` (only selected frames are decoded), finds the calibration
(:mod:`lgu_recon.io.calib`), and checks every frame once.  Frames are not held: each is decoded
again when it is read and preprocessed (:mod:`lgu_recon.io.decode`): undistortion, then resize to
the working resolution, then a centre crop to multiples of 8, so that an hour of video takes the
memory of a few frames.  The intrinsics are scaled to match (pixel-centre convention,
``x' = (x + 0.5) * s - 0.5``, minus the crop offset).

Input layouts:

- image folder: ``*.png *.jpg *.jpeg``, natural sort; optional ``times.txt`` (a timestamp per line);
- TUM-style folder: ``rgb.txt`` (``timestamp rgb/file``), ``calib.txt``, optional ``depth.txt``;
  a folder with ``rgb/`` but no ``rgb.txt`` is read as the image folder ``rgb/``;
- video file: ``.mp4 .avi .mov .mkv .webm .m4v`` read with OpenCV, timestamps ``index / fps``.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from itertools import chain
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from lgu_recon.errors import InputError
from lgu_recon.io.calib import Calibration, calibration_warnings, find_calibration
from lgu_recon.io.decode import (DEFAULT_TARGET_AREA, WorkingResolution, image_size_text,
                                 preprocess_depth, preprocess_image, scale_intrinsics,
                                 undistortion_maps, valid_region, working_resolution)
from lgu_recon.io.sources import (RGB_DIR_NAME, RGB_LIST_NAME, VIDEO_SUFFIXES, RawFrame,
                                  VideoReader, check_depth_associated, empty_selection_error,
                                  frame_selection, image_folder_input, iter_folder_frames,
                                  iter_video_frames, open_video, read_folder_frame,
                                  selected_indices, tum_folder_input)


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


class FrameSource(Protocol):
    """Frames by their position ``0 .. n-1`` in the selection: a list of :class:`Frame`, or
    :class:`DecodedFrames` that reads them from the input."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Frame: ...


CACHED_FRAMES = 4
"""Decoded frames a :class:`Sequence` keeps, the most recently read: a pass over the frames reads
each a few times in a row (its features, then its image and depth)."""

_LOG_DEPTH_RANGE = (-4.0, 5.0)  # log10 metres covered by DepthStats' histogram
_BINS_PER_DECADE = 1000  # 0.23 % wide bins: the median within 0.12 %


@dataclass(frozen=True)
class DepthStats:
    """The sensor depth of a sequence's frames at the working resolution, counted as they load
    (before the range cut): ``frames`` with depth, their ``pixels``, the ``valid`` ones (> 0), the
    valid ones ``beyond`` the range cut (set to 0), and ``histogram``, the valid depths' counts in
    bins of ``1 / _BINS_PER_DECADE`` decade, for the median without holding every depth."""

    frames: int
    pixels: int
    valid: int
    beyond: int
    histogram: np.ndarray

    @staticmethod
    def of(depth: np.ndarray, depth_max: float | None) -> DepthStats:
        """The statistics of one ``(H, W)`` depth map."""
        values = depth[depth > 0]
        low, high = _LOG_DEPTH_RANGE
        bins = int((high - low) * _BINS_PER_DECADE)
        index = np.clip(((np.log10(values) - low) * _BINS_PER_DECADE).astype(np.int64), 0, bins - 1)
        beyond = 0 if depth_max is None else int((values > depth_max).sum())
        return DepthStats(1, depth.size, len(values), beyond, np.bincount(index, minlength=bins))

    def __add__(self, other: DepthStats) -> DepthStats:
        return DepthStats(self.frames + other.frames, self.pixels + other.pixels,
                          self.valid + other.valid, self.beyond + other.beyond,
                          self.histogram + other.histogram)

    def median(self) -> float | None:
        """The median valid depth in metres (the centre of its bin), None without valid depth."""
        if self.valid == 0:
            return None
        k = int(np.searchsorted(np.cumsum(self.histogram), (self.valid + 1) / 2))
        return float(10.0 ** (_LOG_DEPTH_RANGE[0] + (k + 0.5) / _BINS_PER_DECADE))


class DecodedFrames:
    """The selected frames decoded from the input at each read, none held: ``read(i)`` gives the
    raw frame, undistorted (``maps``), resized and cropped to ``resolution``, its depth beyond
    ``depth_max`` metres set to 0 (None: kept)."""

    def __init__(self, read: Callable[[int], RawFrame], count: int,
                 maps: tuple[np.ndarray, np.ndarray] | None, resolution: WorkingResolution,
                 depth_max: float | None):
        self.read, self.count, self.maps = read, count, maps
        self.resolution, self.depth_max = resolution, depth_max

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, i: int) -> Frame:
        raw = self.read(i)
        depth = None
        if raw.depth is not None:
            depth = preprocess_depth(raw.depth, self.maps, self.resolution)
            if self.depth_max is not None:
                depth[depth > self.depth_max] = 0.0
        return Frame(i, raw.timestamp, preprocess_image(raw.image, self.maps, self.resolution), depth)


class FrameField(collections.abc.Sequence):
    """``view[k]``: the field ``name`` (``image`` or ``depth``) of frame ``indices[k]`` of a
    :class:`Sequence`, read when asked for (a long recording's frames are never all held)."""

    def __init__(self, seq: Sequence, indices, name: str):
        self.seq, self.indices, self.name = seq, [int(i) for i in indices], name

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, k: int) -> np.ndarray:
        return getattr(self.seq[self.indices[k]], self.name)


@dataclass(eq=False)
class Sequence:
    """The selected frames of an input with their camera; ``seq[i]`` is frame ``i`` preprocessed
    (read from ``frames``, then each of ``transforms`` applied in order), the last
    :data:`CACHED_FRAMES` read kept.

    ``timestamps`` is ``(n,) float64`` seconds; ``depth_frames`` ``(n,) bool``: the frames with
    sensor depth.  ``intrinsics`` is ``(4,) float64`` ``[fx, fy, cx, cy]`` at the working
    resolution; ``calibration`` is for the original images of size ``original_size`` ``(H, W)``.
    ``image_paths`` holds the input file of each selected frame (None for video frames);
    ``video_selection`` the frames of the video ``source`` that were selected (None: not a video),
    so that they can be decoded again at the input's resolution.  ``depth_stats``: the sensor
    depth as it loaded (None: no depth).
    """

    name: str
    source: Path | None
    frames: FrameSource
    timestamps: np.ndarray
    depth_frames: np.ndarray
    intrinsics: np.ndarray
    calibration: Calibration
    original_size: tuple[int, int]
    image_paths: list[Path | None]
    timestamp_source: str
    warnings: list[str]
    valid: np.ndarray | None = None  # (H, W) bool: outside undistortion's black border (None: all)
    video_selection: slice | None = None
    transforms: tuple[Callable[[Frame], Frame], ...] = ()
    depth_stats: DepthStats | None = None
    _cache: OrderedDict = field(init=False, repr=False, default_factory=OrderedDict)
    _lock: threading.Lock = field(init=False, repr=False, default_factory=threading.Lock)

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, i: int) -> Frame:
        """Frame ``i``; one read at a time (a video's decoder and the cache are not
        thread-safe; the trajectory filler reads ahead on a thread of its own)."""
        i = range(len(self))[i]
        with self._lock:
            frame = self._cache.get(i)
            if frame is None:
                frame = self.frames[i]
                for transform in self.transforms:
                    frame = transform(frame)
                self._cache[i] = frame
                if len(self._cache) > CACHED_FRAMES:
                    self._cache.popitem(last=False)
            else:
                self._cache.move_to_end(i)
        return frame

    def __iter__(self) -> Iterator[Frame]:
        return (self[i] for i in range(len(self)))

    def with_transform(self, transform: Callable[[Frame], Frame], **changes) -> Sequence:
        """A copy whose frames also go through ``transform``, with the fields ``changes``."""
        return dataclasses.replace(self, transforms=self.transforms + (transform,), **changes)

    def images(self, indices) -> FrameField:
        """The images ``(H, W, 3) uint8`` of frames ``indices``, each read when asked for."""
        return FrameField(self, indices, "image")

    @property
    def size(self) -> tuple[int, int]:
        """Working resolution ``(H, W)``."""
        height, width = self[0].image.shape[:2]
        return height, width

    @property
    def has_depth(self) -> bool:
        return bool(self.depth_frames.any())

    @property
    def kind(self) -> str:
        """``video`` or ``photos``, from the capture times (see :data:`PHOTO_INTERVAL_S`)."""
        if (self.source is not None and self.source.is_file()) or (
                self.timestamp_source != "frame index" and len(self) > 1
                and np.median(np.diff(self.timestamps)) < PHOTO_INTERVAL_S):
            return "video"
        return "photos"


def sequence_from_frames(frames: list[Frame], *, name: str, intrinsics: np.ndarray,
                         calibration: Calibration | None, original_size: tuple[int, int],
                         timestamp_source: str = "synthetic", source: Path | None = None,
                         image_paths: list[Path | None] | None = None,
                         valid: np.ndarray | None = None) -> Sequence:
    """A :class:`Sequence` of frames already in memory (rendered, or made by a test)."""
    return Sequence(
        name=name, source=source, frames=frames,
        timestamps=np.array([f.timestamp for f in frames], np.float64),
        depth_frames=np.array([f.depth is not None for f in frames], bool),
        intrinsics=np.asarray(intrinsics, np.float64), calibration=calibration,
        original_size=original_size,
        image_paths=[None] * len(frames) if image_paths is None else image_paths,
        timestamp_source=timestamp_source, warnings=[], valid=valid)


# --- sequence assembly -----------------------------------------------------------------------


def build_sequence(
    raw_frames: Iterator[RawFrame],
    total: int,
    read: Callable[[int], RawFrame],
    *,
    source: Path,
    name: str,
    timestamp_source: str,
    calib: Path | None,
    calib_dirs: list[Path],
    working_size: tuple[int, int] | None,
    target_area: int,
    depth_max: float | None,
    progress: Callable[[int, int], None] | None,
) -> Sequence:
    """A :class:`Sequence` of the frames ``raw_frames``, which are decoded once here to check them
    and count their depth (:class:`DepthStats`), not kept: ``read(i)`` decodes frame ``i`` again
    whenever it is used.

    The first frame fixes the original size, the calibration (its file is used for EXIF), the
    undistortion maps and the working resolution.  ``total`` (the expected frame count, possibly
    an estimate for videos) is reported to ``progress(done, total)`` after each frame.
    """
    first = next(raw_frames)
    original_size = (first.image.shape[0], first.image.shape[1])
    calibration = find_calibration(calib, calib_dirs, first.image_path, original_size)
    maps = undistortion_maps(calibration, original_size)
    resolution = working_resolution(original_size, working_size, target_area)
    timestamps, image_paths, depth_frames = [], [], []
    stats: DepthStats | None = None
    for raw in chain([first], raw_frames):
        if raw.image.shape != first.image.shape:
            raise InputError(
                f"image {raw.image_path} is {image_size_text(raw.image)} but {first.image_path} is "
                f"{image_size_text(first.image)}; all images must have the same size"
            )
        if raw.depth is not None:
            counted = DepthStats.of(preprocess_depth(raw.depth, maps, resolution), depth_max)
            stats = counted if stats is None else stats + counted
        timestamps.append(raw.timestamp)
        image_paths.append(raw.image_path)
        depth_frames.append(raw.depth is not None)
        if progress is not None:
            progress(len(timestamps), max(total, len(timestamps)))
    intrinsics = np.array([calibration.fx, calibration.fy, calibration.cx, calibration.cy])
    return Sequence(
        name=name,
        source=source,
        frames=DecodedFrames(read, len(timestamps), maps, resolution, depth_max),
        timestamps=np.array(timestamps, np.float64),
        depth_frames=np.array(depth_frames, bool),
        intrinsics=scale_intrinsics(intrinsics, resolution),
        calibration=calibration,
        original_size=original_size,
        image_paths=image_paths,
        timestamp_source=timestamp_source,
        warnings=calibration_warnings(calibration, original_size, calib_dirs),
        valid=valid_region(maps, original_size, resolution),
        depth_stats=stats,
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
    depth_max: float | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Sequence:
    """Open ``frames[start:end:stride]`` of an image folder, TUM-style folder or video file.

    Every selected frame is decoded once to check it (and to count its depth); frames are decoded
    again whenever they are read (:class:`DecodedFrames`), so that memory does not grow with the
    length of the input.  ``calib`` overrides any ``calib.txt``; ``depth_dir`` gives 16-bit depth
    PNGs (value / ``depth_scale`` = metres) matched to the images in order; ``use_depth=False``
    ignores all depth; depth beyond ``depth_max`` metres (the sensor's range) is set to 0.  ``working_size`` ``(H, W)`` fixes the working resolution, else images are shrunk to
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
        lambda i: read_folder_frame(folder, indices[i], depth_scale),
        source=path,
        name=path.resolve().name,
        timestamp_source=folder.timestamp_source,
        calib=calib,
        calib_dirs=folder.calib_dirs,
        working_size=working_size,
        target_area=target_area,
        depth_max=depth_max,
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
    median = None if seq.depth_stats is None else seq.depth_stats.median()
    if median is None:
        return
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
            VideoReader(path, selection, fps).read,
            source=path,
            name=path.stem,
            timestamp_source="video fps" if fps > 0 else "frame index",
            calib=calib,
            calib_dirs=[path.resolve().parent],
            working_size=working_size,
            target_area=target_area,
            depth_max=None,
            progress=progress,
        )
    finally:
        capture.release()
    return dataclasses.replace(seq, video_selection=selection)
