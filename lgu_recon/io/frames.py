"""Input loading: image folders, TUM-style folders and video files become a :class:`Sequence`.

:func:`open_sequence` is the entry point.  It finds the images and their timestamps, selects
``frames[start:end:stride]`` (only selected frames are decoded), finds the calibration, and
preprocesses every frame: undistortion, then resize to the working resolution, then a centre crop
to multiples of 8.  The intrinsics are scaled to match (pixel-centre convention,
``x' = (x + 0.5) * s - 0.5``, minus the crop offset).

Input layouts:

- image folder: ``*.png *.jpg *.jpeg``, natural sort; optional ``times.txt`` (a timestamp per line);
- TUM-style folder: ``rgb.txt`` (``timestamp rgb/file``), ``calib.txt``, optional ``depth.txt``;
  a folder with ``rgb/`` but no ``rgb.txt`` is read as the image folder ``rgb/``;
- video file: ``.mp4 .avi .mov .mkv .webm .m4v`` read with OpenCV, timestamps ``index / fps``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import cv2
import numpy as np

from lgu_recon.errors import InputError
from lgu_recon.io.calib import Calibration, exif_focal_35mm, guess_calibration, read_calib

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
"""File suffixes (lower case) read as images in an image folder."""

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
"""File suffixes (lower case) read as video files."""

CALIB_FILE_NAME = "calib.txt"
TIMES_FILE_NAME = "times.txt"
RGB_LIST_NAME = "rgb.txt"
DEPTH_LIST_NAME = "depth.txt"
RGB_DIR_NAME = "rgb"

DEPTH_MAX_TIME_DIFFERENCE = 0.02
"""Largest |t_rgb - t_depth| in seconds for a depth image to be associated with an rgb frame."""

SIZE_MULTIPLE = 8
"""The working resolution's height and width are multiples of this."""

DEFAULT_TARGET_AREA = 384 * 512
"""Default working-resolution pixel count (images are only ever shrunk to reach it)."""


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
    ``image_paths`` holds the input file of each selected frame (None for video frames).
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
    def timestamps(self) -> np.ndarray:
        """Frame timestamps in seconds, ``(n,) float64``."""
        return np.array([frame.timestamp for frame in self.frames], dtype=np.float64)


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


@dataclass(frozen=True)
class RawFrame:
    """One selected input frame as decoded, before preprocessing.

    ``image`` is ``(H, W, 3) uint8`` RGB at the original size; ``depth`` is ``(H, W) float32``
    metres at the original size, or None.
    """

    timestamp: float
    image: np.ndarray
    image_path: Path | None
    depth: np.ndarray | None


@dataclass(frozen=True)
class FolderInput:
    """The images of a folder input (image folder or TUM-style) before frame selection.

    ``timestamps`` is ``(n,) float64`` for the ``n`` images.  ``depth_paths`` holds the depth image
    of each image (None where no depth could be associated), or is None without depth;
    ``depth_listing`` is the file or folder the depth images come from, for messages.
    ``calib_dirs`` are the folders searched for ``calib.txt``, in order.
    """

    images: list[Path]
    timestamps: np.ndarray
    timestamp_source: str
    calib_dirs: list[Path]
    depth_paths: list[Path | None] | None
    depth_listing: Path | None


# --- file listing and ordering ---------------------------------------------------------------

_DIGIT_RUN = re.compile(r"([0-9]+)")


def natural_sort_key(name: str) -> list[str | int]:
    """Sort key ordering digit runs by value: ``img2`` before ``img10`` (case-insensitive)."""
    parts = _DIGIT_RUN.split(name.casefold())
    return [int(part) if index % 2 else part for index, part in enumerate(parts)]


