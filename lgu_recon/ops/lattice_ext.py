"""Compiled twin of :func:`lgu_recon.ops.lattice.interpolate`."""

from __future__ import annotations

import torch

from . import lattice as ref
from .build import module_for

Tensor = torch.Tensor


def interpolate(lattice: Tensor, cols: Tensor, rows: Tensor) -> Tensor:
    """:func:`lgu_recon.ops.lattice.interpolate`, compiled when available (CPU, float32); the
    compiled op releases the GIL, so threads calling it run at once."""
    mod = module_for(lattice, cols, rows)
    if mod is None or not hasattr(mod, "lattice_interp") or lattice.dtype != torch.float32 \
            or min(lattice.shape[1:]) < 2:
        return ref.interpolate(lattice, cols, rows)
    return mod.lattice_interp(lattice.contiguous(), cols.to(lattice.dtype).contiguous(),
                              rows.to(lattice.dtype).contiguous())
