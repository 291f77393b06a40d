"""Training losses: DROID-SLAM's pose, flow and residual losses, LGU-SLAM's self-supervised
Gaussian loss (paper eq. 9), and their weighted sum (eq. 10).

Every loss is summed over the update iterations with weight ``gamma ** (n - k - 1)`` for
iteration ``k`` of ``n`` (the last counts fully).  Ground truth comes as a :class:`Truth`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..config.train import LossWeights, SelfLossForm
from ..geometry import projective, se3
from .unroll import Unroll

Tensor = torch.Tensor

UPSTREAM_SELF_STEPS = 5
"""LGU's code applies its Gaussian loss to the last 5 iterations only, undiscounted."""


@dataclass
class Truth:
    """Ground truth of a clip: ``poses (T, 7)`` world-to-camera, ``disps (T, H, W)``
    full-resolution inverse depth (0 = unknown), image ``intrinsics (4,)``."""

    poses: Tensor
    disps: Tensor
    intrinsics: Tensor


def discounts(n: int, gamma: float) -> list[float]:
    """Iteration weights ``gamma ** (n - k - 1)``, ``k = 0 .. n-1``."""
    return [gamma ** (n - k - 1) for k in range(n)]


def geodesic_error(poses: Tensor, poses_gt: Tensor, ii: Tensor, jj: Tensor) -> tuple[Tensor, Tensor]:
    """Per-edge translation and rotation error ``(E,), (E,)`` of the relative poses
    ``G_j G_i^-1`` against ground truth (norms of the two halves of ``log(dG dP^-1)``)."""
    dG = se3.compose(poses[jj], se3.inv(poses[ii]))
    dP = se3.compose(poses_gt[jj], se3.inv(poses_gt[ii]))
    d = se3.log(se3.compose(dG, se3.inv(dP)))
    return d[:, :3].norm(dim=-1), d[:, 3:].norm(dim=-1)


def adjacent_edges(T: int, device=None) -> tuple[Tensor, Tensor]:
    """Edges between neighbouring frames, both directions ``(2(T-1),)``."""
    i = torch.arange(T - 1, device=device)
    return torch.cat([i, i + 1]), torch.cat([i + 1, i])


def flow_error(poses: Tensor, disps_up: Tensor, truth: Truth) -> tuple[Tensor, Tensor]:
    """End-point error ``(E, H, W)`` of the flow induced by the estimate (``poses``, upsampled
    ``disps_up``) against the ground-truth induced flow, between neighbouring frames at full
    resolution, and the mask ``(E, H, W)`` of pixels where both are valid."""
    ii, jj = adjacent_edges(len(poses), poses.device)
    K = truth.intrinsics.to(poses.dtype)
    gt = projective.projective_transform(truth.poses, truth.disps, K, ii, jj)
    est = projective.projective_transform(poses, disps_up, K, ii, jj)
    valid = gt.valid * est.valid * (truth.disps[ii] > 0).to(poses.dtype)
    return (est.coords - gt.coords).norm(dim=-1), valid


def self_supervised(mean: Tensor, cov: Tensor, coords: Tensor, valid: Tensor,
                    form: SelfLossForm = "paper") -> Tensor:
    """The uncertain self-supervised loss of one iteration, averaged over pixels.

    ``mean, cov (E, h, w, 2)`` are the Gaussian centres and diagonal variances, ``coords
    (E, h, w, 2)`` the post-BA reprojection ``P`` (grid pixels), ``valid (E, h, w)``.
    """
    det = cov[..., 0] * cov[..., 1]
    v = valid.to(mean.dtype)
    if form == "paper":
        err = ((mean - coords.detach()) ** 2).sum(dim=-1)
        per_pixel = err / (2.0 * det) + 0.5 * torch.log(det)
        return (v * per_pixel).sum() / v.sum().clamp(min=1.0)
    theta = 2.0 * det
    diff = ((coords * v[..., None]).norm(dim=-1) - (mean * v[..., None]).norm(dim=-1)).abs()
    return (diff / (2.0 * theta) + torch.log(torch.sqrt(theta))).mean()


def training_loss(result: Unroll, truth: Truth, weights: LossWeights = LossWeights()
                  ) -> tuple[Tensor, dict[str, float]]:
    """Eq. 10 over all iterations -> ``(total, metrics)``.

    ``metrics`` holds each weighted-sum term (``pose``, ``flow``, ``residual``, ``self``) and,
    from the last iteration, the flow end-point error ``epe`` (px, valid pixels), the share of
    pixels under 1 px ``1px``, and the mean relative-pose errors ``rot_deg`` and ``trans``.
    """
    its = result.iterations
    n = len(its)
    ws = discounts(n, weights.gamma)
    ii, jj = result.ii, result.jj
    pose = flow = residual = selfl = its[0].poses.new_zeros(())
    for k, (it, g) in enumerate(zip(its, ws)):
        tau, phi = geodesic_error(it.poses, truth.poses.to(it.poses.dtype), ii, jj)
        pose = pose + g * (tau.mean() + phi.mean())
        epe, valid = flow_error(it.poses, it.disps_up, truth)
        flow = flow + g * (valid * epe).mean()
        residual = residual + g * (it.valid[..., None] * (it.target - it.coords)).abs().mean()
        if result.gaussian is not None:
            mean, cov = (x.to(it.coords.dtype) for x in result.gaussian)
            if weights.self_form == "paper":
                selfl = selfl + g * self_supervised(mean, cov, it.coords, it.valid, "paper")
            elif k >= n - UPSTREAM_SELF_STEPS:
                selfl = selfl + self_supervised(mean, cov, it.coords, it.valid, "upstream")
    total = (weights.pose * pose + weights.flow * flow + weights.residual * residual
             + weights.self_supervised * selfl)
    good = valid > 0.5
    last = epe[good]
    metrics = {"loss": float(total.detach()), "pose": float(pose.detach()),
               "flow": float(flow.detach()), "residual": float(residual.detach()),
               "self": float(selfl.detach()),
               "epe": float(last.detach().mean()) if len(last) else float("nan"),
               "1px": float((last.detach() < 1.0).float().mean()) if len(last) else float("nan"),
               "rot_deg": float(phi.detach().mean()) * 180.0 / torch.pi,
               "trans": float(tau.detach().mean())}
    return total, metrics
