"""COLMAP sparse models (pycolmap 4.x): the reconstruction object, its files, its images.

``OUT/images/`` holds the export images (:mod:`lgu_recon.io.export`), undistorted with the
calibration's distortion, and ``OUT/sparse/0/`` the model (binary by default, or text): one
PINHOLE camera (SIMPLE_RADIAL or RADIAL where the model estimated the lens's distortion), one image per
registered frame with its pose and its measured keypoints, and Points3D with colours and tracks
(what they are measured from: :mod:`lgu_recon.recon.sparse_model`).

Conventions: lgu-recon puts pixel centres at integer coordinates; COLMAP puts the centre of the
top-left pixel at ``(0.5, 0.5)``.  The camera's principal point and every 2D point are shifted by
:data:`COLMAP_PIXEL_OFFSET` on the way out.  Poses: COLMAP stores ``cam_from_world``
(world-to-camera), set through each image's trivial frame (``rig_from_world``, the rig being the
camera itself).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from lgu_recon.config.options import COLMAP_FORMATS
from lgu_recon.geometry import se3
from lgu_recon.io.atomic import write_bytes_atomic

COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP image coordinate = lgu-recon pixel coordinate + 0.5."""

JPEG_QUALITY = 95


@dataclass
class Observations:
    """``M`` observations: ``point (M,)`` index into the points, ``image (M,)`` index into the
    registered frames, ``uv (M, 2)`` float64 lgu-recon pixel coordinates."""

    point: np.ndarray
    image: np.ndarray
    uv: np.ndarray

    @classmethod
    def empty(cls) -> "Observations":
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))

    def __len__(self) -> int:
        return len(self.point)

    def lengths(self) -> np.ndarray:
        """``(P,)`` observations of each point ``0 .. max(point)``."""
        return np.bincount(self.point, minlength=int(self.point.max()) + 1 if len(self) else 0)

    def select(self, keep: np.ndarray) -> "Observations":
        """The observations where ``keep (M,) bool``, points renumbered ``0 ..`` in order."""
        _, point = np.unique(self.point[keep], return_inverse=True)
        return Observations(point.astype(np.int64).reshape(-1), self.image[keep], self.uv[keep])


def workspace_image_names(paths: list[Path | None]) -> list[str]:
    """File names for ``OUT/images/``: each input file's name when every frame has a distinct one
    (so they match the dataset, e.g. for :mod:`lgu_recon.eval.colmap`), else ``frame_NNNNNN.png``
    (video input or clashing names)."""
    names = [p.name if p is not None else None for p in paths]
    if all(names) and len(set(names)) == len(names):
        return names
    return [f"frame_{i:06d}.png" for i in range(len(paths))]


def encode_image(image: np.ndarray, name: str) -> bytes:
    """``(H, W, 3) uint8`` RGB -> file bytes in the format of ``name``'s suffix (PNG unless .jpg
    or .jpeg, which get JPEG quality 95)."""
    jpeg = name.lower().endswith((".jpg", ".jpeg"))
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if jpeg else []
    ok, buf = cv2.imencode(".jpg" if jpeg else ".png", image[..., ::-1], params)
    if not ok:
        raise RuntimeError(f"OpenCV could not encode image {name}")
    return buf.tobytes()


# --- observations ---------------------------------------------------------------------------


def nearest_keyframe(n_frames: int, keyframes: np.ndarray) -> np.ndarray:
    """For each frame index ``0 .. n-1`` the position in ``keyframes (K,)`` (sorted frame indices)
    of the keyframe nearest in index (the earlier one on ties)."""
    frames = np.arange(n_frames)
    right = np.clip(np.searchsorted(keyframes, frames), 0, len(keyframes) - 1)
    left = np.clip(right - 1, 0, len(keyframes) - 1)
    use_left = np.abs(frames - keyframes[left]) <= np.abs(keyframes[right] - frames)
    return np.where(use_left, left, right)


# --- the model -------------------------------------------------------------------------------


def pinhole_camera(intrinsics: np.ndarray, size: tuple[int, int], camera_id: int = 1):
    """The ``pycolmap.Camera`` (PINHOLE) of images ``size (H, W)`` with lgu-recon intrinsics
    ``[fx, fy, cx, cy]``, the principal point shifted to COLMAP's pixel convention."""
    import pycolmap

    H, W = size
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    return pycolmap.Camera(model="PINHOLE", width=W, height=H, camera_id=camera_id,
                           params=[fx, fy, cx + COLMAP_PIXEL_OFFSET, cy + COLMAP_PIXEL_OFFSET])


def camera_intrinsics(camera) -> np.ndarray:
    """``[fx, fy, cx, cy]`` ``(4,)`` of a pinhole or radial ``pycolmap.Camera`` in lgu-recon's
    pixel convention (the inverse of :func:`pinhole_camera`)."""
    return np.array([camera.focal_length_x, camera.focal_length_y,
                     camera.principal_point_x - COLMAP_PIXEL_OFFSET,
                     camera.principal_point_y - COLMAP_PIXEL_OFFSET], dtype=np.float64)


LENS_MODELS = {"none": ("SIMPLE_PINHOLE", 0), "k1": ("SIMPLE_RADIAL", 1), "k1k2": ("RADIAL", 2)}
"""COLMAP's one-focal camera model, and its number of radial terms, for each lens the model may
estimate: none, radial k1, radial k1 k2."""


