"""Differentiable dense bundle adjustment, for training: gradients flow through every step.

The same problem and the same damped Gauss-Newton step as :func:`lgu_recon.ops.ba.dense_ba` (the
inference solver), written with out-of-place torch ops only, so that autograd can differentiate
the solution with respect to the targets, confidences, damping ``eta`` and the starting point --
what DROID-SLAM's training does with its Python BA.  The inference solver reuses buffers in place
and has a compiled twin; neither can be differentiated.  Tests check that both take the same
step.

Sized for training clips (a handful of frames): the pose system ``(6F, 6F)`` and the pose-depth
coupling ``(6F, K*h*w)`` are dense tensors.
"""

from __future__ import annotations

import torch

from ..geometry import projective, se3
from ..config.options import BAOptions
from .ba import DISP_MIN, WEIGHT_SCALE

Tensor = torch.Tensor


def dense_ba_autograd(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor,
                      weights: Tensor, eta: Tensor | float, ii: Tensor, jj: Tensor, t0: int,
                      t1: int, options: BAOptions = BAOptions()) -> tuple[Tensor, Tensor]:
    """``options.iters`` differentiable Gauss-Newton steps; returns new ``(poses, disps)``.

    Arguments as :func:`lgu_recon.ops.ba.dense_ba`: ``poses (P, 7)`` world-to-camera,
    ``disps (P, h, w)``, ``intrinsics (4,)`` of the grid, ``targets``/``weights (E, h, w, 2)``,
    ``eta (P, h, w)`` or a constant, ``ii``/``jj (E,)``; poses ``t0 <= k < t1`` are optimised.
    The Huber weighting, the sensor-depth prior and motion-only mode are inference features and
    are refused here.  Where the damped pose system is not positive definite the step is zero
    (and so is its gradient), as in DROID's training BA.
    """
    if options.huber is not None or options.motion_only:
        raise ValueError("dense_ba_autograd supports neither huber nor motion_only")
    P = disps.shape[0]
    t0, t1 = max(int(t0), 0), min(int(t1), P)
    if len(ii) == 0:
        return poses, disps
    if not torch.is_tensor(eta):
        eta = torch.full_like(disps, float(eta))
    ii = ii.to(device=disps.device, dtype=torch.long)
    jj = jj.to(device=disps.device, dtype=torch.long)
    for _ in range(options.iters):
        poses, disps = _step(poses, disps, intrinsics.reshape(4), targets, weights, eta, ii, jj,
                             t0, t1, options)
    return poses, disps


def _step(poses, disps, intrinsics, targets, weights, eta, ii, jj, t0, t1,
          options: BAOptions) -> tuple[Tensor, Tensor]:
    P, h, w = disps.shape
    E, hw, F = len(ii), h * w, max(t1 - t0, 0)
    Gij, X1 = projective.transform_points(poses, disps, intrinsics, ii, jj)  # (E, 7), (E, h, w, 4)
    coords = projective.proj(X1, intrinsics)
    valid = (X1[..., 2] > projective.MIN_DEPTH).to(disps.dtype)
    Jp = projective.proj_jacobian(X1, intrinsics)  # (E, h, w, 2, 4)
    Jj = (Jp @ projective.act_jacobian(X1)).reshape(E, hw, 2, 6)
    Ji = -(Jj @ se3.adjoint(Gij)[:, None])
    Jz = (Jp[..., :3] @ Gij[:, None, None, :3, None])[..., 0].reshape(E, hw, 2)
    r = (targets - coords).reshape(E, hw, 2)
    W = (WEIGHT_SCALE * weights * valid[..., None]).reshape(E, hw, 2)

    # depth variables: one inverse depth map per source frame
    kx, kidx = torch.unique(ii, return_inverse=True)
    K = len(kx)
    C = torch.zeros(K, hw, dtype=disps.dtype, device=disps.device).index_add(
        0, kidx, (W * Jz * Jz).sum(-1)) + eta[kx].reshape(K, hw) + 1e-7
    bz = torch.zeros_like(C).index_add(0, kidx, (W * Jz * r).sum(-1))
    if F == 0:
        return poses, _update_disps(disps, kx, (bz / C).view(K, h, w))

    # pose blocks over all P poses, then the free window; pose-depth coupling (P, 6, K, hw)
    WJi, WJj = W[..., None] * Ji, W[..., None] * Jj
    H = torch.zeros(P, P, 6, 6, dtype=disps.dtype, device=disps.device)
    for (a, b), (Ja, WJb) in {(0, 0): (Ji, WJi), (0, 1): (Ji, WJj), (1, 0): (Jj, WJi),
                              (1, 1): (Jj, WJj)}.items():
        H = H.index_put(((ii, jj)[a], (ii, jj)[b]), torch.einsum("enca,encb->eab", Ja, WJb),
                        accumulate=True)
    v = torch.zeros(P, 6, dtype=disps.dtype, device=disps.device)
    v = v.index_put((ii,), torch.einsum("enca,enc->ea", WJi, r), accumulate=True)
    v = v.index_put((jj,), torch.einsum("enca,enc->ea", WJj, r), accumulate=True)
    Ez = torch.zeros(P, K, 6, hw, dtype=disps.dtype, device=disps.device)
    Ez = Ez.index_put((ii, kidx), torch.einsum("enca,enc->ean", WJi, Jz), accumulate=True)
    Ez = Ez.index_put((jj, kidx), torch.einsum("enca,enc->ean", WJj, Jz), accumulate=True)

    Hf = H[t0:t1, t0:t1].permute(0, 2, 1, 3).reshape(6 * F, 6 * F).double()
    Ef = Ez[t0:t1].permute(0, 2, 1, 3).reshape(6 * F, K * hw).double()
    Q = 1.0 / C.reshape(-1).double()
    EQ = Ef * Q
    S = Hf - EQ @ Ef.T
    rhs = v[t0:t1].reshape(-1).double() - EQ @ bz.reshape(-1).double()
    diag = torch.diagonal(S)
    S = S + torch.diag(options.ep + options.lm * diag)
    L, info = torch.linalg.cholesky_ex(S)
    if int(info) != 0 or not bool(torch.isfinite(L).all()):
        dx = torch.zeros(6 * F, dtype=torch.float64, device=disps.device)
    else:
        dx = torch.cholesky_solve(rhs[:, None], L)[:, 0]
    dz = (Q * (bz.reshape(-1).double() - Ef.T @ dx)).reshape(K, h, w).to(disps.dtype)
    moved = se3.retr(dx.view(F, 6).to(poses.dtype), poses[t0:t1])
    poses = torch.cat([poses[:t0], moved, poses[t1:]])
    return poses, _update_disps(disps, kx, dz)


def _update_disps(disps: Tensor, kx: Tensor, dz: Tensor) -> Tensor:
    """``disps`` with ``dz (K, h, w)`` added to frames ``kx``, clamped as the inference solver does."""
    new = (disps[kx] + dz).nan_to_num(nan=1.0).clamp(min=DISP_MIN)
    return disps.index_put((kx,), new)
