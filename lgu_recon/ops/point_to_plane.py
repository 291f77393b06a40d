"""Point-to-plane residuals between sensor depth maps: the geometry a depth camera measures
between two frames, as a pose-only term of the dense BA.

For an edge ``i -> j`` every grid pixel of frame ``i`` with a normal is back-projected,
``X_i = z_i ray``, and moved into frame ``j`` (``X' = G_ij X_i``, ``G_ij = T_j T_i^-1``).  Its
partner ``Y`` is frame ``j``'s sensor surface on the ray through ``X'``, at the inverse depth
and normal ``n`` interpolated bilinearly there (projective association, as KinectFusion's ICP;
the nearest grid pixel's point would lie up to half a grid pixel along the surface, where a
normal a few degrees off makes millimetres of residual).  The residual is the distance along
the normal, ``r = n . (Y - X')``, weighted by the sensor's noise, ``sigma_r^2 = sigma(z_i)^2 +
sigma(z_j)^2`` with ``sigma(z) = sigma0 + sigma2 z^2``
(:class:`~lgu_recon.config.options.SensorOptions`): far depth counts less.  A pair is dropped
where it is no one surface: a tap without a normal (a depth edge, a crease, a hole), the points
further apart along it than ``gate * Z'`` (an occlusion, a wrong start) or the normals more than 30
degrees apart; the rest are Huber-weighted at :data:`HUBER_SIGMAS` deviations.  The depths are
the sensor's and stay fixed, so only the poses move: the term adds to the pose system and leaves
the depths' Schur complement alone.

Jacobians with the BA's left retraction ``T <- Exp(xi) T``, ``xi = (v, w)``: ``d r / d xi_j =
-[n, X' x n]`` (``Y`` held: on a plane it moves along the plane, which ``n`` does not see);
pose ``i``'s follows as in the flow term, ``J_i = -J_j Ad(G_ij)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..config.options import SensorOptions
from ..geometry import projective, se3

Tensor = torch.Tensor

HUBER_SIGMAS = 2.0
"""Residuals beyond this many deviations are down-weighted (Huber)."""

PLANE_SIGMAS = 3.0
"""A pixel has a normal where the second differences of its inverse depth are within this many
of the sensor's deviations (in inverse depth, ``sigma(z) / z^2``) of a plane's, zero: across a
crease or a depth edge the central differences would mix two surfaces."""

NORMAL_COS = 0.866
"""A pair is one surface only where the two normals agree within 30 degrees (as KinectFusion's
ICP): at a crease the nearest target pixel may lie on the other plane."""


@dataclass
class Surfaces:
    """Each frame's sensor depth on the grid as points with normals."""

    points: Tensor  # (P, 3, hw) sensor points in the frame's camera (0 where none)
    normals: Tensor  # (P, 3, hw) unit normals facing the camera (0 where none)
    sigma: Tensor  # (P, hw) the depth's deviation, metres (sigma0 where none)
    has_depth: Tensor  # (P, hw) bool: a point
    has_normal: Tensor  # (P, hw) bool: a point with a normal
    disp: Tensor  # (P, hw) the inverse depth (0 where none)
    shape: tuple[int, int]  # the grid's (h, w)


def surfaces(disps_sens: Tensor, intrinsics: Tensor, sensor: SensorOptions) -> Surfaces:
    """:class:`Surfaces` of sensor inverse depth ``(P, h, w)`` (0 = none) on the grid of
    ``intrinsics (4,)``.  The normal at a pixel is the cross product of its central differences;
    it exists where the pixel and its four neighbours have depth and the surface there is a
    plane within the sensor's noise (:data:`PLANE_SIGMAS`)."""
    P, h, w = disps_sens.shape
    dtype, dev = disps_sens.dtype, disps_sens.device
    has = disps_sens > 0
    z = torch.where(has, 1.0 / disps_sens.clamp(min=1e-12), torch.zeros_like(disps_sens))
    rays = projective.planar_rays(intrinsics.reshape(4), h, w, dtype=dtype, device=dev)[0]
    points = z.reshape(P, 1, h * w) * rays  # (P, 3, hw)
    grid = points.view(P, 3, h, w)
    du = grid[..., 1:-1, 2:] - grid[..., 1:-1, :-2]
    dv = grid[..., 2:, 1:-1] - grid[..., :-2, 1:-1]
    n = torch.linalg.cross(du, dv, dim=1)  # (P, 3, h-2, w-2)
    # a plane's inverse depth is affine in the pixel: its second differences vanish, a depth
    # edge's do not
    d = disps_sens
    dc = d[:, 1:-1, 1:-1]
    zc = z[:, 1:-1, 1:-1]
    flat = PLANE_SIGMAS * sensor.sigma(zc) / zc.clamp(min=1e-12) ** 2  # inverse depth deviation
    near = has[:, 1:-1, 1:-1] & has[:, 1:-1, 2:] & has[:, 1:-1, :-2] & has[:, 2:, 1:-1] & has[:, :-2, 1:-1]
    near &= (d[:, 1:-1, 2:] + d[:, 1:-1, :-2] - 2 * dc).abs() < flat
    near &= (d[:, 2:, 1:-1] + d[:, :-2, 1:-1] - 2 * dc).abs() < flat
    norm = n.norm(dim=1)
    near &= norm > 0
    n = n / norm.clamp(min=1e-30)[:, None]
    facing = (n * grid[..., 1:-1, 1:-1]).sum(1, keepdim=True) > 0
    n = torch.where(facing, -n, n) * near[:, None]
    normals = torch.zeros_like(grid)
    normals[..., 1:-1, 1:-1] = n
    has_normal = torch.zeros_like(has)
    has_normal[:, 1:-1, 1:-1] = near
    sigma = sensor.sigma(z).reshape(P, h * w)
    return Surfaces(points, normals.view(P, 3, h * w), sigma, has.reshape(P, h * w),
                    has_normal.reshape(P, h * w), disps_sens.reshape(P, h * w), (h, w))


