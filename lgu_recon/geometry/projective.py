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


def pinhole(X: Tensor, Z: Tensor, intrinsics: Tensor) -> Tensor:
    """The pinhole projection, the package's only one: camera-frame points ``X (..., >=2)`` (x, y)
    at depth ``Z (...)`` (nonzero; callers guard it) -> pixels ``(..., 2)``
    ``[fx x / Z + cx, fy y / Z + cy]``.  ``intrinsics`` is ``(4,)`` or ``(..., 4)`` matching the
    leading dimensions of ``X``."""
    fx, fy, cx, cy = (intrinsics[..., k] for k in range(4))
    while fx.dim() < Z.dim():
        fx, fy, cx, cy = fx[..., None], fy[..., None], cx[..., None], cy[..., None]
    return torch.stack([fx * X[..., 0] / Z + cx, fy * X[..., 1] / Z + cy], dim=-1)


def proj(X: Tensor, intrinsics: Tensor) -> Tensor:
    """Project homogeneous points ``(..., 4)`` to pixels ``(..., 2)``.

    Depths below 0.1 are replaced by 1 to keep the result finite; such points are marked
    invalid by :func:`projective_transform`.
    """
    Z = X[..., 2]
    return pinhole(X, torch.where(Z < 0.1, torch.ones_like(Z), Z), intrinsics)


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


@dataclass
class Planar:
    """Reprojection of ``E`` edges in a planar (structure-of-arrays) layout: every per-pixel
    quantity is an ``(E, h*w)`` plane, which keeps the elementwise work contiguous."""

    Gij: Tensor  # (E, 7)
    X: Tensor  # (E, hw) the point in frame j (homogeneous, W = d)
    Y: Tensor
    Z: Tensor  # unclamped
    d: Tensor  # (E, hw) inverse depth of the source pixel
    fxa: Tensor  # (E, hw) fx / Z (Z < 0.1 replaced by 1, as in :func:`proj`)
    fya: Tensor
    Xa: Tensor  # X / Z, same clamping
    Ya: Tensor
    uv: Tensor  # (E, 2, hw) pixel coordinates in frame j
    valid: Tensor  # (E, hw)


