"""Dense bundle adjustment over poses and per-pixel inverse depth (DROID-SLAM's formulation).

Each edge ``(i, j)`` observes, for every pixel of frame ``i`` on the grid, a target position in
frame ``j`` with a confidence per coordinate.  The variables are the poses in the window
``[t0, t1)`` (the others are fixed) and the inverse depth of every source frame.  One
Gauss-Newton step eliminates the depths with the Schur complement (their Hessian is diagonal),
solves the damped pose system by Cholesky, and back-substitutes the depths.

This is the reference implementation in plain vectorised torch (``index_add_``, no loop over
edges or pixels).  It never returns NaN: degenerate systems (no weight, no parallax) leave the
variables where they are.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import projective, se3

Tensor = torch.Tensor

WEIGHT_SCALE = 1e-3
"""DROID scales the confidences by 1e-3 before the BA, which sets the balance with ``eta``."""

DISP_MIN = 1e-3


@dataclass(frozen=True)
class BAOptions:
    """Solver settings of one :func:`dense_ba` call."""

    iters: int = 2
    lm: float = 1e-4  # relative (Levenberg-Marquardt) damping of the pose system diagonal
    ep: float = 0.1  # absolute damping of the pose system diagonal
    huber: float | None = None  # Huber threshold on the residual norm in grid pixels (None: off)
    sensor_weight: float = 0.05  # weight of the inverse-depth prior where disps_sens > 0
    motion_only: bool = False  # optimise poses only, depths fixed
    chunk: int = 1 << 24  # max elements of the gathered E blocks in one Schur chunk


def _residuals(rep: projective.Reprojection, targets: Tensor, weights: Tensor,
               huber: float | None) -> tuple[Tensor, Tensor]:
    """Residuals ``(E, h, w, 2)`` and their weights, with invalid and non-finite entries zeroed."""
    res = targets - rep.coords
    wts = WEIGHT_SCALE * weights * rep.valid[..., None]
    bad = ~(torch.isfinite(res).all(-1, keepdim=True) & torch.isfinite(wts).all(-1, keepdim=True))
    res = torch.where(bad, torch.zeros_like(res), res)
    wts = torch.where(bad, torch.zeros_like(wts), wts)
    if huber is not None:
        norm = res.norm(dim=-1, keepdim=True)
        wts = wts * torch.where(norm > huber, huber / norm.clamp(min=1e-12), torch.ones_like(norm))
    return res, wts


def _pair_indices(group: Tensor, n_groups: int) -> tuple[Tensor, Tensor]:
    """All ordered pairs ``(a, b)`` of entries with ``group[a] == group[b]``.

    ``group`` is ``(M,)``; returns two ``(Q,)`` index tensors into it.
    """
    order = torch.argsort(group, stable=True)
    g = group[order]
    counts = torch.bincount(g, minlength=n_groups)
    start = torch.cumsum(counts, 0) - counts
    rep = counts[g]
    a = torch.repeat_interleave(torch.arange(len(g), device=group.device), rep)
    first = torch.repeat_interleave(torch.cumsum(rep, 0) - rep, rep)
    b = start[g[a]] + (torch.arange(len(a), device=group.device) - first)
    return order[a], order[b]


def _solve(S: Tensor, rhs: Tensor, lm: float, ep: float) -> Tensor:
    """Damped Cholesky solve of ``S x = rhs`` in float64; zero where it fails."""
    S = S.double()
    diag = torch.diagonal(S)
    S = S + torch.diag(ep + lm * diag)
    L, info = torch.linalg.cholesky_ex(S)
    if int(info) != 0 or not torch.isfinite(L).all():
        return torch.zeros_like(rhs)
    x = torch.cholesky_solve(rhs.double()[:, None], L)[:, 0]
    return torch.where(torch.isfinite(x), x, torch.zeros_like(x)).to(rhs.dtype)


def dense_ba(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor, weights: Tensor,
             eta: Tensor | float, ii: Tensor, jj: Tensor, t0: int, t1: int,
             options: BAOptions = BAOptions(),
             disps_sens: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Run ``options.iters`` Gauss-Newton steps of dense BA; returns new ``(poses, disps)``.

    Args:
        poses: ``(P, 7)`` world-to-camera poses.
        disps: ``(P, h, w)`` inverse depths.
        intrinsics: ``(4,)`` of the ``(h, w)`` grid.
        targets: ``(E, h, w, 2)`` observed positions in frame ``jj`` of the pixels of ``ii``.
        weights: ``(E, h, w, 2)`` confidences in [0, 1].
        eta: ``(P, h, w)`` depth damping per frame, or a constant.
        ii, jj: ``(E,)`` long edge endpoints.
        t0, t1: poses ``t0 <= k < t1`` are optimised, the others stay fixed.
        disps_sens: ``(P, h, w)`` sensor inverse depth (0 where missing) for the depth prior.
    """
    P, h, w = disps.shape
    poses, disps = poses.clone(), disps.clone()
    t0, t1 = max(int(t0), 0), min(int(t1), P)
    F = max(t1 - t0, 0)
    if len(ii) == 0:
        return poses, disps
    if not torch.is_tensor(eta):
        eta = torch.full_like(disps, float(eta))
    for _ in range(options.iters):
        rep = projective.projective_transform(poses, disps, intrinsics, ii, jj, jacobian=True)
        res, wts = _residuals(rep, targets, weights, options.huber)
        if options.motion_only:
            dx = _pose_step(rep, res, wts, ii, jj, t0, F, options)
            if dx is not None:
                poses[t0:t1] = se3.retr(dx, poses[t0:t1])
            continue
        dx, dz, kx = _schur_step(rep, res, wts, disps, eta, disps_sens, ii, jj, t0, F, options)
        if dx is not None:
            poses[t0:t1] = se3.retr(dx, poses[t0:t1])
        disps[kx] = (disps[kx] + dz).nan_to_num(nan=1.0).clamp(min=DISP_MIN)
    return poses, disps


