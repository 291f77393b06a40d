"""LGU's learnable Gaussian uncertainty (checkpoint module ``GA``; paper eq. 3-5).

From the concatenated raw features of an edge, ``GA.map`` (256 -> 16, tanh) encodes each source
pixel; ``meanMap`` (16 -> 2, zero-initialised) predicts the residual of the Gaussian's mean from
the pixel's own grid position (an identity-motion prior), ``covMap`` (16 -> 2) the diagonal
variances after a per-edge standardisation: ``alpha * sigmoid(norm(.)) + beta``.  The mask itself
is :func:`lgu_recon.ops.correlation.gaussian_mask`.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ..geometry.projective import coords_grid
from ..config.model import Activation

Tensor = torch.Tensor

HIDDEN = 16
NORM_EPS = 1e-5


def standardize(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """``(x - mean) / sqrt(var + 1e-5)`` over ``dims`` (biased variance, no affine)."""
    mean = x.mean(dim=dims, keepdim=True)
    var = x.var(dim=dims, keepdim=True, unbiased=False)
    return (x - mean) / torch.sqrt(var + NORM_EPS)


class GaussianParams(NamedTuple):
    mean: Tensor  # (N, h, w, 2) Gaussian centre (x, y) in target-grid pixels
    cov: Tensor  # (N, h, w, 2) diagonal variances (vx, vy)

    @property
    def det(self) -> Tensor:
        """Covariance determinant ``(N, h, w)``; LGU's training loss uses ``theta = 2 det``."""
        return self.cov[..., 0] * self.cov[..., 1]


class GaussianMask(nn.Module):
    """Predicts per-pixel Gaussian parameters of an edge; see the module docstring."""

    def __init__(self, in_features: int = 256, *, alpha: float = 5.0, beta: float = 0.05,
                 activation: Activation = "tanh"):
        super().__init__()
        self.alpha, self.beta = alpha, beta
        self.activation = torch.tanh if activation == "tanh" else F.gelu
        self.meanMap = nn.Linear(HIDDEN, 2)
        self.covMap = nn.Linear(HIDDEN, 2)
        self.map = nn.Linear(in_features, HIDDEN)
        # LGU registers the encoder twice; the state dict holds GA.map.* and GA.mapA.0.*
        self.mapA = nn.Sequential(self.map)
        nn.init.zeros_(self.meanMap.weight)
        nn.init.zeros_(self.meanMap.bias)

    def forward(self, pair: Tensor) -> GaussianParams:
        """``pair (N, h, w, 2C)``: channels-last ``cat(fmap_i, fmap_j)`` (raw, not /4)."""
        N, h, w, _ = pair.shape
        t = self.activation(self.mapA(pair))
        grid = coords_grid(h, w, dtype=pair.dtype, device=pair.device)
        mean = grid + self.meanMap(t)
        cov = torch.sigmoid(standardize(self.covMap(t), dims=(1, 2, 3))) * self.alpha + self.beta
        return GaussianParams(mean, cov)
