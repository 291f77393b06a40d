"""SE(3) in plain torch, batched over any leading dimensions.

Pose layout (lietorch's): ``[tx, ty, tz, qx, qy, qz, qw]`` with a unit, scalar-last quaternion.
Tangent layout: ``[tau (3, translation), phi (3, rotation)]``.  ``retr(xi, T) = exp(xi) * T`` is a
left perturbation, the convention of the dense bundle adjustment.  Every function works in the
dtype and on the device of its inputs (fp32 or fp64).
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor

_SMALL = 1e-6


def identity(shape: tuple[int, ...] = (), *, dtype=torch.float32, device=None) -> Tensor:
    """Identity poses ``(*shape, 7)``."""
    pose = torch.zeros(*shape, 7, dtype=dtype, device=device)
    pose[..., 6] = 1.0
    return pose


def hat(v: Tensor) -> Tensor:
    """Skew-symmetric matrices of ``v (..., 3)`` -> ``(..., 3, 3)`` with ``hat(a) @ b = a x b``."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def quat_mul(p: Tensor, q: Tensor) -> Tensor:
    """Hamilton product of scalar-last quaternions ``(..., 4)``."""
    pv, pw = p[..., :3], p[..., 3:]
    qv, qw = q[..., :3], q[..., 3:]
    v = pw * qv + qw * pv + torch.cross(pv, qv, dim=-1)
    w = pw * qw - (pv * qv).sum(-1, keepdim=True)
    return torch.cat([v, w], dim=-1)


def quat_rotate(q: Tensor, x: Tensor) -> Tensor:
    """Rotate points ``x (..., 3)`` by unit quaternions ``q (..., 4)``."""
    qv, qw = q[..., :3], q[..., 3:]
    t = 2.0 * torch.cross(qv, x, dim=-1)
    return x + qw * t + torch.cross(qv, t, dim=-1)


def quat_to_matrix(q: Tensor) -> Tensor:
    """Unit scalar-last quaternions ``(..., 4)`` -> rotation matrices ``(..., 3, 3)``."""
    x, y, z, w = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def so3_exp(phi: Tensor) -> Tensor:
    """Rotation vectors ``(..., 3)`` -> unit quaternions ``(..., 4)``."""
    theta = phi.norm(dim=-1, keepdim=True)
    half = 0.5 * theta
    small = theta < _SMALL
    theta_safe = torch.where(small, torch.ones_like(theta), theta)
    # sin(theta/2)/theta, with its Taylor series near zero
    k = torch.where(small, 0.5 - theta * theta / 48.0, torch.sin(half) / theta_safe)
    return torch.cat([k * phi, torch.cos(half)], dim=-1)