def numeric_stem(path: Path) -> float | None:
    """The file stem as a finite number (``1305031102.175.png`` -> 1305031102.175), else None."""
    try:
        value = float(path.stem)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def sort_frame_files(paths: Iterable[Path]) -> list[Path]:
    """Files in sequence order: by stem value when every stem is a number, else natural sort.

    Sorting numeric stems by value keeps decimal timestamps with different digit counts in time
    order (``1.5`` before ``1.25`` would be wrong); for integer stems both orders agree.
    """
    paths = list(paths)
    stems = [numeric_stem(path) for path in paths]
    if paths and all(stem is not None for stem in stems):
        order = sorted(range(len(paths)), key=lambda i: (stems[i], natural_sort_key(paths[i].name)))
        return [paths[i] for i in order]
    return sorted(paths, key=lambda path: natural_sort_key(path.name))


def list_files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    """Files in ``folder`` whose suffix (case-insensitive) is in ``suffixes``, in sequence order.

    Hidden files (name starting with ``.``, e.g. macOS ``._img.jpg`` resource forks) are skipped.
    """
    files = (
        entry
        for entry in folder.iterdir()
        if entry.suffix.lower() in suffixes and not entry.name.startswith(".") and entry.is_file()
    )
    return sort_frame_files(files)


# --- timestamp and list files ----------------------------------------------------------------


def content_lines(path: Path) -> Iterator[tuple[int, list[str]]]:
    """``(line number, tokens)`` of each non-empty line of a text file, ``#`` comments removed."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {path} ({exc}); pass a readable text file") from None
    for line_number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split("#", 1)[0].split()
        if tokens:
            yield line_number, tokens


def parse_timestamp(token: str, path: Path, line_number: int) -> float:
    """A timestamp token as seconds; InputError naming the file and line when it is not a number."""
    try:
        value = float(token)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise InputError(
            f"{path} line {line_number}: {token!r} is not a timestamp; write seconds as a number"
        )
    return value


def read_timestamped_list(path: Path) -> list[tuple[float, str]]:
    """Entries ``(timestamp, relative file)`` of a TUM list file (``rgb.txt``, ``depth.txt``)."""
    entries = []
    for line_number, tokens in content_lines(path):
        if len(tokens) < 2:
            raise InputError(
                f"{path} line {line_number}: expected 'timestamp file', found {' '.join(tokens)!r}"
            )
        entries.append((parse_timestamp(tokens[0], path, line_number), tokens[1]))
    return entries


def read_times_txt(path: Path) -> np.ndarray:
    """Timestamps of a KITTI-style ``times.txt`` (one per line), ``(n,) float64`` seconds."""
    times = [parse_timestamp(tokens[0], path, number) for number, tokens in content_lines(path)]
    return np.array(times, dtype=np.float64)


def associate_nearest(
    queries: np.ndarray, references: np.ndarray, max_difference: float
) -> np.ndarray:
    """Index of the nearest reference time for each query time, -1 where none is within range.

    ``queries`` is ``(n,)``, ``references`` ``(m,)`` (any order); returns ``(n,) int64``.
    """
    result = np.full(len(queries), -1, dtype=np.int64)
    if len(references) == 0:
        return result
    order = np.argsort(references, kind="stable")
    sorted_refs = references[order]
    insertion = np.searchsorted(sorted_refs, queries)
    left = np.clip(insertion - 1, 0, len(sorted_refs) - 1)
    right = np.clip(insertion, 0, len(sorted_refs) - 1)
    use_left = np.abs(queries - sorted_refs[left]) <= np.abs(sorted_refs[right] - queries)
    nearest = np.where(use_left, left, right)
    close = np.abs(sorted_refs[nearest] - queries) <= max_difference
    result[close] = order[nearest[close]]
    return result


# --- frame selection -------------------------------------------------------------------------


def frame_selection(start: int, end: int | None, stride: int) -> slice:
    """The checked selection ``slice(start, end, stride)``; InputError for an invalid one.

    ``start >= 0``, ``stride >= 1`` and ``end`` (exclusive) None or greater than ``start``.
    """
    if start < 0:
        raise InputError(f"start frame must be >= 0, got {start}")
    if stride < 1:
        raise InputError(f"frame stride must be >= 1, got {stride}")
    if end is not None and end <= start:
        raise InputError(f"empty frame selection: end ({end}) must be greater than start ({start})")
    return slice(start, end, stride)


def selected_indices(count: int, selection: slice) -> list[int]:
    """The indices of ``count`` frames that ``selection`` keeps, like ``frames[selection]``."""
    return list(range(count)[selection])


def is_selected(index: int, selection: slice) -> bool:
    """Whether frame ``index`` of a stream of unknown length is kept by ``selection``."""
    if index < selection.start or (selection.stop is not None and index >= selection.stop):
        return False
    return (index - selection.start) % selection.step == 0


def empty_selection_error(source: Path, selection: slice, frame_count: int) -> InputError:
    """The error for a selection that keeps no frame of the ``frame_count`` frames of ``source``."""
    end = "end" if selection.stop is None else selection.stop
    return InputError(
        f"no frames selected from {source}: it has {frame_count} frames and the selection is "
        f"[{selection.start}:{end}:{selection.step}]; lower start"
    )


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


def decode_image(path: Path) -> np.ndarray:
    """Decode an image file to ``(H, W, 3) uint8`` RGB; InputError naming it when that fails."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(
            f"cannot decode image {path}: corrupt or not an image; remove or replace it"
        )
    try:
        return to_rgb8(raw)
    except ValueError as exc:
        raise InputError(f"cannot use image {path}: {exc}; convert it to 8-bit RGB") from None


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


