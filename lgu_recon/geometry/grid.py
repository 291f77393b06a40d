"""The 1/8 grid of the SLAM state: where its pixels sit in the working image, its intrinsics, and
how working-resolution maps are sampled onto it and back.

A :class:`Grid` is ``stride`` working pixels per grid pixel, grid pixel ``u`` sitting at working
pixel ``stride * u + offset`` (pixel centres at integers).  Two conventions are in use, each
stated here once and declared by the matcher that needs it (``Matcher.grid``):

- :data:`NETWORK` (offset 0): upstream DROID-SLAM's.  Its encoders' feature at grid pixel ``u`` is
  centred at image pixel ``8u`` and it hands the network and its BA ``intrinsics / 8``; droid.pth,
  LGU-SLAM's weights and lgu-recon's own trainer expect it.
- :data:`BLOCKS` (offset 3.5): the classical matcher pools 8x8 blocks of working pixels
  ``8u .. 8u+7``, whose centres are at ``8u + 3.5``.

Everything on one run (buffer, filler, global BA, maps) takes the matcher's grid, so the
intrinsics, the sensor-depth sampling and the depth upsampling agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

Tensor = torch.Tensor


def inset(valid: Tensor, margin: int) -> Tensor:
    """``(H, W) bool``: the pixels of ``valid (H, W) bool`` at least ``margin`` pixels (in the
    max norm) from every invalid one; the contrast edge of an invalid region stays out."""
    if margin <= 0:
        return valid.clone()
    invalid = (~valid).to(torch.float32)[None, None]
    return F.max_pool2d(invalid, 2 * margin + 1, stride=1, padding=margin)[0, 0] == 0


@dataclass(frozen=True)
class Grid:
    """``stride`` working pixels per grid pixel; grid pixel ``u`` at working ``stride u + offset``."""

    stride: int = 8
    offset: float = 0.0

    def size(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """Working ``(H, W)`` -> grid ``(h, w)``; both must be multiples of the stride."""
        H, W = image_size
        if H % self.stride or W % self.stride:
            raise ValueError(f"working size {W}x{H} must be a multiple of {self.stride}")
        return H // self.stride, W // self.stride

    def intrinsics(self, intrinsics: Tensor) -> Tensor:
        """Working ``[fx, fy, cx, cy]`` ``(..., 4)`` -> the grid's ``(..., 4)``: the pinhole whose
        pixel ``u`` is working pixel ``stride u + offset``."""
        s = float(self.stride)
        scale = intrinsics.new_tensor([s, s, s, s])
        shift = intrinsics.new_tensor([0.0, 0.0, self.offset, self.offset])
        return (intrinsics - shift) / scale

    def working_intrinsics(self, intrinsics: Tensor) -> Tensor:
        """The inverse of :meth:`intrinsics`: the grid's ``[fx, fy, cx, cy]`` -> the working
        images'."""
        s = float(self.stride)
        scale = intrinsics.new_tensor([s, s, s, s])
        shift = intrinsics.new_tensor([0.0, 0.0, self.offset, self.offset])
        return intrinsics * scale + shift

    def to_grid(self, x: Tensor) -> Tensor:
        """Working pixel coordinates -> grid coordinates, any shape."""
        return (x - self.offset) / self.stride

    def to_working(self, u: Tensor) -> Tensor:
        """Grid coordinates -> working pixel coordinates, any shape."""
        return u * self.stride + self.offset

    def pick(self, values: Tensor) -> Tensor:
        """``(..., H, W)`` -> ``(..., h, w)``: the working pixel nearest each grid pixel (the lower
        one on a tie), e.g. ground-truth inverse depth for training (``8u + 3`` under
        :data:`BLOCKS`, DROID-SLAM's ``3::8``; ``8u`` under :data:`NETWORK`)."""
        first = math.ceil(self.offset - 0.5)
        return values[..., first::self.stride, first::self.stride]

    def box_taps(self) -> tuple[int, list[float]]:
        """The box of ``stride`` working pixels centred on a grid pixel, as 1-D taps: the first
        tap's offset from ``stride u`` and each tap's weight (its pixel's overlap with the box;
        end taps are fractional when the centre is not half-way between pixels)."""
        lo = self.offset - self.stride / 2
        hi = lo + self.stride
        first, last = math.floor(lo + 0.5), math.ceil(hi - 0.5)
        return first, [min(p + 0.5, hi) - max(p - 0.5, lo) for p in range(first, last + 1)]

    def pool(self, values: Tensor, valid: Tensor, min_share: float = 0.5) -> Tensor:
        """Mean of ``values (..., H, W)`` over the valid pixels ``valid (..., H, W)`` bool in the
        box of each grid pixel (:meth:`box_taps`) -> ``(..., h, w)``, 0 where under ``min_share``
        of the box's weight inside the image is valid."""
        H, W = values.shape[-2:]
        h, w = self.size((H, W))
        first, taps = self.box_taps()
        t = values.new_tensor(taps)
        k, s = len(taps), self.stride
        pad_lo = max(-first, 0)
        pads = (pad_lo, max(first + (w - 1) * s + k - W, 0), pad_lo, max(first + (h - 1) * s + k - H, 0))
        start = first + pad_lo
        weight = t[:, None, None] * t[None, None, :]  # (k, 1, k) over the window's (rows, cols)

        def box_sum(x: Tensor) -> Tensor:
            x = F.pad(x.reshape(-1, H, W), pads)[:, start:, start:].contiguous()
            n, Hp, Wp = x.shape
            # windows (n, h, k, w, k): under BLOCKS exactly the 8x8 blocks, summed as blocks
            win = x.as_strided((n, h, k, w, k), (Hp * Wp, s * Wp, Wp, s, 1))
            return (win * weight).sum(dim=(2, 4)).reshape(*values.shape[:-2], h, w)

        mask = valid.to(values.dtype)
        num, den = box_sum(values * mask), box_sum(mask)
        ok = (den >= min_share * box_sum(torch.ones_like(mask))) & (den > 0)
        return torch.where(ok, num / den.clamp(min=1e-12), torch.zeros_like(num))

    def cells_inside(self, valid: Tensor, margin: int) -> Tensor:
        """``(h, w) bool``: the grid pixels whose whole box lies in :func:`inset` ``(valid,
        margin)``, ``valid (H, W) bool`` at the working resolution."""
        inside = inset(valid, margin)
        return self.pool(torch.ones(inside.shape), inside, min_share=1.0) > 0

    def cell_layout(self) -> tuple[int, Tensor]:
        """How working pixels fall into the cells between neighbouring grid pixels: the padding
        before the first pixel that makes cell ``c`` (between grid pixels ``c - 1`` and ``c``) the
        working pixels ``stride c - pad .. stride c - pad + stride - 1``, and each of those
        pixels' phase ``(stride,)``: its grid distance past grid pixel ``c - 1``."""
        pad = self.stride - math.ceil(self.offset)
        phase = (torch.arange(self.stride, dtype=torch.float64) + math.ceil(self.offset) - self.offset)
        return pad, phase / self.stride

    def linear_taps(self, n: int, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor, Tensor]:
        """Linear interpolation between ``n`` grid pixels along an axis at each of its
        ``stride n`` working pixels: the lower and upper grid index ``(stride n,)`` and the upper
        one's weight, the positions clamped to the outermost grid pixels (beyond them, their value).
        Under :data:`BLOCKS` this is ``F.interpolate(..., mode="bilinear", align_corners=False)``."""
        x = torch.arange(n * self.stride, device=device, dtype=torch.float64)
        g = self.to_grid(x).clamp(0, n - 1)
        lo = g.floor().long()
        hi = (lo + 1).clamp(max=n - 1)
        return lo, hi, (g - lo).to(dtype)

    def nearest_index(self, n: int, device=None) -> Tensor:
        """For each of ``stride n`` working pixels along an axis, the index ``(stride n,)`` of the
        nearest of ``n`` grid pixels (clamped at the ends; the lower one on a tie)."""
        x = torch.arange(n * self.stride, device=device, dtype=torch.float64)
        return torch.ceil(self.to_grid(x) - 0.5).clamp(0, n - 1).long()


NETWORK = Grid(stride=8, offset=0.0)
"""Upstream DROID-SLAM's grid (``intrinsics / 8``), the one the learned matchers' weights expect."""

BLOCKS = Grid(stride=8, offset=3.5)
"""Grid pixels at the centres of 8x8 blocks, the classical matcher's pooled flow."""
