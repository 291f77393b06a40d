"""Coloured, oriented point clouds from keyframe depth maps.

Normals come from the depth maps themselves (cross product of the differences of neighbouring
back-projected points: central, or one-sided next to a hole or the border), oriented towards the
camera that saw the pixel; an isolated pixel's normal faces the camera along the viewing ray.
:func:`voxel_downsample` averages positions, colours and normals per voxel, so the averaged
normal keeps that orientation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from lgu_recon.geometry import se3

Tensor = torch.Tensor


@dataclass
class PointSet:
    """Points ``(N, 3)`` float64 world, ``rgb (N, 3) uint8``, unit ``normals (N, 3)`` float32."""

    xyz: np.ndarray
    rgb: np.ndarray
    normals: np.ndarray

    def __len__(self) -> int:
        return len(self.xyz)


def backproject_camera(depth: Tensor, intrinsics: Tensor) -> Tensor:
    """Camera-frame points ``(K, H, W, 3)`` of depth maps ``(K, H, W)`` (pixel centres at
    integer coordinates, ``intrinsics (4,)`` ``[fx, fy, cx, cy]``)."""
    K, H, W = depth.shape
    fx, fy, cx, cy = intrinsics.to(depth.dtype).unbind(-1)
    v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype, device=depth.device),
                          torch.arange(W, dtype=depth.dtype, device=depth.device), indexing="ij")
    return torch.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth.expand(K, H, W)], -1)


def _difference(p: Tensor, m: Tensor, dim: int) -> tuple[Tensor, Tensor]:
    """Difference of points ``p (K, 3, H, W)`` along ``dim`` (2: y, 3: x) and where it exists:
    central where both neighbours are valid (``m (K, 1, H, W)``), else one-sided with the valid
    one (the pixel itself must be valid)."""
    def shifted(t: Tensor, step: int) -> Tensor:
        pad = [0, 0, 0, 0]
        pad[(3 - dim) * 2 + (1 if step > 0 else 0)] = 1
        padded = F.pad(t, pad)
        n = t.shape[dim]
        return padded.narrow(dim, 1 if step > 0 else 0, n)

    fwd, bwd = shifted(p, 1), shifted(p, -1)
    mf, mb = shifted(m, 1) * m, shifted(m, -1) * m
    one_sided = torch.where(mf > 0, fwd - p, torch.where(mb > 0, p - bwd, torch.zeros_like(p)))
    diff = torch.where((mf * mb) > 0, fwd - bwd, one_sided)
    return diff, ((mf + mb) > 0)[:, 0]


def depth_normals(points: Tensor, valid: Tensor) -> Tensor:
    """Unit camera-frame normals ``(K, H, W, 3)`` of camera points ``(K, H, W, 3)``.

    Central differences along x and y where both neighbours are ``valid (K, H, W)``, one-sided
    where one is; the negated viewing ray where a direction has no valid neighbour.  Every normal
    faces the camera (``n . p < 0``).
    """
    p = points.permute(0, 3, 1, 2)
    m = valid[:, None].to(points.dtype)
    dx, okx = _difference(p, m, 3)
    dy, oky = _difference(p, m, 2)
    n = torch.cross(dx, dy, dim=1)  # (K, 3, H, W)
    norm = torch.sqrt((n * n).sum(1, keepdim=True))
    ok = (okx & oky)[:, None] & (norm > 1e-12)
    ray = -p / torch.sqrt((p * p).sum(1, keepdim=True)).clamp(min=1e-12)
    n = torch.where(ok, n / norm.clamp(min=1e-12), ray)
    facing = (n * p).sum(1, keepdim=True) > 0
    return torch.where(facing, -n, n).permute(0, 2, 3, 1)


def keyframe_points(depth: Tensor, mask: Tensor, poses_c2w: Tensor, images: Tensor,
                    intrinsics: Tensor, chunk: int = 8) -> PointSet:
    """World points of the ``mask``-ed pixels of keyframe depth maps.

    Args:
        depth: ``(K, H, W)`` depth (0 = invalid); mask: ``(K, H, W)`` bool pixels to keep.
        poses_c2w: ``(K, 7)`` camera-to-world poses (the world points get their dtype).
        images: ``(K, H, W, 3)`` uint8 RGB.
        intrinsics: ``(4,)`` working-resolution pinhole.
        chunk: keyframes processed at once (memory ~ ``40 chunk H W`` floats).
    """
    xyz, rgb, normals = [], [], []
    for k0 in range(0, len(depth), chunk):
        d, m = depth[k0:k0 + chunk], mask[k0:k0 + chunk]
        cam = backproject_camera(d, intrinsics)
        n = depth_normals(cam, m & (d > 0))[m]
        pose = poses_c2w[k0 + torch.nonzero(m, as_tuple=True)[0]]
        xyz.append(se3.act(pose, cam[m].to(pose.dtype)).cpu())
        normals.append(se3.quat_rotate(pose[:, 3:], n.to(pose.dtype)).float().cpu())
        rgb.append(images[k0:k0 + chunk][m].cpu())
    return PointSet(xyz=torch.cat(xyz).double().numpy(),
                    rgb=torch.cat(rgb).numpy().astype(np.uint8), normals=torch.cat(normals).numpy())


def voxel_downsample(points: PointSet, voxel: float, device=None) -> PointSet:
    """Mean position, colour and normal (renormalised) of the points in each voxel of size
    ``voxel`` (a grid anchored at the origin), in torch on ``device``; voxels in key order
    (the same voxels and means as open3d's ``voxel_down_sample``, 3x faster on the CPU)."""
    if len(points) == 0:
        return points
    xyz = torch.as_tensor(points.xyz, dtype=torch.float64, device=device)
    cells = torch.floor(xyz / voxel).long()
    cells -= cells.min(0).values
    span = cells.max(0).values + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, inverse, counts = torch.unique(keys, return_inverse=True, return_counts=True)

    def mean(values: Tensor) -> Tensor:
        total = torch.zeros(len(counts), values.shape[1], dtype=values.dtype, device=values.device)
        return total.index_add_(0, inverse, values) / counts[:, None].to(values.dtype)

    rgb = mean(torch.as_tensor(points.rgb, device=device).double())
    normals = mean(torch.as_tensor(points.normals, device=device).double())
    normals = normals / normals.norm(dim=1, keepdim=True).clamp(min=1e-12)
    return PointSet(xyz=mean(xyz).cpu().numpy(),
                    rgb=torch.round(rgb).clamp(0, 255).to(torch.uint8).cpu().numpy(),
                    normals=normals.float().cpu().numpy())