def _pose_blocks(rep, res, wts, ii, jj, t0, F):
    """Pose Hessian ``(6F, 6F)`` and gradient ``(6F,)`` (depth not eliminated)."""
    dtype, dev = res.dtype, res.device
    pi, pj = ii - t0, jj - t0
    fi, fj = (pi >= 0) & (pi < F), (pj >= 0) & (pj < F)
    wJi, wJj = wts[..., None] * rep.Ji, wts[..., None] * rep.Jj
    H = torch.zeros(F * F, 6, 6, dtype=dtype, device=dev)
    v = torch.zeros(F, 6, dtype=dtype, device=dev)
    for A, wA, pa, fa in ((rep.Ji, wJi, pi, fi), (rep.Jj, wJj, pj, fj)):
        v.index_add_(0, pa[fa], torch.einsum("ehwcp,ehwc->ep", wA, res)[fa])
        for B, pb, fb in ((rep.Ji, pi, fi), (rep.Jj, pj, fj)):
            m = fa & fb
            blocks = torch.einsum("ehwcp,ehwcq->epq", wA[m], B[m])
            H.index_add_(0, pa[m] * F + pb[m], blocks)
    H = H.view(F, F, 6, 6).permute(0, 2, 1, 3).reshape(6 * F, 6 * F)
    return H, v.reshape(-1)


def _pose_step(rep, res, wts, ii, jj, t0, F, options):
    if F == 0:
        return None
    H, v = _pose_blocks(rep, res, wts, ii, jj, t0, F)
    return _solve(H, v, options.lm, options.ep).view(F, 6)


def _schur_step(rep, res, wts, disps, eta, disps_sens, ii, jj, t0, F, options):
    """One Schur-complement step; returns ``(dx (F, 6) or None, dz (K, h, w), kx (K,))``."""
    P, h, w = disps.shape
    dtype, dev = res.dtype, res.device
    kx, kidx = torch.unique(ii, return_inverse=True)
    K = len(kx)
    # depth blocks: C (diagonal) and gradient bz, per source frame
    Jz = rep.Jz
    C = torch.zeros(K, h, w, dtype=dtype, device=dev).index_add_(0, kidx, (wts * Jz * Jz).sum(-1))
    bz = torch.zeros(K, h, w, dtype=dtype, device=dev).index_add_(0, kidx, (wts * Jz * res).sum(-1))
    C = C + eta[kx] + 1e-7
    if disps_sens is not None:
        sens = disps_sens[kx]
        has = (sens > 0).to(dtype)
        C = C + options.sensor_weight * has
        bz = bz - options.sensor_weight * has * (disps[kx] - sens)
    Q = 1.0 / C
    if F == 0:
        return None, Q * bz, kx

    H, v = _pose_blocks(rep, res, wts, ii, jj, t0, F)
    # pose-depth coupling E: one entry per (free pose, depth frame)
    Eii = (wts[..., None] * rep.Ji * Jz[..., None]).sum(-2)  # (E, h, w, 6)
    Eij = (wts[..., None] * rep.Jj * Jz[..., None]).sum(-2)
    Eself = torch.zeros(K, h, w, 6, dtype=dtype, device=dev).index_add_(0, kidx, Eii)
    ent_pose = torch.cat([kx - t0, jj - t0])
    ent_k = torch.cat([torch.arange(K, device=dev), kidx])
    ent_E = torch.cat([Eself, Eij]).reshape(-1, h * w, 6)
    free = (ent_pose >= 0) & (ent_pose < F)
    ent_pose, ent_k, ent_E = ent_pose[free], ent_k[free], ent_E[free]
    Qf, bzf = Q.reshape(K, h * w), bz.reshape(K, h * w)

    # S = H - E C^-1 E^T, rhs = v - E C^-1 bz
    S = torch.zeros(F * F, 6, 6, dtype=dtype, device=dev)
    a_idx, b_idx = _pair_indices(ent_k, K)
    step = max(1, options.chunk // max(1, h * w * 6))
    for s in range(0, len(a_idx), step):
        a, b = a_idx[s:s + step], b_idx[s:s + step]
        EA = ent_E[a] * Qf[ent_k[a], :, None]
        S.index_add_(0, ent_pose[a] * F + ent_pose[b], EA.transpose(1, 2) @ ent_E[b])
    S = H - S.view(F, F, 6, 6).permute(0, 2, 1, 3).reshape(6 * F, 6 * F)
    u = torch.einsum("mpc,mp->mc", ent_E, Qf[ent_k] * bzf[ent_k])
    rhs = v - torch.zeros(F, 6, dtype=dtype, device=dev).index_add_(0, ent_pose, u).reshape(-1)
    dx = _solve(S, rhs, options.lm, options.ep).view(F, 6)

    # back-substitution: dz = C^-1 (bz - E^T dx)
    Edx = torch.einsum("mpc,mc->mp", ent_E, dx[ent_pose])
    EdxK = torch.zeros(K, h * w, dtype=dtype, device=dev).index_add_(0, ent_k, Edx)
    dz = (Qf * (bzf - EdxK)).view(K, h, w)
    return dx, dz, kx
