"""Projective ops on the inverse-depth parameterisation (DROID-SLAM's ``projective_ops``).

A pixel ``(u, v)`` of frame ``i`` with inverse depth ``d`` is the homogeneous point
``X = [(u - cx)/fx, (v - cy)/fy, 1, d]``.  Poses are world-to-camera, so ``G_ij = G_j G_i^-1``
maps points of frame ``i`` into frame ``j``.  Intrinsics are ``[fx, fy, cx, cy]`` of the grid the
depth lives on (the 1/8 grid in the SLAM state).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from . import se3

Tensor = torch.Tensor

MIN_DEPTH = 0.2
"""A reprojection is valid when the homogeneous depth (depth_j / depth_i) exceeds this."""


def coords_grid(h: int, w: int, *, dtype=torch.float32, device=None) -> Tensor:
    """Pixel coordinates ``(h, w, 2)`` as ``(x, y)``."""
    y, x = torch.meshgrid(torch.arange(h, dtype=dtype, device=device),
                          torch.arange(w, dtype=dtype, device=device), indexing="ij")
    return torch.stack([x, y], dim=-1)


def iproj(disps: Tensor, intrinsics: Tensor) -> Tensor:
    """Back-project inverse depth ``(..., h, w)`` to homogeneous points ``(..., h, w, 4)``.

    ``intrinsics`` is ``(4,)`` or broadcastable ``(..., 4)``.
    """
    h, w = disps.shape[-2:]
    fx, fy, cx, cy = (intrinsics[..., k, None, None] for k in range(4))
    g = coords_grid(h, w, dtype=disps.dtype, device=disps.device)
    x = (g[..., 0] - cx) / fx
    y = (g[..., 1] - cy) / fy
    x, y = torch.broadcast_tensors(x, y)
    x, y, d = torch.broadcast_tensors(x, y, disps)
    return torch.stack([x, y, torch.ones_like(d), d], dim=-1)


def proj(X: Tensor, intrinsics: Tensor) -> Tensor:
    """Project homogeneous points ``(..., 4)`` to pixels ``(..., 2)``.

    Depths below 0.1 are replaced by 1 to keep the result finite; such points are marked
    invalid by :func:`projective_transform`.
    """
    fx, fy, cx, cy = (intrinsics[..., k] for k in range(4))
    while fx.dim() < X.dim() - 1:
        fx, fy, cx, cy = fx[..., None], fy[..., None], cx[..., None], cy[..., None]
    Z = X[..., 2]
    Z = torch.where(Z < 0.1, torch.ones_like(Z), Z)
    return torch.stack([fx * X[..., 0] / Z + cx, fy * X[..., 1] / Z + cy], dim=-1)


def proj_jacobian(X: Tensor, intrinsics: Tensor) -> Tensor:
    """Jacobian ``(..., 2, 4)`` of :func:`proj` with respect to the homogeneous point."""
    fx, fy = intrinsics[..., 0], intrinsics[..., 1]
    while fx.dim() < X.dim() - 1:
        fx, fy = fx[..., None], fy[..., None]
    X_, Y_, Z_ = X[..., 0], X[..., 1], X[..., 2]
    Z_ = torch.where(Z_ < 0.1, torch.ones_like(Z_), Z_)
    o = torch.zeros_like(Z_)
    d = 1.0 / Z_
    row_u = torch.stack([fx * d, o, -fx * X_ * d * d, o], dim=-1)
    row_v = torch.stack([o, fy * d, -fy * Y_ * d * d, o], dim=-1)
    return torch.stack([row_u, row_v], dim=-2)


def act_jacobian(X: Tensor) -> Tensor:
    """Jacobian ``(..., 4, 6)`` of ``exp(xi) * X`` at ``xi = 0`` for homogeneous ``X (..., 4)``."""
    x, y, z, w = X.unbind(-1)
    o = torch.zeros_like(x)
    rows = [
        [w, o, o, o, z, -y],
        [o, w, o, -z, o, x],
        [o, o, w, y, -x, o],
        [o, o, o, o, o, o],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


@dataclass
class Reprojection:
    """Result of :func:`projective_transform` for ``E`` edges on an ``(h, w)`` grid."""

    coords: Tensor  # (E, h, w, 2) pixel coordinates in frame j
    valid: Tensor  # (E, h, w) float, 1 where the point is in front of both cameras
    Ji: Tensor | None = None  # (E, h, w, 2, 6) d coords / d xi_i (left perturbation of G_i)
    Jj: Tensor | None = None  # (E, h, w, 2, 6) d coords / d xi_j
    Jz: Tensor | None = None  # (E, h, w, 2) d coords / d disp_i


def projective_transform(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor,
                         jj: Tensor, *, jacobian: bool = False) -> Reprojection:
    """Reproject the pixels of frames ``ii`` into frames ``jj``.

    Args:
        poses: ``(P, 7)`` world-to-camera poses.
        disps: ``(P, h, w)`` inverse depth.
        intrinsics: ``(4,)`` ``[fx, fy, cx, cy]`` of the ``(h, w)`` grid.
        ii, jj: ``(E,)`` source and target frame indices.
        jacobian: also return the Jacobians for bundle adjustment.
    """
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))  # (E, 7)
    Xi = iproj(disps[ii], intrinsics)  # (E, h, w, 4)
    Xj = se3.act4(Gij[:, None, None, :], Xi)
    coords = proj(Xj, intrinsics)
    valid = (Xj[..., 2] > MIN_DEPTH).to(disps.dtype)
    if not jacobian:
        return Reprojection(coords, valid)
    Jp = proj_jacobian(Xj, intrinsics)  # (E, h, w, 2, 4)
    Jj = Jp @ act_jacobian(Xj)  # (E, h, w, 2, 6)
    Ji = -se3.adjoint_transpose(Gij[:, None, None, None, :], Jj)
    e4 = torch.zeros(4, dtype=poses.dtype, device=poses.device)
    e4[3] = 1.0
    dXdz = se3.act4(Gij, e4.expand(Gij.shape[0], 4))  # (E, 4) = [t_ij, 1]
    Jz = (Jp @ dXdz[:, None, None, :, None])[..., 0]  # (E, h, w, 2)
    return Reprojection(coords, valid, Ji, Jj, Jz)


def induced_flow(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor, jj: Tensor,
                 *, beta: float = 0.5) -> Tensor:
    """Mean induced flow magnitude ``(E,)`` of edges ``i -> j``, in grid pixels (DROID's
    ``frame_distance``): ``beta`` times the full flow plus ``1 - beta`` times the flow of the
    translation alone.  Edges with under 75% valid pixels get 1000.
    """
    h, w = disps.shape[-2:]
    grid = coords_grid(h, w, dtype=disps.dtype, device=disps.device)
    full = projective_transform(poses, disps, intrinsics, ii, jj)
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))
    Xi = iproj(disps[ii], intrinsics)
    Xt = Xi.clone()
    Xt[..., :3] = Xi[..., :3] + Gij[:, None, None, :3] * Xi[..., 3:]
    trans = proj(Xt, intrinsics)
    valid = full.valid * (Xt[..., 2] > MIN_DEPTH).to(disps.dtype)
    mag_full = (full.coords - grid).norm(dim=-1)
    mag_trans = (trans - grid).norm(dim=-1)
    mag = beta * mag_full + (1 - beta) * mag_trans
    n_valid = valid.sum(dim=(1, 2))
    dist = (mag * valid).sum(dim=(1, 2)) / n_valid.clamp(min=1)
    return torch.where(n_valid > 0.75 * h * w, dist, torch.full_like(dist, 1000.0))
