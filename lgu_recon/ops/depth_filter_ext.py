"""Compiled twin of :func:`lgu_recon.ops.depth_filter.depth_filter`."""

from __future__ import annotations

import torch

from . import depth_filter as ref
from .build import edge_transforms, module_for

Tensor = torch.Tensor


def depth_filter(poses_w2c: Tensor, disps: Tensor, intrinsics: Tensor,
                 offsets: tuple[int, ...] | None = None, thresh: float = 0.02,
                 chunk: int = 8) -> Tensor:
    """:func:`lgu_recon.ops.depth_filter.depth_filter`, compiled when available: the count
    ``(K, H, W)`` int32 of agreeing neighbour keyframes per pixel (``chunk`` only matters for
    the reference)."""
    if offsets is None:
        offsets = ref.SYMMETRIC_OFFSETS
    mod = module_for(disps, poses_w2c, intrinsics)
    if mod is None or disps.dim() != 3 or intrinsics.numel() != 4:
        return ref.depth_filter(poses_w2c, disps, intrinsics, offsets, thresh, chunk)
    K = disps.shape[0]
    ii, jj = ref.neighbour_edges(K, tuple(offsets), disps.device)
    order = torch.argsort(ii, stable=True)
    ii, jj = ii[order], jj[order]
    G, _ = edge_transforms(poses_w2c, ii, jj, disps.dtype)
    start = torch.zeros(K + 1, dtype=torch.long, device=disps.device)
    start[1:] = torch.cumsum(torch.bincount(ii, minlength=K), 0)
    return mod.depth_filter(G, disps.contiguous(), intrinsics.to(disps.dtype).reshape(4).contiguous(),
                            start, jj.contiguous(), float(thresh))
