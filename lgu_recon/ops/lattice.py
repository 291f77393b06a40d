"""A coarse lattice interpolated bilinearly at the pixels of a box (the feature tracks' dense warp
field, :mod:`lgu_recon.recon.tracks`), in plain torch: the definition of op ``lattice_interp``,
whose compiled twin is :mod:`lgu_recon.ops.lattice_ext`."""

from __future__ import annotations

import torch

Tensor = torch.Tensor


def interpolate(lattice: Tensor, cols: Tensor, rows: Tensor) -> Tensor:
    """``lattice (C, h, w)`` at the pixels of a box: output ``(C, Hb, Wb)``, pixel ``(y, x)`` the
    bilinear interpolation at lattice coordinates ``(cols[x], rows[y])`` (``cols (Wb,)``,
    ``rows (Hb,)`` in lattice points, ``h, w >= 2``; coordinates beyond the lattice are clamped
    to it): ``grid_sample`` with border padding."""
    h, w = lattice.shape[1:]
    gx = (2 * cols / (w - 1) - 1)[None, :].expand(len(rows), -1)
    gy = (2 * rows / (h - 1) - 1)[:, None].expand(-1, len(cols))
    grid = torch.stack([gx, gy], -1)[None].to(lattice.dtype)
    return torch.nn.functional.grid_sample(lattice[None], grid, mode="bilinear",
                                           padding_mode="border", align_corners=True)[0]