# --- calibration lookup ----------------------------------------------------------------------


def find_calibration(
    calib: Path | None, calib_dirs: list[Path], first_image: Path | None, size: tuple[int, int]
) -> Calibration:
    """The calibration of images of size ``(H, W)``.

    Order: the ``calib`` argument (``--calib``), ``calib.txt`` in the first of ``calib_dirs`` that
    has one, the EXIF 35 mm-equivalent focal of ``first_image``, the 1.2*max(W, H) guess.
    """
    if calib is not None:
        return read_calib(Path(calib), source=f"--calib {calib}")
    for folder in calib_dirs:
        candidate = folder / CALIB_FILE_NAME
        if candidate.is_file():
            return read_calib(candidate)
    focal_35mm = exif_focal_35mm(first_image) if first_image is not None else None
    height, width = size
    return guess_calibration(width, height, focal_35mm)


def calibration_warnings(
    calibration: Calibration, size: tuple[int, int], calib_dirs: list[Path]
) -> list[str]:
    """User-visible warnings about ``calibration`` for images of size ``(H, W)``."""
    height, width = size
    warnings = []
    if calibration.guessed:
        where = f" or put {CALIB_FILE_NAME} in {calib_dirs[0]}" if calib_dirs else ""
        warnings.append(
            f"no calibration found: assumed focal 1.2*max(W, H) = {calibration.fx:.1f} px; "
            f"pass --calib FILE (fx fy cx cy [k1 k2 p1 p2 [k3]]){where}"
        )
    if not (0 <= calibration.cx < width and 0 <= calibration.cy < height):
        warnings.append(
            f"calibration {calibration.source}: principal point ({calibration.cx:.1f}, "
            f"{calibration.cy:.1f}) lies outside the {width}x{height} images; "
            "is it for another image size?"
        )
    return warnings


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