@dataclass
class PointToPlane:
    """Per-edge normal-equation pieces of the term (``J_i = -J_j Ad``, as the flow term's)."""

    Ad: Tensor  # (E, 6, 6) float64 Ad(G_ij)
    Hjj: Tensor  # (E, 6, 6) float64 sum of J_j^T W J_j
    gj: Tensor  # (E, 6) float64 J_j^T W r
    pairs: Tensor  # (E,) associated pixel pairs that carry weight


def linearize(poses: Tensor, surf: Surfaces, intrinsics: Tensor, ii: Tensor, jj: Tensor,
              weight: float, gate: float) -> PointToPlane:
    """The term's pieces for edges ``ii -> jj`` (``(E,)``) at world-to-camera ``poses (P, 7)``;
    ``intrinsics (4,)`` of the grid, ``weight`` the information of a residual of one deviation
    (the flow term's is its confidence times ``ops.ba.WEIGHT_SCALE`` per grid pixel squared)."""
    k = intrinsics.reshape(4)
    h, w = surf.shape
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))
    R = se3.quat_to_matrix(Gij[:, 3:]).to(surf.points.dtype)
    X = torch.baddbmm(Gij[:, :3, None].to(R.dtype), R, surf.points[ii])  # (E, 3, hw)
    Z = X[:, 2]
    front = Z > 1e-6
    Zs = torch.where(front, Z, torch.ones_like(Z))
    u = k[0] * X[:, 0] / Zs + k[2]
    v = k[1] * X[:, 1] / Zs + k[3]
    u0, v0 = u.floor(), v.floor()
    inside = (front & (u0 >= 0) & (u0 <= w - 2) & (v0 >= 0) & (v0 <= h - 2)
              & surf.has_normal[ii])
    fu, fv = u - u0, v - v0
    base = torch.where(inside, v0 * w + u0, torch.zeros_like(u0)).long()
    disp, nrm, sig = torch.zeros_like(Z), torch.zeros_like(X), torch.zeros_like(Z)
    planar = inside.clone()
    for off, tap in ((0, (1 - fu) * (1 - fv)), (1, fu * (1 - fv)), (w, (1 - fu) * fv),
                     (w + 1, fu * fv)):
        idx = base + off
        disp += tap * surf.disp[jj].gather(1, idx)
        nrm += tap[:, None] * surf.normals[jj].gather(2, idx[:, None].expand(-1, 3, -1))
        sig += tap * surf.sigma[jj].gather(1, idx)
        planar &= surf.has_normal[jj].gather(1, idx)
    N = nrm / nrm.norm(dim=1, keepdim=True).clamp(min=1e-30)
    # the target's point on the ray through X': X' scaled to the interpolated depth
    D = X * (1.0 / (Zs * disp).clamp(min=1e-12) - 1.0)[:, None]
    r = (N * D).sum(1)
    Ni = torch.bmm(R, surf.normals[ii])  # the source's normals in frame j
    keep = planar & (r.abs() < gate * Zs) & ((Ni * N).sum(1) > NORMAL_COS)
    s2 = surf.sigma[ii] ** 2 + sig ** 2
    a = r.abs() / s2.sqrt()
    W = weight / s2 * torch.where(a > HUBER_SIGMAS, HUBER_SIGMAS / a.clamp(min=1e-30), 1.0) * keep
    r = r * keep
    J = torch.cat([N, torch.linalg.cross(X, N, dim=1)], 1)  # (E, 6, hw) d(n . X') / d xi_j
    WJ = J * W[:, None]
    Hjj = torch.bmm(WJ, J.transpose(1, 2)).double()
    gj = torch.bmm(WJ, r[..., None])[..., 0].double()
    return PointToPlane(se3.adjoint(Gij.double()), Hjj, gj, keep.sum(1))

