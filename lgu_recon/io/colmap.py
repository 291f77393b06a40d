"""COLMAP sparse models (pycolmap 4.x) that COLMAP's MVS can continue from.

The output folder becomes a COLMAP dense workspace: ``OUT/images/`` holds the undistorted working
images and ``OUT/sparse/0/`` the model (binary by default, or text): one PINHOLE camera with the
working-resolution intrinsics, one image per registered frame with its pose, and Points3D with
colours and tracks, so that ``colmap patch_match_stereo --workspace_path OUT`` finds source images
and depth ranges from shared points.

Conventions: lgu-recon puts pixel centres at integer coordinates; COLMAP puts the centre of the
top-left pixel at ``(0.5, 0.5)``.  The camera's principal point and every 2D point are shifted by
:data:`COLMAP_PIXEL_OFFSET` on the way out.  Poses: COLMAP stores ``cam_from_world``
(world-to-camera), set through each image's trivial frame (``rig_from_world``, the rig being the
camera itself).

Observations (:func:`observe`): a point is observed in a registered frame when it projects inside
the frame, in front of it, and agrees (relative depth ``thresh``) with the dense depth of the
frame's nearest keyframe at the point's projection into that keyframe.  For a keyframe that is its
own depth map; for the frames between keyframes the nearest keyframe's view stands in for the
frame's own visibility (neighbouring frames differ by a few pixels of motion, so occlusions
barely change).  The 2D point is the projection of the 3D point with the frame's pose, so the
reprojection errors reflect only numerical precision: the points' information is in which images
observe them, not in measured keypoints.
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from lgu_recon.config.options import COLMAP_FORMATS
from lgu_recon.geometry import projective, se3
from lgu_recon.io.atomic import write_bytes_atomic

Tensor = torch.Tensor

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


def write_images(folder: Path, names: list[str], images: list[np.ndarray]) -> None:
    """Write the working images as ``folder/<name>`` atomically."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, image in zip(names, images):
        write_bytes_atomic(folder / name, encode_image(image, name))


# --- observations ----------------------------------------------------------------------------


