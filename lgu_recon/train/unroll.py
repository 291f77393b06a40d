"""The differentiable update loop of training: network and dense BA unrolled over iterations.

Poses and depths live on the network's grid (:data:`lgu_recon.geometry.grid.NETWORK`, upstream's
``intrinsics / 8``), the grid the runtime network matcher uses.  As DROID-SLAM's training forward:
the clip's frames are encoded once, every edge of the frame graph gets its correlation volume, and
each iteration looks the volume up at the current reprojection, runs the update operator, and
takes two differentiable BA steps towards the revised targets.  The first ``fixed`` poses stay at ground truth (the gauge).  Poses, depths and
targets are detached at the start of every iteration (gradients flow within an iteration, and
through the GRU hidden state across iterations), as upstream.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..config.options import BAOptions
from ..config.train import GraphOptions
from ..geometry import projective
from ..geometry.grid import NETWORK
from ..model.gaussian import GaussianParams
from ..model.network import DroidNet
from ..model.update import upsample_disparity
from ..ops.ba_autograd import dense_ba_autograd

Tensor = torch.Tensor

@dataclass
class Iteration:
    """The estimate after one update iteration."""

    poses: Tensor  # (T, 7) world-to-camera
    disps: Tensor  # (T, h, w) inverse depth on the grid
    disps_up: Tensor  # (T, H, W) convex-upsampled inverse depth
    coords: Tensor  # (E, h, w, 2) reprojection after BA, grid pixels
    valid: Tensor  # (E, h, w) 1 where the reprojection is in front of both cameras
    target: Tensor  # (E, h, w, 2) the network's revised targets


@dataclass
class Unroll:
    """All iterations of one clip."""

    ii: Tensor  # (E,) source frames
    jj: Tensor  # (E,) target frames
    iterations: list[Iteration]
    gaussian: GaussianParams | None  # LGU: per-edge Gaussian mean and variances, (E, h, w, 2)


def frame_graph(poses: Tensor, disps: Tensor, intrinsics: Tensor,
                options: GraphOptions = GraphOptions(), use_flow: bool = True) -> tuple[Tensor, Tensor]:
    """Edges ``(ii, jj)`` of a clip from its ground truth: ``poses (T, 7)``, grid ``disps
    (T, h, w)`` and grid ``intrinsics (4,)``; see :class:`GraphOptions`."""
    T = len(poses)
    i, j = torch.meshgrid(torch.arange(T), torch.arange(T), indexing="ij")
    off = i != j
    i, j = i[off], j[off]
    near = (i - j).abs() <= options.radius
    ii, jj = [i[near]], [j[near]]
    if use_flow and int((~near).sum()) > 0 and int(near.sum()) < options.max_edges:
        fi, fj = i[~near], j[~near]
        dev = disps.device
        with torch.no_grad():
            d = 0.5 * (projective.induced_flow(poses, disps, intrinsics, fi.to(dev), fj.to(dev))
                       + projective.induced_flow(poses, disps, intrinsics, fj.to(dev), fi.to(dev)))
        order = torch.argsort(d.cpu(), stable=True)
        keep = order[d.cpu()[order] < options.flow_thresh][: options.max_edges - int(near.sum())]
        ii.append(fi[keep])
        jj.append(fj[keep])
    return torch.cat(ii).to(poses.device), torch.cat(jj).to(poses.device)


def initial_estimate(poses_gt: Tensor, grid_shape: tuple[int, int], fixed: int = 2) -> tuple[Tensor, Tensor]:
    """DROID's training start: the first ``fixed`` poses from ground truth, every later pose
    equal to pose ``fixed - 1``, unit inverse depth -> ``(poses (T, 7), disps (T, h, w))``."""
    T = len(poses_gt)
    k = min(max(fixed, 1), T)
    poses = torch.cat([poses_gt[:k], poses_gt[k - 1:k].expand(T - k, 7)])
    disps = torch.ones(T, *grid_shape, dtype=poses_gt.dtype, device=poses_gt.device)
    return poses.clone(), disps


def unroll(net: DroidNet, images: Tensor, intrinsics: Tensor, poses: Tensor, disps: Tensor,
           ii: Tensor, jj: Tensor, *, iters: int = 8, fixed: int = 2,
           ba: BAOptions = BAOptions(), autocast: torch.dtype | None = None) -> Unroll:
    """Run ``iters`` update iterations on one clip.

    Args:
        net: the network (DROID or LGU), in train or eval mode.
        images: ``(T, 3, H, W)`` uint8 RGB, ``H``, ``W`` multiples of 8.
        intrinsics: ``(4,)`` of the images.
        poses, disps: the starting estimate, ``(T, 7)`` and grid ``(T, H/8, W/8)``.
        ii, jj: ``(E,)`` edges.
        fixed: poses ``0 .. fixed-1`` are held (ground truth at the start).
        autocast: run the network under autocast to this dtype (float16 on CUDA for AMP);
            BA, poses and depths always stay in the dtype of ``poses``.
    """
    dev = images.device
    dtype = poses.dtype
    h, w = NETWORK.size(tuple(images.shape[-2:]))
    K = NETWORK.intrinsics(intrinsics).to(dtype)
    amp = {"device_type": dev.type, "dtype": autocast or torch.float32, "enabled": autocast is not None}
    with torch.autocast(**amp):
        fmaps = net.encode_features(images)
        hidden, context = net.encode_context(images)
        hidden, context = hidden[ii], context[ii]
        state = net.correlation(fmaps[ii], fmaps[jj])
    gaussian = state.gaussian
    coords0 = projective.coords_grid(h, w, dtype=dtype, device=dev)
    coords = projective.projective_transform(poses, disps, K, ii, jj).coords
    target = coords
    iterations = []
    for _ in range(iters):
        poses, disps, coords, target = poses.detach(), disps.detach(), coords.detach(), target.detach()
        motion = torch.cat([coords - coords0, target - coords], dim=-1).permute(0, 3, 1, 2)
        with torch.autocast(**amp):
            corr, state = net.lookup(state, coords)
            out = net.update(hidden, context, corr, motion, ii)
        hidden = out.net
        target = coords + out.delta.to(dtype)
        eta = torch.zeros(len(poses), h, w, dtype=dtype, device=dev).index_copy(
            0, out.frames, out.eta.to(dtype))
        poses, disps = dense_ba_autograd(poses, disps, K, target, out.weight.to(dtype), eta, ii, jj,
                                         fixed, len(poses), ba)
        rep = projective.projective_transform(poses, disps, K, ii, jj)
        up = _upsample(disps, out.upmask.to(dtype), out.frames)
        iterations.append(Iteration(poses, disps, up, rep.coords, rep.valid, target))
    return Unroll(ii, jj, iterations, gaussian)


def _upsample(disps: Tensor, upmask: Tensor, frames: Tensor) -> Tensor:
    """Grid ``disps (T, h, w)`` -> ``(T, 8h, 8w)``: convex upsampling where a frame has a mask
    (every source frame), nearest otherwise."""
    s = NETWORK.stride
    up = disps.repeat_interleave(s, dim=1).repeat_interleave(s, dim=2)
    return up.index_copy(0, frames, upsample_disparity(disps[frames], upmask))
