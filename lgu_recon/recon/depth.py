"""Dense keyframe depth: the 1/8-grid inverse depth of the SLAM state at the working resolution.

Grid convention: the run's :class:`~lgu_recon.geometry.grid.Grid` (the matcher's) places grid
pixel ``u`` at working pixel ``stride u + offset``, so working pixel ``x`` sits at grid coordinate
``(x - offset) / stride``; :func:`bilinear_upsample`, :func:`joint_bilateral_upsample` and
:func:`smooth_mask` all use that mapping, and :func:`convex_upsample` fills each 8x8 block from the
3x3 grid neighbourhood of its grid pixel (the learned matcher's mask layout).

Inverse depth ``0`` marks an invalid pixel everywhere in this package; depth is ``1 / disp``.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from lgu_recon.config.options import UpsampleOptions
from lgu_recon.geometry.grid import Grid
from lgu_recon.io.atomic import replacing, write_bytes_atomic

Tensor = torch.Tensor

CONVEX_TAPS = 9
"""A convex-upsampling mask weighs the 3x3 grid neighbourhood of each block."""
CONVEX_STRIDE = 8
"""...for each of the 8x8 working pixels of the block (the network's mask layout)."""

PNG_MAX = 65535
METRIC_PNG_SCALE = 1000.0
"""16-bit depth PNGs of metric runs store millimetres (value = metres * 1000) when they fit."""


def bilinear_upsample(disps: Tensor, grid: Grid) -> Tensor:
    """Grid inverse depth ``(K, h, w)`` -> ``(K, sh, sw)``, bilinear between grid pixels at
    their working positions (:meth:`~lgu_recon.geometry.grid.Grid.linear_taps`: clamped to the
    outermost ones at the border).  Invalid (0) taps are excluded by normalising with the valid
    weight."""
    K, h, w = disps.shape
    y0, y1, fy = grid.linear_taps(h, disps.device, disps.dtype)
    x0, x1, fx = grid.linear_taps(w, disps.device, disps.dtype)

    def interp(x: Tensor) -> Tensor:
        rows = x[:, y0] * (1 - fy)[:, None] + x[:, y1] * fy[:, None]
        return rows[:, :, x0] * (1 - fx) + rows[:, :, x1] * fx

    valid = (disps > 0).to(disps.dtype)
    num, den = interp(disps * valid), interp(valid)
    return torch.where(den > 1e-3, num / den.clamp(min=1e-3), torch.zeros_like(num))


def _cell_offsets(grid: Grid, device, dtype) -> tuple[Tensor, Tensor]:
    """Grid offsets ``(4, s, s)`` in x and y from each working pixel of a cell (the ``s x s``
    pixels between four grid pixels, :meth:`~lgu_recon.geometry.grid.Grid.cell_layout`) to the
    cell's corners ``(ty, tx)`` in ``{0, 1}^2`` (row-major), in grid pixels."""
    s = grid.stride
    _, phase = grid.cell_layout()
    phase = phase.to(device, dtype)
    corner = torch.arange(2, device=device, dtype=dtype)
    ty, tx = torch.meshgrid(corner, corner, indexing="ij")
    dx = tx.reshape(-1, 1, 1) - phase.reshape(1, 1, s)
    dy = ty.reshape(-1, 1, 1) - phase.reshape(1, s, 1)
    return dx.expand(-1, s, s), dy.expand(-1, s, s)


def joint_bilateral_upsample(disps: Tensor, images: Tensor, grid: Grid,
                             options: UpsampleOptions = UpsampleOptions()) -> Tensor:
    """Edge-aware upsampling of grid inverse depth with the working image as guide.

    Each working pixel ``p`` fits ``d(q) ~ a + b dx + c dy`` by weighted least squares over the
    4 valid block centres ``q`` around it (``dx, dy`` the grid-pixel offsets of ``q`` from ``p``
    under the grid convention) and takes ``a``.  The weights
    ``(1 - |dx|)(1 - |dy|) * exp(-|I(p) - Ibar(q)|^2 / 2 s_c^2)`` (``Ibar(q)`` the mean colour
    of block ``q``) keep depth from bleeding across colour edges, as in joint bilateral upsampling
    (Kopf et al. 2007), measured from the best-matching tap so that a pixel unlike all its taps
    still gets their spatial mean; the first-order fit keeps planes exact (inverse depth of a
    plane is affine in the pixel), which a weighted mean would bias wherever the weights are
    lopsided.  A ridge of ``ridge * sum(w)`` on the slopes falls back to the weighted mean where
    the weighted taps are collinear.  The result is clamped to the range of the taps that carry
    weight.  Work is done per cell of ``s x s`` pixels between four grid pixels (the image padded
    to whole cells), so each pixel touches exactly its 4 taps; block colours are the means of the
    boxes around the grid pixels (:meth:`~lgu_recon.geometry.grid.Grid.pool`).

    Args:
        disps: ``(K, h, w)`` inverse depth on ``grid``, 0 = invalid.
        images: ``(K, 3, sh, sw)`` RGB in [0, 1] (float) on the device of ``disps``.

    Returns:
        ``(K, sh, sw)`` inverse depth, 0 where no valid tap has weight.
    """
    K, h, w = disps.shape
    s = grid.stride
    pad_lo, _ = grid.cell_layout()
    pad_hi = s - pad_lo  # pixels of padding before the first and after the last cell
    hc, wc = h + 1, w + 1  # cells
    dx, dy = (t.reshape(1, 4, 1, s, 1, s) for t in _cell_offsets(grid, disps.device, disps.dtype))
    spatial = (1 - dx.abs()) * (1 - dy.abs())
    out = []
    for k0 in range(0, K, options.chunk):
        d = F.pad(disps[k0:k0 + options.chunk], (1, 1, 1, 1))  # zero: invalid
        img = images[k0:k0 + options.chunk].to(disps.dtype)
        n = len(d)
        block_colour = F.pad(grid.pool(img, torch.ones_like(img, dtype=torch.bool), 0.0),
                             (1, 1, 1, 1), mode="replicate")
        taps_d = F.unfold(d[:, None], 2).reshape(n, 4, hc, 1, wc, 1)
        taps_c = F.unfold(block_colour, 2).reshape(n, 3, 4, hc, 1, wc, 1)
        pix = F.pad(img, (pad_lo, pad_hi, pad_lo, pad_hi), mode="replicate").reshape(n, 3, 1, hc, s, wc, s)
        colour_dist = ((pix - taps_c) ** 2).sum(1)  # (n, 4, hc, 8, wc, 8)
        valid = taps_d > 0
        best = torch.where(valid, colour_dist, torch.full_like(colour_dist, float("inf")))
        colour_dist = colour_dist - best.amin(1, keepdim=True).nan_to_num(posinf=0.0)
        wt = torch.exp(-colour_dist / (2 * options.sigma_color ** 2)) * spatial * valid
        s0, sx, sy = wt.sum(1), (wt * dx).sum(1), (wt * dy).sum(1)
        sxx, sxy, syy = (wt * dx * dx).sum(1), (wt * dx * dy).sum(1), (wt * dy * dy).sum(1)
        r0, r1, r2 = (wt * taps_d).sum(1), (wt * taps_d * dx).sum(1), (wt * taps_d * dy).sum(1)
        sxx, syy = sxx + options.ridge * s0, syy + options.ridge * s0
        # Cramer's rule for the intercept of [[s0 sx sy] [sx sxx sxy] [sy sxy syy]] x = r
        minor = sxx * syy - sxy * sxy
        det = s0 * minor - sx * (sx * syy - sxy * sy) + sy * (sx * sxy - sxx * sy)
        det_a = r0 * minor - sx * (r1 * syy - sxy * r2) + sy * (r1 * sxy - sxx * r2)
        ok = s0 > 1e-9
        a = det_a / torch.where(ok, det, torch.ones_like(det))
        carries = (wt > 1e-3 * wt.amax(1, keepdim=True)) & valid
        lo = torch.where(carries, taps_d, torch.full_like(wt, float("inf"))).amin(1)
        hi = torch.where(carries, taps_d, torch.zeros_like(wt)).amax(1)
        up = torch.where(ok, torch.minimum(torch.maximum(a, lo), hi), torch.zeros_like(a))
        out.append(up.reshape(n, hc * s, wc * s)[:, pad_lo:pad_lo + h * s, pad_lo:pad_lo + w * s])
    return torch.cat(out)


def convex_upsample(disps: Tensor, mask: Tensor) -> Tensor:
    """Convex upsampling with a learned mask (the LGU-SLAM / DROID network's upsampling head).

    Args:
        disps: ``(K, h, w)`` grid inverse depth.
        mask: ``(K, 576, h, w)`` logits, laid out ``(9, 8, 8)``: for each of the 64 working pixels
            ``(py, px)`` of a block, weights over the 3x3 grid neighbourhood of the block
            (row-major, zero padded at the border), normalised by a softmax over the 9 taps.

    Returns:
        ``(K, 8h, 8w)`` inverse depth, each pixel a convex combination of its 9 taps.
    """
    K, h, w = disps.shape
    s = CONVEX_STRIDE
    weights = torch.softmax(mask.reshape(K, CONVEX_TAPS, s, s, h, w), dim=1)
    taps = F.unfold(disps[:, None], 3, padding=1).reshape(K, CONVEX_TAPS, 1, 1, h, w)
    up = (weights * taps).sum(1)  # (K, 8, 8, h, w): (py, px, v, u)
    return up.permute(0, 3, 1, 4, 2).reshape(K, h * s, w * s)


def smooth_mask(disps: Tensor, max_ratio: float, grid: Grid) -> Tensor:
    """Working pixels ``(K, sh, sw)`` bool whose nearest grid pixel's 3x3 neighbourhood of
    inverse depth ``(K, h, w)`` spans at most ``max_ratio`` (max / min of the valid taps).

    Upsampling bridges foreground and background across a depth discontinuity; the blocks next to
    one hold both, so their pixels are dropped (a grazing floor also spans a large ratio near the
    horizon, where its depth is poor anyway).
    """
    inf = torch.full_like(disps, float("inf"))
    hi = F.max_pool2d(disps[:, None], 3, stride=1, padding=1)
    lo = -F.max_pool2d(-torch.where(disps > 0, disps, inf)[:, None], 3, stride=1, padding=1)
    smooth = (hi <= max_ratio * lo)[:, 0]
    rows = grid.nearest_index(disps.shape[1], disps.device)
    cols = grid.nearest_index(disps.shape[2], disps.device)
    return smooth[:, rows][:, :, cols]


def merge_sensor_depth(disps: Tensor, sensor_depth: Tensor) -> Tensor:
    """Inverse depth ``(K, H, W)`` with the valid pixels of metric sensor depth ``(K, H, W)``
    (metres, 0 = invalid) replacing the estimate; elsewhere the estimate stays."""
    return torch.where(sensor_depth > 0, 1.0 / sensor_depth.clamp(min=1e-6), disps)


def disp_to_depth(disps: Tensor) -> Tensor:
    """Inverse depth -> depth, any shape; 0 stays 0 (invalid)."""
    return torch.where(disps > 0, 1.0 / disps.clamp(min=1e-12), torch.zeros_like(disps))


# --- export (--save-depth) ---------------------------------------------------------------


def png_depth_scale(max_depth: float, metric: bool) -> float:
    """Stored value per depth unit for 16-bit PNGs: millimetres for metric depth when the largest
    depth fits, else the largest scale with 3 significant digits that fits ``max_depth``."""
    if max_depth <= 0:
        return METRIC_PNG_SCALE if metric else 1.0
    fit = PNG_MAX / max_depth
    if metric and METRIC_PNG_SCALE <= fit:
        return METRIC_PNG_SCALE
    digits = 10.0 ** (math.floor(math.log10(fit)) - 2)
    return math.floor(fit / digits) * digits


def encode_depth_png(depth: np.ndarray, scale: float) -> bytes:
    """``(H, W)`` depth (0 = invalid) -> 16-bit PNG bytes storing ``round(depth * scale)``."""
    value = np.rint(depth.astype(np.float64) * scale)
    stored = np.where((value > 0) & (value <= PNG_MAX), value, 0).astype(np.uint16)
    ok, buf = cv2.imencode(".png", stored)
    if not ok:
        raise RuntimeError("OpenCV could not encode a 16-bit PNG")
    return buf.tobytes()


def save_depth_maps(folder: Path, stems: list[str], depths: np.ndarray, fmt: str,
                    metric: bool) -> dict:
    """Write depth maps ``(K, H, W)`` as ``folder/<stem>.png`` (16-bit) or ``.npy`` (float32),
    atomically; returns what a report needs: format, count and the PNG scale (value per unit)."""
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "npy":
        for stem, depth in zip(stems, depths):
            with replacing(folder / f"{stem}.npy", ".tmp.npy") as tmp:
                np.save(tmp, depth.astype(np.float32))
        return {"format": "npy", "count": len(stems), "units": "float32, 0 = invalid"}
    if fmt != "png":
        raise ValueError(f"unknown depth format {fmt!r}; use 'png' or 'npy'")
    scale = png_depth_scale(float(depths.max()) if depths.size else 0.0, metric)
    for stem, depth in zip(stems, depths):
        write_bytes_atomic(folder / f"{stem}.png", encode_depth_png(depth, scale))
    return {"format": "png", "count": len(stems), "scale": scale,
            "units": f"uint16 = depth * {scale:g}, 0 = invalid"}
