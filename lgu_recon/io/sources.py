"""Input sources and their timestamps: the files of image folders and TUM-style folders, listed
and ordered, their timestamp and list files, the selection ``frames[start:end:stride]``, and the
iteration over the selected frames of a folder or a video as decoded :class:`RawFrame` s (before
preprocessing, :mod:`lgu_recon.io.decode`), and the reading of one of them again by its position
(:func:`read_folder_frame`, :class:`VideoReader`)."""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lgu_recon.errors import InputError
from lgu_recon.io.decode import decode_depth, decode_image, image_size_text, to_rgb8

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
"""File suffixes (lower case) read as images in an image folder."""

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
"""File suffixes (lower case) read as video files."""

TIMES_FILE_NAME = "times.txt"
RGB_LIST_NAME = "rgb.txt"
DEPTH_LIST_NAME = "depth.txt"
RGB_DIR_NAME = "rgb"

DEPTH_MAX_TIME_DIFFERENCE = 0.02
"""Largest |t_rgb - t_depth| in seconds for a depth image to be associated with an rgb frame."""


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


def check_increasing(times: list[tuple[int, float]], path: Path) -> None:
    """InputError naming the file and line of the first ``(line number, timestamp)`` that does
    not come after the one before it: frames are tracked in the order of their timestamps."""
    for (_, before), (line_number, t) in zip(times, times[1:]):
        if t <= before:
            raise InputError(
                f"{path} line {line_number}: timestamp {t:.6f} does not come after {before:.6f}; "
                "list the frames in capture order, each with its own timestamp"
            )


def read_timestamped_list(path: Path) -> list[tuple[float, str]]:
    """Entries ``(timestamp, relative file)`` of a TUM list file (``rgb.txt``, ``depth.txt``),
    in strictly increasing time."""
    entries, numbered = [], []
    for line_number, tokens in content_lines(path):
        if len(tokens) < 2:
            raise InputError(
                f"{path} line {line_number}: expected 'timestamp file', found {' '.join(tokens)!r}"
            )
        entries.append((parse_timestamp(tokens[0], path, line_number), tokens[1]))
        numbered.append((line_number, entries[-1][0]))
    check_increasing(numbered, path)
    return entries


def read_times_txt(path: Path) -> np.ndarray:
    """Timestamps of a KITTI-style ``times.txt`` (one per line), ``(n,) float64`` seconds, in
    strictly increasing time."""
    numbered = [(number, parse_timestamp(tokens[0], path, number))
                for number, tokens in content_lines(path)]
    check_increasing(numbered, path)
    return np.array([t for _, t in numbered], dtype=np.float64)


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


def read_folder_frame(folder: FolderInput, i: int, depth_scale: float) -> RawFrame:
    """Decode image ``i`` of ``folder`` (and its depth image)."""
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
    return RawFrame(float(folder.timestamps[i]), image, folder.images[i], depth)


def iter_folder_frames(
    folder: FolderInput, indices: list[int], depth_scale: float
) -> Iterator[RawFrame]:
    """Decode the selected images of ``folder`` (and their depth images) one at a time."""
    for i in indices:
        yield read_folder_frame(folder, i, depth_scale)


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


def retrieve_video_frame(capture: cv2.VideoCapture, path: Path, index: int, fps: float) -> RawFrame:
    """The frame ``index`` that ``capture`` has just grabbed, timestamped ``index / fps`` (the
    index when ``fps`` is 0)."""
    ok, bgr = capture.retrieve()
    if not ok:
        raise InputError(f"cannot decode frame {index} of video {path}; re-encode the video")
    return RawFrame(index / fps if fps > 0 else float(index), to_rgb8(bgr), None, None)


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
            yield retrieve_video_frame(capture, path, index, fps)
        index += 1
    if index == 0:
        raise InputError(
            f"cannot read any frame of video {path}: corrupt or unsupported codec; re-encode it"
        )
    if index <= selection.start:
        raise empty_selection_error(path, selection, index)


class VideoReader:
    """The selected frames of a video read again after loading, by their position ``i`` in the
    selection.  Reading forward goes on with the open capture, grabbing the frames between;
    reading back opens the video again (seeking by frame number is not exact in every codec).
    Every pass over the frames (tracking, filling, the maps) walks them forward."""

    def __init__(self, path: Path, selection: slice, fps: float):
        self.path, self.selection, self.fps = path, selection, fps
        self._capture: cv2.VideoCapture | None = None
        self._next = 0  # the video index the capture reads next

    def read(self, i: int) -> RawFrame:
        index = self.selection.start + i * self.selection.step
        if self._capture is None or self._next > index:
            if self._capture is not None:
                self._capture.release()
            self._capture, self._next = open_video(self.path), 0
        while self._next <= index:
            if not self._capture.grab():
                raise InputError(f"video {self.path} ended before its frame {index} while it was "
                                 "read again: it changed during the run; run again")
            self._next += 1
        return retrieve_video_frame(self._capture, self.path, index, self.fps)