def so3_log(q: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` -> rotation vectors ``(..., 3)`` with angle in [0, pi]."""
    q = torch.where(q[..., 3:] < 0, -q, q)
    v, w = q[..., :3], q[..., 3:]
    n = v.norm(dim=-1, keepdim=True)
    small = n < _SMALL
    n_safe = torch.where(small, torch.ones_like(n), n)
    w_safe = torch.where(small, w, torch.ones_like(w))
    k = torch.where(small, 2.0 / w_safe - 2.0 * n * n / (3.0 * w_safe**3),
                    2.0 * torch.atan2(n, w) / n_safe)
    return k * v


def _left_jacobian_terms(theta: Tensor) -> tuple[Tensor, Tensor]:
    """Coefficients ``a = (1 - cos t)/t^2`` and ``b = (t - sin t)/t^3`` with series near 0."""
    small = theta < 1e-3
    t = torch.where(small, torch.ones_like(theta), theta)
    t2 = theta * theta
    a = torch.where(small, 0.5 - t2 / 24.0, (1 - torch.cos(t)) / (t * t))
    b = torch.where(small, 1.0 / 6.0 - t2 / 120.0, (t - torch.sin(t)) / (t * t * t))
    return a, b


def so3_left_jacobian(phi: Tensor) -> Tensor:
    """Left Jacobian ``V(phi) (..., 3, 3)`` of SO(3), so that ``t = V(phi) tau`` in exp."""
    theta = phi.norm(dim=-1)[..., None, None]
    a, b = _left_jacobian_terms(theta)
    K = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def so3_left_jacobian_inv(phi: Tensor) -> Tensor:
    """Inverse of :func:`so3_left_jacobian`, ``(..., 3, 3)``."""
    theta = phi.norm(dim=-1)[..., None, None]
    small = theta < 1e-3
    t = torch.where(small, torch.ones_like(theta), theta)
    c = torch.where(small, 1.0 / 12.0 + theta * theta / 720.0,
                    (1.0 / (t * t)) - (1 + torch.cos(t)) / (2 * t * torch.sin(t)))
    K = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand_as(K)
    return eye - 0.5 * K + c * (K @ K)


def exp(xi: Tensor) -> Tensor:
    """Tangent vectors ``(..., 6)`` = [tau, phi] -> poses ``(..., 7)``."""
    tau, phi = xi[..., :3], xi[..., 3:]
    t = (so3_left_jacobian(phi) @ tau[..., None])[..., 0]
    return torch.cat([t, so3_exp(phi)], dim=-1)


def log(pose: Tensor) -> Tensor:
    """Poses ``(..., 7)`` -> tangent vectors ``(..., 6)`` = [tau, phi]."""
    phi = so3_log(pose[..., 3:])
    tau = (so3_left_jacobian_inv(phi) @ pose[..., :3, None])[..., 0]
    return torch.cat([tau, phi], dim=-1)


def inv(pose: Tensor) -> Tensor:
    """Inverse poses ``(..., 7)``."""
    q_inv = torch.cat([-pose[..., 3:6], pose[..., 6:]], dim=-1)
    return torch.cat([-quat_rotate(q_inv, pose[..., :3]), q_inv], dim=-1)


def compose(a: Tensor, b: Tensor) -> Tensor:
    """``a * b`` for poses ``(..., 7)`` (broadcasting): apply ``b`` first, then ``a``."""
    q = quat_mul(a[..., 3:], b[..., 3:])
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.cat([quat_rotate(a[..., 3:], b[..., :3]) + a[..., :3], q], dim=-1)


def act(pose: Tensor, points: Tensor) -> Tensor:
    """Transform points ``(..., 3)`` by poses ``(..., 7)``: ``R x + t``."""
    return quat_rotate(pose[..., 3:], points) + pose[..., :3]


def act4(pose: Tensor, points: Tensor) -> Tensor:
    """Transform homogeneous points ``(..., 4)`` = [X, Y, Z, W]: ``[R X + t W, W]``."""
    xyz = quat_rotate(pose[..., 3:], points[..., :3]) + pose[..., :3] * points[..., 3:]
    return torch.cat([xyz, points[..., 3:]], dim=-1)


def retr(xi: Tensor, pose: Tensor) -> Tensor:
    """Left retraction ``exp(xi) * pose`` for ``xi (..., 6)``, ``pose (..., 7)``."""
    return compose(exp(xi), pose)


def adjoint(pose: Tensor) -> Tensor:
    """Adjoint matrices ``(..., 6, 6)``: ``exp(Ad(T) xi) = T exp(xi) T^-1``."""
    R = quat_to_matrix(pose[..., 3:])
    tR = hat(pose[..., :3]) @ R
    top = torch.cat([R, tR], dim=-1)
    bottom = torch.cat([torch.zeros_like(R), R], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def adjoint_transpose(pose: Tensor, v: Tensor) -> Tensor:
    """``Ad(T)^T v`` for row-Jacobians ``v (..., 6)`` (broadcast against ``pose (..., 7)``)."""
    R = quat_to_matrix(pose[..., 3:])
    a, b = v[..., :3], v[..., 3:]
    Rt = R.transpose(-1, -2)
    ta = torch.cross(pose[..., :3].expand_as(a), a, dim=-1)
    top = (Rt @ a[..., None])[..., 0]
    bottom = (Rt @ (b - ta)[..., None])[..., 0]
    return torch.cat([top, bottom], dim=-1)


def to_matrix(pose: Tensor) -> Tensor:
    """Poses ``(..., 7)`` -> homogeneous matrices ``(..., 4, 4)``."""
    M = torch.zeros(*pose.shape[:-1], 4, 4, dtype=pose.dtype, device=pose.device)
    M[..., :3, :3] = quat_to_matrix(pose[..., 3:])
    M[..., :3, 3] = pose[..., :3]
    M[..., 3, 3] = 1.0
    return M


def matrix_to_quat(R: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` -> unit scalar-last quaternions ``(..., 4)``, qw >= 0."""
    m = R
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    cands = torch.stack([
        torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1], 1 + trace], -1),
        torch.stack([1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2], m[..., 0, 1] + m[..., 1, 0],
                     m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
        torch.stack([m[..., 0, 1] + m[..., 1, 0], 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                     m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1],
                     1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2], m[..., 1, 0] - m[..., 0, 1]], -1),
    ], dim=-2)  # (..., 4, 4): each row is 4*q_k*q for the largest component k
    diag = torch.stack([1 + trace, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4))[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def from_matrix(M: Tensor) -> Tensor:
    """Homogeneous matrices ``(..., 4, 4)`` -> poses ``(..., 7)``."""
    return torch.cat([M[..., :3, 3], matrix_to_quat(M[..., :3, :3])], dim=-1)
