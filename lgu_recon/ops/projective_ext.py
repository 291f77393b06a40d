"""Compiled twin of :func:`lgu_recon.geometry.projective.induced_flow` (the frame distance)."""

from __future__ import annotations

import torch

from ..geometry import projective
from .build import edge_transforms, module_for

Tensor = torch.Tensor


def induced_flow(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor, jj: Tensor,
                 *, beta: float = 0.5) -> Tensor:
    """:func:`lgu_recon.geometry.projective.induced_flow`, compiled when available: the mean
    induced flow ``(E,)`` of edges ``i -> j`` (1000 below 75% valid pixels)."""
    mod = module_for(disps, poses, intrinsics)
    if mod is None or disps.dim() != 3 or intrinsics.numel() != 4:
        return projective.induced_flow(poses, disps, intrinsics, ii, jj, beta=beta)
    ii = ii.to(device=disps.device, dtype=torch.long)
    jj = jj.to(device=disps.device, dtype=torch.long)
    G, _ = edge_transforms(poses, ii, jj, disps.dtype)
    return mod.induced_flow(G, disps.contiguous(), intrinsics.to(disps.dtype).reshape(4).contiguous(),
                            ii.contiguous(), float(beta))