def project(points: Tensor, poses_w2c: Tensor, intrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Pixels ``(M, P, 2)`` and depths ``(M, P)`` of world points ``(P, 3)`` in ``M`` views."""
    cam = se3.act(poses_w2c[:, None], points[None])
    z = cam[..., 2]
    zs = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
    return projective.pinhole(cam, zs, intrinsics), z


def inside_image(uv: Tensor, z: Tensor, size: tuple[int, int]) -> Tensor:
    """In front of the camera and inside the image ``(H, W)`` (pixel squares, centres at
    integers): ``-0.5 <= u < W - 0.5``, same for ``v``."""
    H, W = size
    u, v = uv.unbind(-1)
    return (z > 0) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)


def depth_agrees(uv: Tensor, z: Tensor, depth: Tensor, thresh: float) -> Tensor:
    """Projections ``uv (M, P, 2)`` at depth ``z (M, P)`` that are inside and agree with depth maps
    ``(M, H, W)`` (0 = invalid) at the nearest pixel: ``|depth - z| <= thresh * z``."""
    M, H, W = depth.shape
    ok = inside_image(uv, z, (H, W))
    u = torch.round(uv[..., 0]).clamp(0, W - 1).long()
    v = torch.round(uv[..., 1]).clamp(0, H - 1).long()
    d = torch.gather(depth.reshape(M, -1), 1, v * W + u)
    return ok & (d > 0) & ((d - z).abs() <= thresh * z)


def nearest_keyframe(n_frames: int, keyframes: np.ndarray) -> np.ndarray:
    """For each frame index ``0 .. n-1`` the position in ``keyframes (K,)`` (sorted frame indices)
    of the keyframe nearest in index (the earlier one on ties)."""
    frames = np.arange(n_frames)
    right = np.clip(np.searchsorted(keyframes, frames), 0, len(keyframes) - 1)
    left = np.clip(right - 1, 0, len(keyframes) - 1)
    use_left = np.abs(frames - keyframes[left]) <= np.abs(keyframes[right] - frames)
    return np.where(use_left, left, right)


def observe(points: Tensor, poses_w2c: Tensor, intrinsics: Tensor, size: tuple[int, int],
            keyframe_w2c: Tensor, keyframe_depth: Tensor, reference: np.ndarray,
            thresh: float = 0.03, chunk: int = 16) -> Observations:
    """Which registered frames observe which points (see the module docstring).

    Args:
        points: ``(P, 3)`` world points.
        poses_w2c: ``(N, 7)`` world-to-camera poses of the registered frames.
        intrinsics: ``(4,)`` working-resolution pinhole; size: ``(H, W)``.
        keyframe_w2c: ``(K, 7)``; keyframe_depth: ``(K, H, W)`` dense depth (0 = invalid).
        reference: ``(N,)`` index of the keyframe whose depth decides visibility in each frame.
        thresh: relative depth tolerance; chunk: frames processed at once.
    """
    ref = torch.as_tensor(reference, device=points.device)
    pts, imgs, uvs = [], [], []
    for m0 in range(0, len(poses_w2c), chunk):
        sl = slice(m0, m0 + chunk)
        uv, z = project(points, poses_w2c[sl], intrinsics)
        uv_k, z_k = project(points, keyframe_w2c[ref[sl]], intrinsics)
        seen = inside_image(uv, z, size) & depth_agrees(uv_k, z_k, keyframe_depth[ref[sl]], thresh)
        m, p = torch.nonzero(seen, as_tuple=True)
        pts.append(p.cpu())
        imgs.append((m + m0).cpu())
        uvs.append(uv[m, p].double().cpu())
    return Observations(point=torch.cat(pts).numpy(), image=torch.cat(imgs).numpy(),
                        uv=torch.cat(uvs).numpy().reshape(-1, 2))


def keep_tracks(obs: Observations, n_points: int,
                min_track: int) -> tuple[np.ndarray, Observations]:
    """Points with at least ``min_track`` observations: their indices ``(P',)`` and the
    observations renumbered to them."""
    length = np.bincount(obs.point, minlength=n_points)
    kept = np.flatnonzero(length >= min_track)
    new_index = np.full(n_points, -1, np.int64)
    new_index[kept] = np.arange(len(kept))
    sel = new_index[obs.point] >= 0
    return kept, Observations(point=new_index[obs.point[sel]], image=obs.image[sel],
                              uv=obs.uv[sel])


# --- the model -------------------------------------------------------------------------------


def build_reconstruction(intrinsics: np.ndarray, size: tuple[int, int], names: list[str],
                         poses_c2w: np.ndarray, xyz: np.ndarray, rgb: np.ndarray,
                         obs: Observations):
    """A ``pycolmap.Reconstruction``: one PINHOLE camera, registered images ``names`` with
    camera-to-world ``poses_c2w (N, 7)``, points ``xyz (P, 3)`` / ``rgb (P, 3) uint8`` with
    tracks ``obs`` (every point observed at least once); reprojection errors computed."""
    import pycolmap

    H, W = size
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(
        model="PINHOLE", width=W, height=H, camera_id=1,
        params=[fx, fy, cx + COLMAP_PIXEL_OFFSET, cy + COLMAP_PIXEL_OFFSET]))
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


def model_stats(rec) -> dict:
    """Counts and means of a reconstruction, for the report."""
    per_image = [rec.images[i].num_points3D for i in rec.reg_image_ids()]
    return {
        "registered_images": rec.num_reg_images(),
        "points3D": rec.num_points3D(),
        "observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "mean_observations_per_image": float(np.mean(per_image)) if per_image else 0.0,
        "min_observations_per_image": int(min(per_image)) if per_image else 0,
        "images_without_points": int(sum(n == 0 for n in per_image)),
        "mean_reprojection_error_px": (float(rec.compute_mean_reprojection_error())
                                       if rec.num_points3D() else 0.0),
    }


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


def write_colmap_model(model_dir: Path, *, intrinsics: np.ndarray, size: tuple[int, int],
                       names: list[str], poses_c2w: np.ndarray, xyz: np.ndarray, rgb: np.ndarray,
                       obs: Observations, fmt: str = "binary") -> dict:
    """Build the model (:func:`build_reconstruction`), write it to ``model_dir`` in ``fmt`` and
    return its :func:`model_stats`."""
    rec = build_reconstruction(intrinsics, size, names, poses_c2w, xyz, rgb, obs)
    write_model(rec, model_dir, fmt)
    return model_stats(rec)