def _intrinsics_planes(intrinsics: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``fx, fy, cx, cy`` as ``(1, 1)`` (shared) or ``(E, 1)`` (per edge) columns."""
    k = intrinsics.reshape(-1, 4)
    return k[:, 0:1], k[:, 1:2], k[:, 2:3], k[:, 3:4]


def planar_rays(intrinsics: Tensor, h: int, w: int, *, dtype, device) -> Tensor:
    """Normalised rays ``[(u - cx)/fx, (v - cy)/fy, 1]`` as ``(1 or E, 3, h*w)``."""
    fx, fy, cx, cy = _intrinsics_planes(intrinsics)
    gu = torch.arange(w, dtype=dtype, device=device).repeat(h)
    gv = torch.arange(h, dtype=dtype, device=device).repeat_interleave(w)
    x = (gu - cx) / fx
    y = (gv - cy) / fy
    return torch.stack(torch.broadcast_tensors(x, y, torch.ones_like(x)), dim=-2)


def reproject_planar(Gij: Tensor, R: Tensor, d: Tensor, rays: Tensor,
                      intrinsics: Tensor) -> Planar:
    """The transform of :func:`projective_transform`, planar; same maths, same clamping.

    ``Gij (E, 7)`` and its rotation ``R (E, 3, 3)``, source inverse depth ``d (E, hw)``,
    ``rays`` from :func:`planar_rays` (rows for the same edges when the intrinsics are per edge).
    Comparisons write float masks (``torch.where`` and bool tensors are slow on CPU).
    """
    E, hw = d.shape
    fx, fy, cx, cy = _intrinsics_planes(intrinsics)
    if rays.shape[0] == 1:  # shared intrinsics: one (3E, 3) @ (3, hw) product
        Xj = torch.mm(R.reshape(3 * E, 3), rays[0]).view(E, 3, hw)
    else:
        Xj = torch.bmm(R, rays)
    Xj.addcmul_(Gij[:, :3, None], d[:, None, :])
    X, Y, Z = Xj.unbind(1)
    # a = 1 / Z with Z < 0.1 replaced by 1:  Zc = m + max(Z, 0) * (1 - m), m = [Z < 0.1]
    # (exact, also for Z = -inf or NaN)
    m = torch.lt(Z, 0.1, out=torch.empty_like(Z))
    a = torch.addcmul(m, Z.clamp(min=0.0), torch.rsub(m, 1.0)).reciprocal_()
    fxa, fya = fx * a, fy * a
    Xa, Ya = X * a, Y * a
    uv = torch.empty(E, 2, hw, dtype=d.dtype, device=d.device)
    torch.addcmul(cx, fx, Xa, out=uv[:, 0])
    torch.addcmul(cy, fy, Ya, out=uv[:, 1])
    valid = torch.gt(Z, MIN_DEPTH, out=m)
    return Planar(Gij, X, Y, Z, d, fxa, fya, Xa, Ya, uv, valid)


def jacobians_planar(pl: Planar, Jj: Tensor, Jz: Tensor) -> None:
    """Write ``d uv / d xi_j`` into ``Jj (E, 6, 2, hw)`` and ``d uv / d disp_i`` into
    ``Jz (E, 2, hw)`` (any strides).  The closed form of ``proj_jacobian @ act_jacobian``."""
    X, Y, Z, d, fxa, fya, Xa, Ya = pl.X, pl.Y, pl.Z, pl.d, pl.fxa, pl.fya, pl.Xa, pl.Ya
    torch.mul(fxa, d, out=Jj[:, 0, 0])
    Jj[:, 0, 1].zero_()
    Jj[:, 1, 0].zero_()
    torch.mul(fya, d, out=Jj[:, 1, 1])
    torch.mul(Jj[:, 0, 0], Xa, out=Jj[:, 2, 0]).neg_()  # -fx X W / Z^2
    torch.mul(Jj[:, 1, 1], Ya, out=Jj[:, 2, 1]).neg_()
    fxXa = fxa * Xa  # fx X / Z^2
    fyYa = fya * Ya
    torch.mul(fxXa, Y, out=Jj[:, 3, 0]).neg_()  # -fx X Y / Z^2
    torch.addcmul(fya * Z, fyYa, Y, out=Jj[:, 3, 1]).neg_()  # -fy (Z / Z + Y^2 / Z^2)
    torch.addcmul(fxa * Z, fxXa, X, out=Jj[:, 4, 0])  # fx (Z / Z + X^2 / Z^2)
    torch.mul(fyYa, X, out=Jj[:, 4, 1])
    torch.mul(fxa, Y, out=Jj[:, 5, 0]).neg_()
    torch.mul(fya, X, out=Jj[:, 5, 1])
    t = pl.Gij[:, :3, None]  # dX/dd = [t_ij, 1]
    torch.addcmul(fxa * t[:, 0], fxXa, t[:, 2], value=-1, out=Jz[:, 0])
    torch.addcmul(fya * t[:, 1], fyYa, t[:, 2], value=-1, out=Jz[:, 1])


FOCAL_PARAMS = {"focal": 1, "fxfy": 2}
"""Free intrinsics of the BA: ``focal`` scales ``fx`` and ``fy`` together (square pixels),
``fxfy`` scales each; the principal point stays."""


def focal_jacobians_planar(pl: Planar, R: Tensor, rays: Tensor, Jk: Tensor) -> None:
    """Write ``d uv / d log f`` into ``Jk (E, n, 2, hw)``: ``n = 1`` one log-focal scaling
    ``fx`` and ``fy`` together, ``n = 2`` ``(log fx, log fy)``.  The focal enters twice: the
    source ray ``[(u - cx)/fx, (v - cy)/fy, 1]`` (``d ray / d log fx = -[x, 0, 0]``) and the
    projection ``fx X/Z + cx`` (``d / d log fx = fx X/Z``).  ``pl`` from :func:`reproject_planar`
    with ``R (E, 3, 3)`` and ``rays (1 or E, 3, hw)``; weights folded into ``pl.fxa``/``pl.fya``
    carry over (every entry has one of them as a factor)."""
    X, Y, fxa, fya, Xa, Ya = pl.X, pl.Y, pl.fxa, pl.fya, pl.Xa, pl.Ya
    # the point's derivative along each ray coordinate: dX/dlog fx = -R[:, :, 0] x
    Dx = R[:, :, 0, None] * rays[:, None, 0]  # (E, 3, hw)
    Dy = R[:, :, 1, None] * rays[:, None, 1]
    if Jk.shape[1] == 1:
        D = Dx + Dy
        Jk[:, 0, 0] = fxa * (X - D[:, 0] + Xa * D[:, 2])
        Jk[:, 0, 1] = fya * (Y - D[:, 1] + Ya * D[:, 2])
        return
    Jk[:, 0, 0] = fxa * (X - Dx[:, 0] + Xa * Dx[:, 2])
    Jk[:, 0, 1] = fya * (Ya * Dx[:, 2] - Dx[:, 1])
    Jk[:, 1, 0] = fxa * (Xa * Dy[:, 2] - Dy[:, 0])
    Jk[:, 1, 1] = fya * (Y - Dy[:, 1] + Ya * Dy[:, 2])


def scale_focal(intrinsics: Tensor, log_scale: Tensor) -> Tensor:
    """``[fx, fy, cx, cy] (4,)`` with ``fx, fy`` times ``exp(log_scale)`` (``(1,)``: both, ``(2,)``:
    each); the principal point stays."""
    s = torch.exp(log_scale.to(intrinsics)).expand(2)
    return torch.cat([intrinsics[:2] * s, intrinsics[2:]])


def transform_points(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor,
                     jj: Tensor) -> tuple[Tensor, Tensor]:
    """``G_ij (E, 7)`` and the homogeneous points ``(E, h, w, 4)`` of frames ``ii`` in frames
    ``jj``, from out-of-place ops only (differentiable; the slower twin of the planar path)."""
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))
    return Gij, se3.act4(Gij[:, None, None], iproj(disps[ii], intrinsics))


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
    E = len(ii)
    h, w = disps.shape[-2:]
    dtype, dev = disps.dtype, disps.device
    if not jacobian and torch.is_grad_enabled() and (poses.requires_grad or disps.requires_grad):
        X1 = transform_points(poses, disps, intrinsics, ii, jj)[1]  # the planar path has out= ops
        return Reprojection(proj(X1, intrinsics), (X1[..., 2] > MIN_DEPTH).to(dtype))
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))  # (E, 7)
    rays = planar_rays(intrinsics, h, w, dtype=dtype, device=dev)
    pl = reproject_planar(Gij, se3.quat_to_matrix(Gij[:, 3:]), disps[ii].reshape(E, h * w),
                           rays, intrinsics)
    coords = pl.uv.transpose(1, 2).reshape(E, h, w, 2)
    valid = pl.valid.view(E, h, w)
    if not jacobian:
        return Reprojection(coords, valid)
    Jj = torch.empty(E, 6, 2, h * w, dtype=dtype, device=dev)
    Jz = torch.empty(E, 2, h * w, dtype=dtype, device=dev)
    jacobians_planar(pl, Jj, Jz)
    # Ji = -Jj Ad(G_ij): with G_j -> G_j, G_i -> exp(xi) G_i, G_ij -> G_ij exp(-xi)
    Ji = torch.bmm(se3.adjoint(pl.Gij).transpose(1, 2), Jj.view(E, 6, -1)).neg_()
    Ji = Ji.view(E, 6, 2, h * w).permute(0, 3, 2, 1).reshape(E, h, w, 2, 6)
    Jj = Jj.permute(0, 3, 2, 1).reshape(E, h, w, 2, 6)
    Jz = Jz.transpose(1, 2).reshape(E, h, w, 2)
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
    # hypot, not norm(dim=-1): the coordinates are planar, and torch's norm over a strided
    # dimension is ~100x slower
    d_full, d_trans = full.coords - grid, trans - grid
    mag_full = torch.hypot(d_full[..., 0], d_full[..., 1])
    mag_trans = torch.hypot(d_trans[..., 0], d_trans[..., 1])
    mag = beta * mag_full + (1 - beta) * mag_trans
    n_valid = valid.sum(dim=(1, 2))
    dist = (mag * valid).sum(dim=(1, 2)) / n_valid.clamp(min=1)
    return torch.where(n_valid > 0.75 * h * w, dist, torch.full_like(dist, 1000.0))
