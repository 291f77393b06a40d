"""Compiled twin of :func:`lgu_recon.ops.point_to_plane.linearize` (the RGB-D depth term)."""

from __future__ import annotations

import torch

from ..geometry import se3
from . import point_to_plane as ref
from .build import edge_transforms, module_for

Tensor = torch.Tensor


def linearize(poses: Tensor, surf: ref.Surfaces, intrinsics: Tensor, ii: Tensor, jj: Tensor,
              weight: float, gate: float, nk: int = 0) -> ref.PointToPlane:
    """:func:`lgu_recon.ops.point_to_plane.linearize`, compiled when available (CPU): the same
    pieces, summed over the pixel pairs in float64 (the reference sums in the surfaces'
    dtype)."""
    mod = module_for(surf.sample, poses, intrinsics)
    if mod is None or not hasattr(mod, "p2p_linearize"):
        return ref.linearize(poses, surf, intrinsics, ii, jj, weight, gate, nk)
    dtype = surf.sample.dtype
    ii = ii.to(device=poses.device, dtype=torch.long).contiguous()
    jj = jj.to(device=poses.device, dtype=torch.long).contiguous()
    G, Gij = edge_transforms(poses, ii, jj, dtype)
    h, w = surf.shape
    Hjj, gj, pairs, *focal = mod.p2p_linearize(
        G, surf.sample.contiguous(), surf.target.contiguous(), surf.row.contiguous(), ii, jj,
        intrinsics.reshape(4).to(dtype).contiguous(), h, w, float(weight), float(gate),
        ref.HUBER_SIGMAS, ref.NORMAL_COS, int(nk))
    out = ref.PointToPlane(se3.adjoint(Gij.double()), Hjj, gj, pairs)
    if nk:
        out.Hjf, out.Hff, out.gf = focal
    return out
