"""LGU's multi-scale deformable sampling: offset decoders and the soft offset mask (paper eq. 6-7).

``ofsMap`` and ``ofs_residual`` (both conv3x3 256 -> 98, zero-initialised) read the concatenated
raw features of an edge.  98 channels are ``(7 [i = x], 7 [j = y], 2 [dx, dy])`` per pixel.

* level 0: ``tanh(norm(ofsMap(t))) * tau``;
* level 1: ``(tanh(norm(up(ofs_residual(avgpool2(t))))) * tau + level0) / 2`` (nearest upsampling);
* levels 2 and 3 are not deformed (LGU's code passes zeros).

``norm`` standardises each edge over channels and pixels.  The level-1 offsets are multiplied by
``sigmoid(var)`` of a plain level-1 window lookup (the soft mask Theta) on every lookup.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..ops.correlation import RADIUS
from .gaussian import standardize

Tensor = torch.Tensor

WINDOW = 2 * RADIUS + 1
OFFSET_CHANNELS = WINDOW * WINDOW * 2  # 98


def offset_decoder(in_channels: int = 256) -> nn.Conv2d:
    """A zero-initialised conv3x3 ``in_channels -> 98`` (so fresh offsets are exactly 0)."""
    conv = nn.Conv2d(in_channels, OFFSET_CHANNELS, 3, padding=1)
    nn.init.zeros_(conv.weight)
    nn.init.zeros_(conv.bias)
    return conv


def unflatten_offsets(x: Tensor) -> Tensor:
    """Decoder output ``(N, 98, h, w)`` -> offsets ``(N, h, w, 7, 7, 2)``."""
    N, _, h, w = x.shape
    return x.permute(0, 2, 3, 1).reshape(N, h, w, WINDOW, WINDOW, 2)


def level_offsets(ofs_map: nn.Module, ofs_residual: nn.Module, pair: Tensor,
                  tau: float) -> tuple[Tensor, Tensor]:
    """Level-0 and level-1 offsets ``(N, h, w, 7, 7, 2)`` (each in its level's pixels) from
    ``pair (N, 2C, h, w)`` = ``cat(fmap_i, fmap_j)``."""
    h, w = pair.shape[-2:]
    dims = (1, 2, 3)
    off0 = torch.tanh(standardize(ofs_map(pair), dims)) * tau
    res = ofs_residual(F.avg_pool2d(pair, 2, stride=2))
    res = F.interpolate(res, size=(h, w), mode="nearest")
    off1 = (torch.tanh(standardize(res, dims)) * tau + off0) / 2
    return unflatten_offsets(off0), unflatten_offsets(off1)


def soft_mask(offsets: Tensor, variance: Tensor) -> Tensor:
    """Theta: scale ``offsets (N, h, w, 7, 7, 2)`` per pixel by ``sigmoid(variance (N, h, w))``
    (in ``[0.5, 1)``: textured windows keep their offsets, flat ones lose up to half)."""
    return offsets * torch.sigmoid(variance)[..., None, None, None]
