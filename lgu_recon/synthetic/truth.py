"""References to measure against: surface samples and distances, projection and ground-truth flow."""

from __future__ import annotations


import cv2
import numpy as np
import torch

from ..geometry import projective
from .scene import Scene


def _rect_areas(scene: Scene) -> np.ndarray:
    """Area of each rectangle ``(K,)`` in square metres."""
    return np.linalg.norm(np.cross(scene.edges_u, scene.edges_v), axis=1)


def sample_surface(scene: Scene, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """``n_points`` world points ``(n, 3)`` uniform over the scene's surface area.

    Includes surfaces that no camera of :func:`camera_path` sees (the back wall, parts hidden
    behind boxes).
    """
    areas = _rect_areas(scene)
    k = rng.choice(len(areas), size=n_points, p=areas / areas.sum())
    ab = rng.random((n_points, 2))
    return scene.origins[k] + ab[:, :1] * scene.edges_u[k] + ab[:, 1:] * scene.edges_v[k]


def surface_distance(scene: Scene, points: np.ndarray) -> np.ndarray:
    """Euclidean distance ``(n,)`` of world points ``(n, 3)`` to the nearest scene rectangle."""
    points = np.asarray(points, np.float64)
    rel = points[:, None, :] - scene.origins[None]
    a = np.clip((rel * scene.edges_u).sum(-1) / (scene.edges_u ** 2).sum(-1), 0.0, 1.0)
    b = np.clip((rel * scene.edges_v).sum(-1) / (scene.edges_v ** 2).sum(-1), 0.0, 1.0)
    closest = scene.origins + a[..., None] * scene.edges_u + b[..., None] * scene.edges_v
    return np.linalg.norm(points[:, None, :] - closest, axis=-1).min(1)


def backproject(depth: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """World points ``(H, W, 3)`` float64 of the pixel centres of a depth map ``(H, W)``."""
    fx, fy, cx, cy = intrinsics
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = depth.astype(np.float64)
    cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def project(points: np.ndarray, c2w: np.ndarray,
            intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(..., 2)`` and camera z ``(...)`` of world points ``(..., 3)``."""
    cam = (points - c2w[:3, 3]) @ c2w[:3, :3]
    z = cam[..., 2]
    uv = projective.pinhole(torch.from_numpy(cam), torch.from_numpy(z),
                            torch.as_tensor(intrinsics, dtype=torch.float64)).numpy()
    return uv, z


def ground_truth_flow(depth_i: np.ndarray, depth_j: np.ndarray, c2w_i: np.ndarray,
                      c2w_j: np.ndarray, intrinsics: np.ndarray,
                      rel_tol: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Optical flow from frame i to frame j given by depth and poses.

    Args:
        depth_i, depth_j: ``(H, W)`` depth maps (0 = invalid).
        c2w_i, c2w_j: ``(4, 4)`` camera-to-world poses.
        intrinsics: ``(4,)`` ``[fx fy cx cy]``.
        rel_tol: a pixel counts as visible in j when its projected z and ``depth_j`` (bilinear at
            the projection) differ by less than ``rel_tol * z``.

    Returns:
        ``flow (H, W, 2)`` float32 ``(du, dv)`` and ``valid (H, W)`` bool: the pixel has depth,
        lands inside frame j and is not occluded there (this also drops most pixels that land on
        a depth edge of frame j).
    """
    h, w = depth_i.shape
    uv, z = project(backproject(depth_i, c2w_i, intrinsics), c2w_j, intrinsics)
    v, u = np.mgrid[0:h, 0:w]
    flow = (uv - np.stack([u, v], -1)).astype(np.float32)
    inside = (depth_i > 0) & (z > 0) & (uv >= 0).all(-1) & (uv <= (w - 1, h - 1)).all(-1)
    map_uv = np.where(inside[..., None], uv, 0.0).astype(np.float32)
    z_j = cv2.remap(depth_j.astype(np.float32), map_uv[..., 0], map_uv[..., 1], cv2.INTER_LINEAR)
    valid = inside & (np.abs(z_j - z) < rel_tol * z)
    return flow, valid
