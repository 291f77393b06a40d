"""Multi-view depth consistency (DROID-SLAM's ``depth_filter``), vectorised in torch.

Each keyframe ``i``'s dense depth is reprojected into its neighbour keyframes ``j = i + o`` for the
offsets ``o``; a neighbour agrees with pixel ``p`` of ``i`` when the point lands inside ``j``, in
front of it, and ``j``'s depth at the nearest pixel is within ``thresh`` (relative) of the
reprojected depth: ``|z_j(p') - z_ij(p)| <= thresh * z_ij(p)``.  The count of agreeing neighbours
per pixel is the filter's evidence; :func:`consistency_mask` keeps pixels with
``count >= min_count`` whose inverse depth exceeds ``mean_frac`` times the keyframe's mean valid
inverse depth (DROID drops the far, poorly constrained pixels that way).

Neighbours: the default is the symmetric ``-3 .. +3`` window (:data:`SYMMETRIC_OFFSETS`), so the
first and last keyframes get three neighbours.  DROID's kernel visits ``i-1, i-2, i-3, i+3, i+4,
i+5`` (it skips ``i+1`` and ``i+2``); :data:`DROID_OFFSETS` reproduces that.  Offsets that leave
the keyframe range are skipped.
"""

from __future__ import annotations

import torch

from lgu_recon.config.options import FILTER_NEIGHBOURS
from lgu_recon.geometry import se3
from lgu_recon.geometry.projective import iproj, pinhole

Tensor = torch.Tensor

SYMMETRIC_OFFSETS = (-3, -2, -1, 1, 2, 3)
DROID_OFFSETS = (-1, -2, -3, 3, 4, 5)
NEIGHBOURS = dict(zip(FILTER_NEIGHBOURS, (SYMMETRIC_OFFSETS, DROID_OFFSETS)))
"""The offsets of the named neighbour sets of the options (``maps.filter_neighbours``)."""


def neighbour_edges(n: int, offsets: tuple[int, ...], device=None) -> tuple[Tensor, Tensor]:
    """Edges ``(ii, jj)`` ``(E,)`` from each of ``n`` keyframes to ``i + o`` inside ``[0, n)``."""
    i = torch.arange(n, device=device)
    o = torch.as_tensor(offsets, device=device, dtype=torch.long)
    ii, jj = (i[:, None].expand(-1, len(o)).reshape(-1), (i[:, None] + o[None]).reshape(-1))
    keep = (jj >= 0) & (jj < n) & (jj != ii)
    return ii[keep], jj[keep]


def reproject(poses_w2c: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor,
              jj: Tensor) -> tuple[Tensor, Tensor]:
    """Where the pixels of keyframes ``ii`` land in keyframes ``jj``.

    Args:
        poses_w2c: ``(K, 7)`` world-to-camera poses (composed in their dtype, then cast to that
            of ``disps``, so float64 poses keep far-from-origin scenes precise).
        disps: ``(K, H, W)`` inverse depth at the resolution of ``intrinsics (4,)``.
        ii, jj: ``(E,)`` edges.

    Returns:
        ``coords (E, H, W, 2)`` pixel ``(x, y)`` in ``j`` and ``depth (E, H, W)``, the point's depth
        in ``j`` (``<= 0`` behind it; meaningless where ``disps[ii] == 0``).
    """
    G = se3.to_matrix(se3.compose(poses_w2c[jj], se3.inv(poses_w2c[ii]))).to(disps.dtype)
    rays = iproj(torch.ones_like(disps[0]), intrinsics)[..., :3]  # (H, W, 3): (x, y, 1)
    d = disps[ii]
    # the point in j, scaled by the source inverse depth: R [x, y, 1] + t d
    X = torch.einsum("eab,hwb->ehwa", G[:, :3, :3], rays) + G[:, None, None, :3, 3] * d[..., None]
    Z = X[..., 2]
    Zs = torch.where(Z.abs() < 1e-9, torch.full_like(Z, 1e-9), Z)
    return pinhole(X, Zs, intrinsics), Z / d.clamp(min=1e-12)


def agreement(coords: Tensor, depth_ij: Tensor, disps_j: Tensor, valid_i: Tensor,
              thresh: float) -> Tensor:
    """Whether each reprojected pixel agrees with the target view ``(E, H, W)`` bool.

    ``coords (E, H, W, 2)`` and ``depth_ij (E, H, W)`` from :func:`reproject`, ``disps_j (E, H, W)``
    the targets' inverse depth, ``valid_i (E, H, W)`` the sources' valid pixels.
    """
    E, H, W = depth_ij.shape
    u = torch.round(coords[..., 0])
    v = torch.round(coords[..., 1])
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1) & (depth_ij > 0) & valid_i
    flat = (v.clamp(0, H - 1) * W + u.clamp(0, W - 1)).long().reshape(E, -1)
    d_j = torch.gather(disps_j.reshape(E, -1), 1, flat).reshape(E, H, W)
    z_j = 1.0 / d_j.clamp(min=1e-12)
    return inside & (d_j > 0) & ((z_j - depth_ij).abs() <= thresh * depth_ij)


def depth_filter(poses_w2c: Tensor, disps: Tensor, intrinsics: Tensor,
                 offsets: tuple[int, ...] = SYMMETRIC_OFFSETS, thresh: float = 0.02,
                 chunk: int = 8) -> Tensor:
    """Count of agreeing neighbour keyframes per pixel, ``(K, H, W)`` int32.

    Args:
        poses_w2c: ``(K, 7)`` world-to-camera keyframe poses.
        disps: ``(K, H, W)`` inverse depth (0 = invalid) at the resolution of ``intrinsics (4,)``.
        offsets: neighbour offsets (see the module docstring).
        thresh: relative depth tolerance.
        chunk: edges reprojected at once (memory ~ ``12 * chunk * H * W`` floats).
    """
    K = disps.shape[0]
    counts = torch.zeros(disps.shape, dtype=torch.int32, device=disps.device)
    ii, jj = neighbour_edges(K, offsets, disps.device)
    for e0 in range(0, len(ii), chunk):
        i, j = ii[e0:e0 + chunk], jj[e0:e0 + chunk]
        coords, depth_ij = reproject(poses_w2c, disps, intrinsics.to(disps.dtype), i, j)
        agree = agreement(coords, depth_ij, disps[j], disps[i] > 0, thresh)
        counts.index_add_(0, i, agree.to(torch.int32))
    return counts


def consistency_mask(disps: Tensor, counts: Tensor, min_count: int = 2,
                     mean_frac: float = 0.5) -> Tensor:
    """Pixels ``(K, H, W)`` bool kept by the filter: ``count >= min_count`` and
    ``disp > mean_frac * mean valid disp`` of the keyframe."""
    valid = disps > 0
    mean = (disps * valid).sum(dim=(1, 2)) / valid.sum(dim=(1, 2)).clamp(min=1)
    return valid & (counts >= min_count) & (disps > mean_frac * mean[:, None, None])
