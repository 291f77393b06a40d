"""COLMAP models as trajectories, for comparing lgu-recon with COLMAP / GLOMAP SfM.

:func:`read_colmap_trajectory` reads a COLMAP sparse model (binary or text, via
``pycolmap.Reconstruction``) and turns each registered image's ``cam_from_world`` into a
camera-to-world TUM pose; :func:`image_timestamps` gives each image of a dataset folder its
timestamp, the same one lgu-recon writes in ``trajectory.txt``, so the two can be evaluated
against the same ground truth.  :func:`observation_errors` measures a model's reprojection error
per observation, the same way for lgu-recon's model and COLMAP's.
"""

from __future__ import annotations

import posixpath
from pathlib import Path

import numpy as np

from lgu_recon.errors import InputError
from lgu_recon.io.sources import (
    IMAGE_SUFFIXES,
    RGB_DIR_NAME,
    RGB_LIST_NAME,
    folder_timestamps,
    list_files,
    read_timestamped_list,
)
from lgu_recon.io.trajectory import Trajectory

MODEL_FILES = ("images.bin", "images.txt")
"""A folder holding one of these files is read as a COLMAP model."""

_MAX_DETAIL = 160
"""pycolmap error messages are cut to this many characters to keep ours to one line."""


def _normalise_name(name: str) -> str:
    """An image name as a POSIX relative path: ``./rgb\\\\0001.png`` -> ``rgb/0001.png``."""
    return posixpath.normpath(name.replace("\\", "/"))


def image_timestamps(dataset_dir: Path) -> dict[str, float]:
    """Timestamp (seconds) of every image of a dataset folder, by image name, in sequence order.

    * a TUM-style folder with ``rgb.txt``: its ``timestamp rgb/file`` lines (names as listed);
    * otherwise the image folder ``dataset_dir/rgb`` (when it exists) or ``dataset_dir`` itself,
      in lgu-recon's order (numeric stems by value, else natural sort), names relative to
      ``dataset_dir`` (``rgb/0001.png`` or ``0001.png``), timestamps as lgu-recon assigns them:
      ``times.txt`` when present, else numeric file stems, else the frame index 0, 1, 2, ...

    Raises:
        InputError: the folder is missing, ``rgb.txt`` is malformed, or there are no images.
    """
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise InputError(
            f"dataset folder {dataset_dir} not found; pass the folder holding the images"
        )
    rgb_list = dataset_dir / RGB_LIST_NAME
    if rgb_list.is_file():
        entries = read_timestamped_list(rgb_list)
        if not entries:
            raise InputError(f"{rgb_list} lists no images; add 'timestamp rgb/file' lines")
        return {_normalise_name(name): float(t) for t, name in entries}
    images_dir = dataset_dir / RGB_DIR_NAME
    if not images_dir.is_dir():
        images_dir = dataset_dir
    images = list_files(images_dir, IMAGE_SUFFIXES)
    if not images:
        raise InputError(
            f"no images ({', '.join('*' + s for s in IMAGE_SUFFIXES)}) in {images_dir}; "
            "pass a folder of images or a TUM-style folder with rgb.txt"
        )
    dirs = list(dict.fromkeys([images_dir, dataset_dir]))
    times, _ = folder_timestamps(images, dirs)
    return {
        image.relative_to(dataset_dir).as_posix(): float(t) for image, t in zip(images, times)
    }


def _first_line(exc: BaseException) -> str:
    """``exc`` as one short line: ``Type: first line of the message``."""
    text = str(exc).strip().splitlines()
    detail = text[0] if text else ""
    if len(detail) > _MAX_DETAIL:
        detail = detail[: _MAX_DETAIL - 3] + "..."
    return f"{type(exc).__name__}: {detail}" if detail else type(exc).__name__


def _has_model(folder: Path) -> bool:
    return any((folder / name).is_file() for name in MODEL_FILES)


def _load(folder: Path, shown: Path):
    """``pycolmap.Reconstruction`` of ``folder``; InputError naming ``shown`` when unreadable."""
    import pycolmap

    try:
        return pycolmap.Reconstruction(str(folder))
    except Exception as exc:  # pycolmap raises ValueError, IndexError, RuntimeError, ...
        raise InputError(
            f"COLMAP model in {shown} is unreadable ({_first_line(exc)}); pass a folder "
            "written by COLMAP (cameras, images, points3D as .bin or .txt)"
        ) from None


