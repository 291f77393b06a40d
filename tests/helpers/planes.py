"""Sensor depth of scenes made of planes, for the point-to-plane tests."""

import torch

from lgu_recon.geometry import projective, se3


def plane_inverse_depth(pose: torch.Tensor, planes, intrinsics: torch.Tensor, h: int,
                        w: int) -> torch.Tensor:
    """Inverse depth ``(h, w)`` float64 of the world planes ``planes`` (``(normal, offset)`` with
    ``n . X = offset``) seen from world-to-camera ``pose (7,)`` through the grid of
    ``intrinsics (4,)``: the nearest plane hit along each grid ray (0 where none is)."""
    rays = projective.planar_rays(intrinsics.double(), h, w, dtype=torch.float64, device=None)[0]
    pose = pose.double()
    R = se3.quat_to_matrix(pose[3:])
    centre = -(R.T @ pose[:3])
    dirs = R.T @ rays  # world directions, camera z = 1
    depth = torch.full((h * w,), float("inf"), dtype=torch.float64)
    for n, off in planes:
        n = torch.tensor(n, dtype=torch.float64)
        t = (off - n @ centre) / (n @ dirs)
        depth = torch.where((t > 0) & (t < depth), t, depth)
    return (1.0 / depth).view(h, w)