def preprocess_image(
    image: np.ndarray,
    maps: tuple[np.ndarray, np.ndarray] | None,
    resolution: WorkingResolution,
) -> np.ndarray:
    """Undistort (bilinear), resize (area) and crop an ``(H, W, 3) uint8`` image to working size."""
    if maps is not None:
        image = cv2.remap(image, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return resize_and_crop(image, resolution, cv2.INTER_AREA)


def preprocess_depth(
    depth: np.ndarray,
    maps: tuple[np.ndarray, np.ndarray] | None,
    resolution: WorkingResolution,
) -> np.ndarray:
    """Undistort, resize and crop an ``(H, W) float32`` depth map with nearest-neighbour sampling
    (depths are never blended); pixels that come from outside the image become 0 (invalid)."""
    if maps is not None:
        depth = cv2.remap(
            depth, maps[0], maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT
        )
    return resize_and_crop(depth, resolution, cv2.INTER_NEAREST_EXACT)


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


# --- folder inputs ---------------------------------------------------------------------------


def tum_folder_input(root: Path, depth_dir: Path | None, use_depth: bool) -> FolderInput:
    """A TUM-style folder: images and timestamps from ``rgb.txt``, depth from ``depth.txt``."""
    rgb_list = root / RGB_LIST_NAME
    entries = read_timestamped_list(rgb_list)
    if not entries:
        raise InputError(f"{rgb_list} lists no images; add 'timestamp rgb/file' lines")
    images = [root / relative for _, relative in entries]
    for image, (_, relative) in zip(images, entries):
        if not image.is_file():
            raise InputError(
                f"{rgb_list} lists {relative} but {image} does not exist; fix {RGB_LIST_NAME}"
            )
    timestamps = np.array([time for time, _ in entries], dtype=np.float64)
    depth_paths, depth_listing = None, None
    if use_depth and depth_dir is not None:
        depth_paths, depth_listing = match_depth_folder(depth_dir, images, root), depth_dir
    elif use_depth and (root / DEPTH_LIST_NAME).is_file():
        depth_listing = root / DEPTH_LIST_NAME
        depth_paths = associate_depth_list(depth_listing, timestamps, root)
    return FolderInput(images, timestamps, RGB_LIST_NAME, [root], depth_paths, depth_listing)


def associate_depth_list(depth_list: Path, timestamps: np.ndarray, root: Path) -> list[Path | None]:
    """The depth image of ``depth.txt`` nearest in time (within 0.02 s) to each of the ``(n,)``
    rgb ``timestamps``; None where there is none."""
    entries = read_timestamped_list(depth_list)
    depth_times = np.array([time for time, _ in entries], dtype=np.float64)
    nearest = associate_nearest(timestamps, depth_times, DEPTH_MAX_TIME_DIFFERENCE)
    return [root / entries[i][1] if i >= 0 else None for i in nearest]


def image_folder_input(
    images_dir: Path, root: Path, depth_dir: Path | None, use_depth: bool
) -> FolderInput:
    """A plain image folder ``images_dir``: ``root`` itself, or ``root/rgb`` without ``rgb.txt``."""
    images = list_files(images_dir, IMAGE_SUFFIXES)
    if not images:
        if not any(images_dir.iterdir()):
            raise InputError(
                f"folder {images_dir} is empty; pass a folder of images or a video file"
            )
        raise InputError(
            f"no images ({', '.join('*' + s for s in IMAGE_SUFFIXES)}) in {images_dir}; "
            "pass a folder of images, a TUM-style folder or a video file"
        )
    timestamps, timestamp_source = folder_timestamps(images, unique_dirs([images_dir, root]))
    calib_dirs = unique_dirs([images_dir.resolve(), images_dir.resolve().parent])
    depth_paths = None
    if use_depth and depth_dir is not None:
        depth_paths = match_depth_folder(depth_dir, images, images_dir)
    return FolderInput(images, timestamps, timestamp_source, calib_dirs, depth_paths, depth_dir)


def unique_dirs(folders: list[Path]) -> list[Path]:
    """``folders`` without repeats, first occurrence kept."""
    return list(dict.fromkeys(folders))


def folder_timestamps(images: list[Path], times_dirs: list[Path]) -> tuple[np.ndarray, str]:
    """Timestamps ``(n,) float64`` of the ``n`` ordered ``images`` and where they came from.

    ``times.txt`` in the first of ``times_dirs`` that has one (its line count must equal ``n``),
    else the file stems when all are numbers, else the frame index.
    """
    for folder in times_dirs:
        times_file = folder / TIMES_FILE_NAME
        if times_file.is_file():
            times = read_times_txt(times_file)
            if len(times) != len(images):
                raise InputError(
                    f"{times_file} has {len(times)} timestamps but {images[0].parent} has "
                    f"{len(images)} images; give one timestamp per image or remove "
                    f"{TIMES_FILE_NAME}"
                )
            return times, TIMES_FILE_NAME
    stems = [numeric_stem(image) for image in images]
    if all(stem is not None for stem in stems):
        return np.array(stems, dtype=np.float64), "file names"
    return np.arange(len(images), dtype=np.float64), "frame index"


def match_depth_folder(depth_dir: Path, images: list[Path], images_dir: Path) -> list[Path | None]:
    """The depth PNGs of ``depth_dir`` matched one-to-one, in sequence order, to ``images``."""
    if not depth_dir.is_dir():
        raise InputError(f"depth folder {depth_dir} not found; pass a folder of 16-bit depth PNGs")
    depths = list_files(depth_dir, (".png",))
    if len(depths) != len(images):
        raise InputError(
            f"depth folder {depth_dir} has {len(depths)} PNG files but {images_dir} has "
            f"{len(images)} images; give exactly one depth PNG per image"
        )
    return list(depths)


def check_depth_associated(folder: FolderInput, indices: list[int]) -> None:
    """InputError naming the depth listing when a selected image has no associated depth image."""
    if folder.depth_paths is None:
        return
    for i in indices:
        if folder.depth_paths[i] is None:
            raise InputError(
                f"{folder.depth_listing}: no depth image within {DEPTH_MAX_TIME_DIFFERENCE} s of "
                f"{folder.images[i].name} (t={folder.timestamps[i]:.6f}); add it or disable depth"
            )


def iter_folder_frames(
    folder: FolderInput, indices: list[int], depth_scale: float
) -> Iterator[RawFrame]:
    """Decode the selected images of ``folder`` (and their depth images) one at a time."""
    for i in indices:
        image = decode_image(folder.images[i])
        depth = None
        depth_path = folder.depth_paths[i] if folder.depth_paths is not None else None
        if depth_path is not None:
            depth = decode_depth(depth_path, depth_scale)
            if depth.shape != image.shape[:2]:
                raise InputError(
                    f"depth image {depth_path} is {image_size_text(depth)} but its image "
                    f"{folder.images[i]} is {image_size_text(image)}; depth must match its image"
                )
        yield RawFrame(float(folder.timestamps[i]), image, folder.images[i], depth)


# --- video inputs ----------------------------------------------------------------------------


def open_video(path: Path) -> cv2.VideoCapture:
    """An opened OpenCV capture of a video file; InputError when OpenCV cannot open it."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise InputError(
            f"cannot open video {path}: corrupt or unsupported format; re-encode it as H.264 .mp4"
        )
    return capture


def iter_video_frames(
    capture: cv2.VideoCapture, path: Path, selection: slice, fps: float
) -> Iterator[RawFrame]:
    """Decode the selected frames of a video (skipped frames are only grabbed, not converted).

    Timestamps are ``index / fps`` (the frame index when ``fps`` is 0).
    """
    index = 0
    while selection.stop is None or index < selection.stop:
        if not capture.grab():
            break
        if is_selected(index, selection):
            ok, bgr = capture.retrieve()
            if not ok:
                raise InputError(
                    f"cannot decode frame {index} of video {path}; re-encode the video"
                )
            timestamp = index / fps if fps > 0 else float(index)
            yield RawFrame(timestamp, to_rgb8(bgr), None, None)
        index += 1
    if index == 0:
        raise InputError(
            f"cannot read any frame of video {path}: corrupt or unsupported codec; re-encode it"
        )
    if index <= selection.start:
        raise empty_selection_error(path, selection, index)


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
    return build_sequence(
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
        return build_sequence(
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