def _load_model(model_dir: Path):
    """The reconstruction in ``model_dir``, or in its sub-folders ``0``, ``1``, ... as COLMAP's
    mapper writes them (then the one with the most registered images)."""
    if not model_dir.is_dir():
        raise InputError(
            f"COLMAP model folder {model_dir} not found; pass the folder holding "
            "cameras/images/points3D (.bin or .txt), e.g. sparse/0"
        )
    if _has_model(model_dir):
        return _load(model_dir, model_dir)
    subdirs = sorted(d for d in model_dir.iterdir() if d.is_dir() and _has_model(d))
    if not subdirs:
        raise InputError(
            f"{model_dir} holds no COLMAP model (no images.bin or images.txt); pass the folder "
            "holding cameras/images/points3D (.bin or .txt), e.g. sparse/0"
        )
    models = [_load(d, d) for d in subdirs]
    return max(models, key=lambda rec: rec.num_reg_images())


def read_colmap_trajectory(model_dir: Path, timestamps_by_name: dict[str, float]) -> Trajectory:
    """The registered images of a COLMAP model as a camera-to-world trajectory, sorted by time.

    Each registered image's ``cam_from_world`` is inverted into a camera-to-world pose.  An
    image gets the timestamp of its name in ``timestamps_by_name``; names match exactly, or
    else by file name alone, so a model image ``0001.png`` matches the entry ``rgb/0001.png``
    and the other way round (a file name listed twice in different folders only matches
    exactly).  Images without a timestamp are left out.

    Args:
        model_dir: the model folder (``cameras``, ``images``, ``points3D``, plus ``rigs`` and
            ``frames`` from COLMAP 3.12 on, as ``.bin`` or ``.txt``), or a folder of numbered
            models (``sparse/`` holding ``0/``, ``1/``, ...): then the one with the most
            registered images is read.
        timestamps_by_name: image name -> timestamp in seconds, e.g. :func:`image_timestamps`.

    Raises:
        InputError: the folder is missing, holds no readable model, has no registered image, or
            none of its registered images has a name in ``timestamps_by_name``.
    """
    model_dir = Path(model_dir)
    rec = _load_model(model_dir)
    exact = {_normalise_name(name): float(t) for name, t in timestamps_by_name.items()}
    by_file: dict[str, float | None] = {}
    for name, t in exact.items():
        base = posixpath.basename(name)
        by_file[base] = None if base in by_file else t  # None: ambiguous file name
    times, matrices, unmatched = [], [], []
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        name = _normalise_name(image.name)
        t = exact.get(name)
        if t is None:
            t = by_file.get(posixpath.basename(name))
        if t is None:
            unmatched.append(image.name)
            continue
        world_from_cam = image.cam_from_world().inverse().matrix()
        T = np.eye(4)
        T[:3, :] = world_from_cam
        times.append(t)
        matrices.append(T)
    if not times:
        if not unmatched:
            raise InputError(
                f"COLMAP model in {model_dir} has no registered images; rerun the mapper or "
                "pass another model"
            )
        example = next(iter(exact), "none")
        raise InputError(
            f"none of the {len(unmatched)} registered images of the COLMAP model in {model_dir} "
            f"(e.g. {unmatched[0]!r}) has a timestamp (e.g. {example!r}); pass the dataset "
            "the model was built from"
        )
    order = np.argsort(np.array(times), kind="stable")
    return Trajectory.from_matrices(np.array(times)[order], np.stack(matrices)[order])


def observation_errors(rec) -> dict[int, np.ndarray]:
    """Reprojection error (px) of every observation, per registered image id of a
    ``pycolmap.Reconstruction``: the distance from the keypoint to its 3D point projected by the
    image's camera and pose.  (COLMAP's own mean averages the points' mean errors instead.)"""
    errors = {}
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        camera = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        R, t = np.asarray(pose.rotation.matrix()), np.asarray(pose.translation)
        uv, xyz = [], []
        for p in image.points2D:
            if p.has_point3D():
                uv.append(p.xy)
                xyz.append(rec.points3D[p.point3D_id].xyz)
        if not uv:
            errors[image_id] = np.zeros(0)
            continue
        cam = np.asarray(xyz) @ R.T + t
        proj = np.asarray(camera.img_from_cam(np.ascontiguousarray(cam), False))
        errors[image_id] = np.linalg.norm(proj - np.asarray(uv), axis=1)
    return errors