def camera_distortion(camera) -> tuple[float, ...]:
    """The radial distortion of a ``pycolmap.Camera`` in OpenCV order ``(k1, k2, p1, p2)``
    (COLMAP's SIMPLE_RADIAL and RADIAL are OpenCV's model with those terms only); ``()`` for
    a pinhole."""
    extra = [float(camera.params[i]) for i in camera.extra_params_idxs()]
    return tuple((extra + [0.0] * 4)[:4]) if any(extra) else ()


@contextmanager
def single_focal(camera, lens: str = "none") -> Iterator[None]:
    """A PINHOLE ``pycolmap.Camera`` with one focal length for both axes (the mean of the two)
    inside the block, with ``lens``'s radial terms (:data:`LENS_MODELS`, starting at 0): an
    adjustment inside refines one focal length, as square pixels have, and the distortion.
    After the block a pinhole is PINHOLE again; a radial camera keeps its model and terms."""
    import pycolmap

    fx, fy, cx, cy = (float(v) for v in camera.params)
    model, terms = LENS_MODELS[lens]
    camera.model = getattr(pycolmap.CameraModelId, model)
    camera.params = [(fx + fy) / 2, cx, cy] + [0.0] * terms
    try:
        yield
    finally:
        if lens == "none":
            f, cx, cy = (float(v) for v in camera.params)
            camera.model = pycolmap.CameraModelId.PINHOLE
            camera.params = [f, f, cx, cy]


def build_reconstruction(intrinsics: np.ndarray, size: tuple[int, int], names: list[str],
                         poses_c2w: np.ndarray, xyz: np.ndarray, rgb: np.ndarray,
                         obs: Observations):
    """A ``pycolmap.Reconstruction``: one PINHOLE camera, registered images ``names`` with
    camera-to-world ``poses_c2w (N, 7)``, points ``xyz (P, 3)`` / ``rgb (P, 3) uint8`` with
    tracks ``obs`` (every point observed at least once); reprojection errors computed."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pinhole_camera(intrinsics, size))
    order = np.lexsort((obs.point, obs.image))
    image, point, uv = obs.image[order], obs.point[order], obs.uv[order] + COLMAP_PIXEL_OFFSET
    starts = np.searchsorted(image, np.arange(len(names) + 1))
    w2c = se3.inv(torch.as_tensor(poses_c2w, dtype=torch.float64)).numpy()
    for m, name in enumerate(names):
        keypoints = uv[starts[m]:starts[m + 1]]
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[m, 3:]), w2c[m, :3])
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=name, keypoints=np.ascontiguousarray(keypoints), camera_id=1,
                           image_id=m + 1),
            cam_from_world)
    point2d_idx = np.arange(len(image)) - starts[image]
    by_point = np.argsort(point, kind="stable")
    bounds = np.searchsorted(point[by_point], np.arange(len(xyz) + 1))
    for p in range(len(xyz)):
        rows = by_point[bounds[p]:bounds[p + 1]]
        track = pycolmap.Track([pycolmap.TrackElement(int(image[r]) + 1, int(point2d_idx[r]))
                                for r in rows])
        rec.add_point3D(xyz[p].astype(np.float64), track, rgb[p].astype(np.uint8))
    rec.update_point_3d_errors()
    return rec


def write_model(rec, model_dir: Path, fmt: str = "binary") -> None:
    """Write ``rec`` into ``model_dir`` (``sparse/0``) as ``binary`` or ``text``, atomically: into
    a sibling temporary folder first, which then replaces ``model_dir``."""
    if fmt not in COLMAP_FORMATS:
        raise ValueError(f"unknown COLMAP format {fmt!r}; use 'binary' or 'text'")
    model_dir = Path(model_dir)
    model_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = model_dir.with_name(f".{model_dir.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        if fmt == "text":
            rec.write_text(str(tmp))
        else:
            rec.write_binary(str(tmp))
        if model_dir.exists():
            shutil.rmtree(model_dir)
        os.replace(tmp, model_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# --- dense maps ------------------------------------------------------------------------------


def write_array(path: Path, array: np.ndarray) -> None:
    """Write ``(H, W)`` or ``(H, W, C)`` float32 as a COLMAP dense map (``NAME.geometric.bin``):
    the text header ``W&H&C&``, then the values little-endian float32, channel by channel, each a
    row-major ``(H, W)`` plane (COLMAP's ``mvs/mat.h``)."""
    array = np.asarray(array, dtype="<f4")
    planes = array[..., None] if array.ndim == 2 else array
    H, W, C = planes.shape
    data = np.ascontiguousarray(planes.transpose(2, 0, 1)).tobytes()
    write_bytes_atomic(Path(path), f"{W}&{H}&{C}&".encode() + data)


def read_array(path: Path) -> np.ndarray:
    """Read a COLMAP dense map written by COLMAP or :func:`write_array`: ``(H, W)`` when it has
    one channel, else ``(H, W, C)``, float32."""
    raw = Path(path).read_bytes()
    fields, start = [], 0
    for _ in range(3):
        end = raw.index(b"&", start)
        fields.append(int(raw[start:end]))
        start = end + 1
    W, H, C = fields
    planes = np.frombuffer(raw, dtype="<f4", count=W * H * C, offset=start).reshape(C, H, W)
    return planes[0].copy() if C == 1 else planes.transpose(1, 2, 0).copy()
