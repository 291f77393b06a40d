"""Correlation ops in plain torch: the reference definition the compiled twins must match.

DROID-SLAM correlates the 1/8-grid feature maps of the two frames of an edge.  The all-pairs
volume ``C[n, y, x, y2, x2] = <f_i(y, x), f_j(y2, x2)> / 16`` (each map divided by 4) is avg-pooled
over the target dimensions into a 4-level pyramid; the update operator reads a ``(2r+1)^2``
bilinear window (``r = 3``) around the current reprojection on every level.  The on-the-fly
variant pools the *features* of frame ``j`` instead (correlation is linear in ``f_j``) and
correlates a chunk of source pixels at a time, sampling the windows from that slice: the same
values, with memory bounded by the chunk instead of ``h*w`` times the target size.

LGU-SLAM adds a Gaussian mask on the level-0 volume (paper eq. 3-5) and a deformable lookup:
each window point is moved by a predicted per-pixel offset.

Conventions shared by every function here:

* coordinates are ``(x, y)`` in pixels of the grid being sampled (level ``l`` divides by ``2^l``);
* a window of radius ``r`` has ``K = (2r+1)^2`` points; point ``k = i * (2r+1) + j`` sits at
  offset ``(i - r, j - r)``, i.e. ``i`` indexes **x** and ``j`` indexes **y** (DROID's channel order);
* bilinear sampling pads with zeros.  ``border="corner"`` checks each of the 4 corners on its
  own (DROID's kernels, and LGU's on-the-fly sampler); ``border="top_left"`` returns 0 unless the
  top-left corner is inside and then checks the other three (LGU's volume kernels).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..config.model import Border

Tensor = torch.Tensor

RADIUS = 3
LEVELS = 4
FEATURE_SCALE = 4.0
"""Each feature map is divided by this before the dot product (the volume is ``/16``)."""

_FAR = 1e6  # sample points are clamped to +-_FAR (and NaN sent there): always outside, still exact


def all_pairs_volume(fmap1: Tensor, fmap2: Tensor) -> Tensor:
    """All-pairs correlation of ``fmap1, fmap2 (N, C, h, w)`` -> ``(N, h, w, h, w)``."""
    N, C, h, w = fmap1.shape
    a = fmap1.reshape(N, C, h * w) / FEATURE_SCALE
    b = fmap2.reshape(N, C, h * w) / FEATURE_SCALE
    return torch.matmul(a.transpose(1, 2), b).view(N, h, w, h, w)


def _pool_target(x: Tensor) -> Tensor:
    """2x2 average pooling of the last two dims of ``(..., H, W)`` (floor at odd sizes)."""
    *lead, H, W = x.shape
    pooled = F.avg_pool2d(x.reshape(-1, 1, H, W), 2, stride=2)
    return pooled.view(*lead, H // 2, W // 2)


def volume_pyramid(volume: Tensor, levels: int = LEVELS) -> list[Tensor]:
    """Levels ``0 .. levels-1`` of ``volume (N, h, w, H, W)``: ``(N, h, w, H / 2^l, W / 2^l)``."""
    out = [volume]
    for _ in range(1, levels):
        out.append(_pool_target(out[-1]))
    return out


def feature_pyramid(fmap: Tensor, levels: int = LEVELS) -> list[Tensor]:
    """Scaled, pooled target features for on-the-fly correlation: ``fmap (N, C, H, W)`` ->
    ``levels`` maps ``(N, C, H / 2^l, W / 2^l)``, each already divided by :data:`FEATURE_SCALE`."""
    out = [fmap / FEATURE_SCALE]
    for _ in range(1, levels):
        out.append(F.avg_pool2d(out[-1], 2, stride=2))
    return out


def window(radius: int, *, dtype: torch.dtype, device: torch.device | str | None) -> Tensor:
    """Integer window offsets ``(K, 2)`` as ``(dx, dy)`` in x-major order (see module docstring)."""
    d = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    dx, dy = torch.meshgrid(d, d, indexing="ij")
    return torch.stack([dx, dy], dim=-1).reshape(-1, 2)


def zero_centre(offsets: Tensor) -> Tensor:
    """``offsets (..., R, R, 2)`` with the window centre's offset set to 0 (a new tensor; the
    centre gets no gradient)."""
    R = offsets.shape[-2]
    keep = torch.ones(R, R, 1, dtype=offsets.dtype, device=offsets.device)
    keep[R // 2, R // 2] = 0
    return offsets * keep


def sample_points(coords: Tensor, radius: int, level: int = 0, offsets: Tensor | None = None) -> Tensor:
    """Window sample points ``(N, h, w, K, 2)`` around ``coords / 2^level``.

    ``coords (N, h, w, 2)`` are level-0 pixels; ``offsets (N, h, w, 2r+1, 2r+1, 2)`` (level-``l``
    pixels, ``[..., i = x, j = y, (dx, dy)]``) move every point but the centre.
    """
    N, h, w, _ = coords.shape
    pts = (coords / 2 ** level)[..., None, :] + window(radius, dtype=coords.dtype, device=coords.device)
    if offsets is not None:
        pts = pts + zero_centre(offsets).reshape(N, h, w, -1, 2)
    return pts


def _corners(points: Tensor, H: int, W: int, border: Border) -> list[tuple[Tensor, Tensor]]:
    """Bilinear corners of ``points (..., 2)`` on an ``H x W`` grid: 4 pairs of flat index
    ``(...)`` (long, clamped into range) and weight ``(...)`` (0 for a skipped corner)."""
    if border not in ("corner", "top_left"):
        raise ValueError(f"unknown border rule {border!r}; use 'corner' or 'top_left'")
    points = torch.nan_to_num(points, nan=-_FAR, posinf=_FAR, neginf=-_FAR).clamp(-_FAR, _FAR)
    x, y = points[..., 0], points[..., 1]
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()

    def inside(xi, yi):
        return (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H)

    top_left = inside(x0, y0)
    out = []
    for ox, oy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                        (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + ox, y0 + oy
        ok = inside(xi, yi)
        if border == "top_left":
            ok = ok & top_left
        idx = yi.clamp(0, H - 1) * W + xi.clamp(0, W - 1)
        out.append((idx, torch.where(ok, wgt, torch.zeros_like(wgt))))
    return out


def sample_volume(volume: Tensor, points: Tensor, border: Border = "corner") -> Tensor:
    """Bilinear lookup of ``volume (N, h, w, H, W)`` at ``points (N, h, w, K, 2)`` -> ``(N, h, w, K)``.

    Each source pixel ``(y, x)`` reads its own correlation map ``volume[n, y, x]``.
    """
    N, h, w, H, W = volume.shape
    K = points.shape[-2]
    flat = volume.reshape(N * h * w, H * W)
    out = None
    for idx, wgt in _corners(points.reshape(N * h * w, K, 2), H, W, border):
        term = torch.gather(flat, 1, idx) * wgt
        out = term if out is None else out + term
    return out.view(N, h, w, K)


_CHUNK_ELEMS = 1 << 22
"""Elements of the slice of the volume that :func:`sample_features` holds at once (16 MiB fp32)."""


def sample_features(fmap1: Tensor, fmap2: Tensor, points: Tensor, border: Border = "corner") -> Tensor:
    """On-the-fly correlation: ``<fmap1(y, x), bilinear fmap2 at points>`` -> ``(N, h, w, K)``.

    ``fmap1 (N, C, h, w)`` and ``fmap2 (N, C, H, W)`` are already scaled (see
    :func:`feature_pyramid`); ``points (N, h, w, K, 2)``.  Bilinear sampling is linear, so this
    correlates a chunk of source pixels with all of ``fmap2`` (one matrix product) and samples
    that slice of the volume: the all-pairs values, with memory bounded by the chunk.
    """
    N, C, h, w = fmap1.shape
    H, W = fmap2.shape[-2:]
    K = points.shape[-2]
    a = fmap1.reshape(N, C, h * w).transpose(1, 2)
    b = fmap2.reshape(N, C, H * W)
    pts = points.reshape(N, h * w, 1, K, 2)
    step = max(1, _CHUNK_ELEMS // max(N * H * W, 1))
    out = []
    for s in range(0, h * w, step):
        vol = torch.matmul(a[:, s:s + step], b)  # (N, n, H*W)
        n = vol.shape[1]
        out.append(sample_volume(vol.view(N, n, 1, H, W), pts[:, s:s + step], border).view(N, n, K))
    return torch.cat(out, dim=1).view(N, h, w, K)


def lookup(pyramid: list[Tensor], coords: Tensor, radius: int = RADIUS,
           offsets: list[Tensor | None] | None = None, border: Border = "corner") -> Tensor:
    """Windowed lookup of a volume pyramid at ``coords (N, h, w, 2)`` -> ``(N, L*K, h, w)``.

    ``pyramid`` holds ``L`` volumes ``(N, h, w, H_l, W_l)``; ``offsets`` (optional) one entry
    ``(N, h, w, 2r+1, 2r+1, 2)`` or ``None`` per level for the deformable lookup.  Channels are
    level-major, then the x-major window order.
    """
    out = []
    for level, vol in enumerate(pyramid):
        off = offsets[level] if offsets is not None else None
        pts = sample_points(coords, radius, level, off)
        out.append(sample_volume(vol, pts, border).permute(0, 3, 1, 2))
    return torch.cat(out, dim=1)


def lookup_on_the_fly(fmap1: Tensor, pyramid: list[Tensor], coords: Tensor, radius: int = RADIUS,
                      offsets: list[Tensor | None] | None = None, border: Border = "corner") -> Tensor:
    """:func:`lookup` computed from features: ``fmap1 (N, C, h, w)`` (raw) and ``pyramid`` from
    :func:`feature_pyramid` of ``fmap2`` -> ``(N, L*K, h, w)``, equal to :func:`lookup` on
    :func:`volume_pyramid` of :func:`all_pairs_volume`."""
    f1 = fmap1 / FEATURE_SCALE
    out = []
    for level, f2 in enumerate(pyramid):
        off = offsets[level] if offsets is not None else None
        pts = sample_points(coords, radius, level, off)
        out.append(sample_features(f1, f2, pts, border).permute(0, 3, 1, 2))
    return torch.cat(out, dim=1)


def gaussian_mask(volume: Tensor, mean: Tensor, cov: Tensor, *, radius: int = 4,
                  strength: float = 3.0, two_pi: float = 6.28) -> Tensor:
    """LGU's Gaussian uncertainty mask on a level-0 volume (paper eq. 5) -> ``(N, h, w, H, W)``.

    For source pixel ``p`` with mean ``mean[p] = (mx, my)`` and diagonal variances
    ``cov[p] = (vx, vy)`` (both ``(N, h, w, 2)``), every target pixel ``X`` with
    ``|X - floor(mean)|_inf <= radius`` becomes
    ``C * (1 + strength * exp(-((X-m)_x^2 / vx + (X-m)_y^2 / vy) / 2) / (two_pi * sqrt(vx vy)))``;
    the rest is unchanged.  ``strength = 0`` is the identity; LGU's code uses ``two_pi = 6.28``.
    The Gaussian is separable, so the mask costs two small 1-D factors and one product.
    """
    H, W = volume.shape[-2:]
    kw = {"dtype": volume.dtype, "device": volume.device}
    xs, ys = torch.arange(W, **kw), torch.arange(H, **kw)
    mx, my = mean[..., 0:1], mean[..., 1:2]
    vx, vy = cov[..., 0:1], cov[..., 1:2]
    in_x = ((xs - torch.floor(mx)).abs() <= radius).to(volume.dtype)
    in_y = ((ys - torch.floor(my)).abs() <= radius).to(volume.dtype)
    gx = torch.exp(-0.5 * (xs - mx) ** 2 / vx) * in_x  # (N, h, w, W)
    gy = torch.exp(-0.5 * (ys - my) ** 2 / vy) * in_y  # (N, h, w, H)
    amp = strength / (two_pi * torch.sqrt(vx * vy))  # (N, h, w, 1)
    mask = (amp * gy)[..., :, None] * gx[..., None, :]
    return torch.addcmul(volume, volume, mask)


def window_variance(volume: Tensor, coords: Tensor, radius: int, level: int,
                    border: Border = "corner") -> Tensor:
    """Unbiased variance over the ``(2r+1)^2`` window of a plain lookup of one pyramid level
    ``volume (N, h, w, H_l, W_l)`` at ``coords (N, h, w, 2)`` (level-0 pixels) -> ``(N, h, w)``."""
    vals = sample_volume(volume, sample_points(coords, radius, level), border)
    return vals.var(dim=-1)


def window_variance_on_the_fly(fmap1: Tensor, fmap2_level: Tensor, coords: Tensor, radius: int,
                               level: int, border: Border = "corner") -> Tensor:
    """:func:`window_variance` from features (``fmap1`` raw, ``fmap2_level`` from
    :func:`feature_pyramid`) -> ``(N, h, w)``."""
    vals = sample_features(fmap1 / FEATURE_SCALE, fmap2_level, sample_points(coords, radius, level), border)
    return vals.var(dim=-1)
