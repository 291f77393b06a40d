"""Point-to-plane residuals between sensor depth maps: the geometry a depth camera measures
between two frames, as a pose-only term of the dense BA.

For an edge ``i -> j`` every :data:`SAMPLE_STRIDE`-th grid pixel of frame ``i`` with a normal
(along each axis) is back-projected,
``X_i = z_i ray``, and moved into frame ``j`` (``X' = G_ij X_i``, ``G_ij = T_j T_i^-1``).  Its
partner ``Y`` is frame ``j``'s sensor surface on the ray through ``X'``, at the inverse depth
and normal ``n`` interpolated bilinearly there (projective association, as KinectFusion's ICP;
the nearest grid pixel's point would lie up to half a grid pixel along the surface, where a
normal a few degrees off makes millimetres of residual).  The residual is the distance along
the normal, ``r = n . (Y - X')``, weighted by the sensor's noise, ``sigma_r^2 = sigma(z_i)^2 +
sigma(z_j)^2`` with ``sigma(z) = sigma0 + sigma2 z^2``
(:class:`~lgu_recon.config.options.SensorOptions`): far depth counts less.  A pair is dropped
where it is no one surface: a tap without a normal (a depth edge, a crease, a hole), the points
further apart along the normal than ``gate * Z'`` (an occlusion, a wrong start) or the normals
more than 30 degrees apart; the rest are Huber-weighted at :data:`HUBER_SIGMAS` deviations.  The depths are
the sensor's and stay fixed, so only the poses move: the term adds to the pose system and leaves
the depths' Schur complement alone.

Jacobians with the BA's left retraction ``T <- Exp(xi) T``, ``xi = (v, w)``: ``d r / d xi_j =
-[n, X' x n]`` (``Y`` held: on a plane it moves along the plane, which ``n`` does not see);
pose ``i``'s follows as in the flow term, ``J_i = -J_j Ad(G_ij)``.  With free log-focals
(:func:`~lgu_recon.ops.ba.calibrating_ba`) both depth maps are back-projected through the focal,
so ``d X / d log fx = (-X_x, 0, 0)`` for ``X_i`` and ``Y`` alike: ``d r / d log fx = n_x Y_x -
(n . R e_x) X_{i,x}`` (``log fy`` likewise along ``y``; one log-focal: their sum); the normals'
own change is of second order at a small residual.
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

SAMPLE_STRIDE = 2
"""Source pixels are taken every this many grid pixels along each axis: neighbouring grid
depths are averages over neighbouring boxes, so the skipped residuals carry little more, and
the term costs a quarter."""

NORMAL_COS = 0.866
"""A pair is one surface only where the two normals agree within 30 degrees (as KinectFusion's
ICP): at a crease the nearest target pixel may lie on the other plane."""


@dataclass
class Surfaces:
    """Each frame's sensor depth on the grid as points with normals, packed for the term: a
    source block per frame, and the target channels flattened over frames and pixels, so that
    one gather fetches the four bilinear taps of every pixel of every edge."""

    source: Tensor  # (P, 8, hw): the point in the frame's camera (3), its unit normal facing the
    #                 camera (3), the depth's deviation in metres, 1 where there is a normal
    sample: Tensor  # (P, 8, m): the source pixels of the residuals (every SAMPLE_STRIDE-th)
    target: Tensor  # (P * hw, 6): inverse depth, normal (3), deviation, 1 where a normal
    shape: tuple[int, int]  # the grid's (h, w)
    row: Tensor  # (frames,) long: each frame's row in ``source`` (-1: not there)

    @property
    def points(self) -> Tensor:
        """``(P, 3, hw)`` sensor points (0 where none)."""
        return self.source[:, :3]

    @property
    def normals(self) -> Tensor:
        """``(P, 3, hw)`` unit normals facing the camera (0 where none)."""
        return self.source[:, 3:6]

    @property
    def has_normal(self) -> Tensor:
        """``(P, hw)`` bool."""
        return self.source[:, 7] > 0


def surfaces(disps_sens: Tensor, intrinsics: Tensor, sensor: SensorOptions,
             frames: Tensor | None = None) -> Surfaces:
    """:class:`Surfaces` of the frames ``frames`` (``(P,)`` long; None: all) of sensor inverse
    depth ``(frames, h, w)`` (0 = none) on the grid of ``intrinsics (4,)``.  The normal at a
    pixel is the cross product of its central differences; it exists where the pixel and its
    four neighbours have depth and the surface there is a plane within the sensor's noise
    (:data:`PLANE_SIGMAS`)."""
    row = torch.full((len(disps_sens),), -1, dtype=torch.long, device=disps_sens.device)
    if frames is None:
        frames = torch.arange(len(disps_sens), device=disps_sens.device)
    row[frames] = torch.arange(len(frames), device=disps_sens.device)
    d = disps_sens[frames]
    P, h, w = d.shape
    dtype, dev = d.dtype, d.device
    has = d > 0
    z = torch.where(has, 1.0 / d.clamp(min=1e-12), torch.zeros_like(d))
    rays = projective.planar_rays(intrinsics.reshape(4), h, w, dtype=dtype, device=dev)[0]
    grid = (z.reshape(P, 1, h * w) * rays).view(P, 3, h, w)
    du = grid[..., 1:-1, 2:] - grid[..., 1:-1, :-2]
    dv = grid[..., 2:, 1:-1] - grid[..., :-2, 1:-1]
    n = torch.linalg.cross(du, dv, dim=1)  # (P, 3, h-2, w-2)
    # a plane's inverse depth is affine in the pixel: its second differences vanish, a depth
    # edge's or a crease's do not
    dc = d[:, 1:-1, 1:-1]
    zc = z[:, 1:-1, 1:-1]
    flat = PLANE_SIGMAS * sensor.sigma(zc) / zc.clamp(min=1e-12) ** 2  # inverse depth deviation
    near = has[:, 1:-1, 1:-1] & has[:, 1:-1, 2:] & has[:, 1:-1, :-2] & has[:, 2:, 1:-1] & has[:, :-2, 1:-1]
    near &= (d[:, 1:-1, 2:] + d[:, 1:-1, :-2] - 2 * dc).abs() < flat
    near &= (d[:, 2:, 1:-1] + d[:, :-2, 1:-1] - 2 * dc).abs() < flat
    norm = (n * n).sum(1).sqrt()  # torch's norm over this strided dim is ~80x slower
    near &= norm > 0
    n = n / norm.clamp(min=1e-30)[:, None]
    facing = (n * grid[..., 1:-1, 1:-1]).sum(1, keepdim=True) > 0
    n = torch.where(facing, -n, n) * near[:, None]
    source = torch.zeros(P, 8, h, w, dtype=dtype, device=dev)
    source[:, :3] = grid
    source[:, 3:6, 1:-1, 1:-1] = n
    source[:, 6] = sensor.sigma(z)
    source[:, 7, 1:-1, 1:-1] = near.to(dtype)
    sample = source[..., ::SAMPLE_STRIDE, ::SAMPLE_STRIDE].reshape(P, 8, -1)
    source = source.view(P, 8, h * w)
    target = torch.cat([d.reshape(P, 1, h * w), source[:, 3:]], 1)  # (P, 6, hw)
    return Surfaces(source, sample, target.transpose(1, 2).reshape(P * h * w, 6), (h, w), row)


@dataclass
class PointToPlane:
    """Per-edge normal-equation pieces of the term (``J_i = -J_j Ad``, as the flow term's)."""

    Ad: Tensor  # (E, 6, 6) float64 Ad(G_ij)
    Hjj: Tensor  # (E, 6, 6) float64 sum of J_j^T W J_j
    gj: Tensor  # (E, 6) float64 J_j^T W r
    pairs: Tensor  # (E,) associated pixel pairs that carry weight
    Hjf: Tensor | None = None  # (E, 6, n) float64 sum of J_j^T W J_f, with n free log-focals
    Hff: Tensor | None = None  # (E, n, n) float64 sum of J_f^T W J_f
    gf: Tensor | None = None  # (E, n) float64 J_f^T W r


def linearize(poses: Tensor, surf: Surfaces, intrinsics: Tensor, ii: Tensor, jj: Tensor,
              weight: float, gate: float, nk: int = 0) -> PointToPlane:
    """The term's pieces for edges ``ii -> jj`` (``(E,)``) at world-to-camera ``poses (P, 7)``;
    ``intrinsics (4,)`` of the grid (``surf`` made with the same), ``weight`` the information of
    a residual of one deviation (the flow term's is its confidence times ``ops.ba.WEIGHT_SCALE``
    per grid pixel squared); every frame of an edge must have its row in ``surf``.  ``nk``: free
    log-focals (:data:`~lgu_recon.geometry.projective.FOCAL_PARAMS`: 1 one focal, 2 fx and fy),
    whose blocks are then set."""
    k = intrinsics.reshape(4)
    h, w = surf.shape
    hw = h * w
    E, m = len(ii), surf.sample.shape[2]
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))
    src = surf.sample[surf.row[ii]]  # (E, 8, m)
    R = se3.quat_to_matrix(Gij[:, 3:]).to(src.dtype)
    X = torch.baddbmm(Gij[:, :3, None].to(R.dtype), R, src[:, :3])  # (E, 3, m)
    Z = X[:, 2]
    front = Z > 1e-6
    Zs = torch.where(front, Z, torch.ones_like(Z))
    u = k[0] * X[:, 0] / Zs + k[2]
    v = k[1] * X[:, 1] / Zs + k[3]
    u0, v0 = u.floor(), v.floor()
    inside = front & (u0 >= 0) & (u0 <= w - 2) & (v0 >= 0) & (v0 <= h - 2) & (src[:, 7] > 0)
    fu, fv = u - u0, v - v0
    base = (torch.where(inside, v0 * w + u0, torch.zeros_like(u0)).long()
            + surf.row[jj][:, None] * hw)
    idx = torch.stack([base, base + 1, base + w, base + w + 1])  # (4, E, m)
    taps = surf.target.index_select(0, idx.view(-1)).view(4, E * m, 6)
    bil = torch.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])
    t = torch.einsum("tqc,tq->cq", taps, bil.view(4, E * m)).view(6, E, m)  # interpolated
    planar = inside & (taps[..., 5].amin(0).view(E, m) > 0)  # every tap has a normal
    N = t[1:4] * torch.rsqrt((t[1:4] * t[1:4]).sum(0).clamp(min=1e-30))  # (3, E, m)
    # the target's point on the ray through X': X' scaled to the interpolated depth; the
    # residual is its distance along the normal
    scale = 1.0 / (Zs * t[0]).clamp(min=1e-12) - 1.0
    Xc = X.transpose(0, 1)  # (3, E, m) view
    nx = (N * Xc).sum(0)
    r = nx * scale
    Ni = torch.bmm(R, src[:, 3:6]).transpose(0, 1)  # the source's normals in frame j
    keep = planar & (r.abs() < gate * Zs) & ((Ni * N).sum(0) > NORMAL_COS)
    s2 = src[:, 6] ** 2 + t[4] ** 2
    a = r.abs() * torch.rsqrt(s2)
    W = weight / s2 * torch.where(a > HUBER_SIGMAS, HUBER_SIGMAS / a.clamp(min=1e-30), 1.0) * keep
    J = torch.empty(E, 6, m, dtype=X.dtype, device=X.device)  # d(n . X') / d xi_j = [n, X' x n]
    J[:, :3] = N.transpose(0, 1)
    J[:, 3] = Xc[1] * N[2] - Xc[2] * N[1]
    J[:, 4] = Xc[2] * N[0] - Xc[0] * N[2]
    J[:, 5] = Xc[0] * N[1] - Xc[1] * N[0]
    WJ = J * W[:, None]
    Hjj = torch.bmm(WJ, J.transpose(1, 2)).double()
    rk = (r * keep)[..., None]
    gj = torch.bmm(WJ, rk)[..., 0].double()
    out = PointToPlane(se3.adjoint(Gij.double()), Hjj, gj, keep.sum(1))
    if nk:
        # d(n . X' - n . Y) / d log f per axis: X_i and Y both scale with 1 / f
        Y = Xc * (scale + 1.0)
        nR = torch.einsum("cem,ecd->dem", N, R)  # (2.., E, m): n . R e_d
        Jf = torch.stack([N[a] * Y[a] - nR[a] * src[:, a] for a in (0, 1)], 1)  # (E, 2, m)
        if nk == 1:
            Jf = Jf.sum(1, keepdim=True)
        WJf = Jf * W[:, None]
        out.Hjf = torch.bmm(WJ, Jf.transpose(1, 2)).double()
        out.Hff = torch.bmm(WJf, Jf.transpose(1, 2)).double()
        out.gf = torch.bmm(WJf, rk)[..., 0].double()
    return out

