"""LGU's ``KANLinear``: the efficient-KAN B-spline layer used for the GRU's global gate biases.

``y = W_base @ SiLU(x) + sum_k (spline_weight * spline_scaler)[..., k] @ B_k(x)`` with cubic
B-spline bases ``B_k`` (``grid_size + order = 6`` per input) on a uniform knot vector that extends
``order`` cells beyond ``[-1, 1]`` on each side.  No bias.  The knots are a saved buffer ``grid``
``(in_features, grid_size + 2 * order + 1)``; LGU never refits them, so they are loaded, not
recomputed.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

Tensor = torch.Tensor

GRID_SIZE = 3
ORDER = 3
GRID_RANGE = (-1.0, 1.0)
SCALE_NOISE = 0.1


def uniform_knots(in_features: int, grid_size: int = GRID_SIZE, order: int = ORDER,
                  grid_range: tuple[float, float] = GRID_RANGE, *, dtype: torch.dtype = torch.float32,
                  device: torch.device | str | None = None) -> Tensor:
    """Uniform knots ``(in_features, grid_size + 2 * order + 1)`` from ``lo - order * h`` to
    ``hi + order * h`` with ``h = (hi - lo) / grid_size``."""
    lo, hi = grid_range
    h = (hi - lo) / grid_size
    k = torch.arange(-order, grid_size + order + 1, dtype=dtype, device=device)
    return (k * h + lo).expand(in_features, -1).contiguous()


def b_spline_bases(x: Tensor, knots: Tensor, order: int = ORDER) -> Tensor:
    """Cox-de Boor bases of ``x (M, in)`` on ``knots (in, G)`` -> ``(M, in, G - 1 - order)``.

    Order 0 is the indicator of ``[t_k, t_{k+1})``; each order ``p`` mixes neighbours with
    ``(x - t_k) / (t_{k+p} - t_k)`` and ``(t_{k+p+1} - x) / (t_{k+p+1} - t_{k+1})``.
    """
    x = x[..., None]
    t = knots
    bases = ((x >= t[:, :-1]) & (x < t[:, 1:])).to(x.dtype)
    for p in range(1, order + 1):
        left = (x - t[:, :-(p + 1)]) / (t[:, p:-1] - t[:, :-(p + 1)])
        right = (t[:, p + 1:] - x) / (t[:, p + 1:] - t[:, 1:-p])
        bases = left * bases[..., :-1] + right * bases[..., 1:]
    return bases


def greville_abscissae(knots: Tensor, order: int = ORDER) -> Tensor:
    """Knot averages ``(in, G - 1 - order)``: ``sum_k xi_k B_k(x) = x`` inside the grid range."""
    n = knots.shape[-1] - 1 - order
    return knots.unfold(-1, order, 1)[..., 1:n + 1, :].mean(-1)


class KANLinear(nn.Module):
    """``(M, in_features)`` -> ``(M, out_features)``; see the module docstring."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        n_bases = GRID_SIZE + ORDER
        self.register_buffer("grid", uniform_knots(in_features))
        self.base_weight = nn.Parameter(torch.empty(out_features, in_features))
        self.spline_weight = nn.Parameter(torch.empty(out_features, in_features, n_bases))
        self.spline_scaler = nn.Parameter(torch.empty(out_features, in_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming-uniform base weights and scalers, small uniform noise as spline coefficients."""
        nn.init.kaiming_uniform_(self.base_weight, a=math.sqrt(5))
        nn.init.kaiming_uniform_(self.spline_scaler, a=math.sqrt(5))
        with torch.no_grad():
            self.spline_weight.uniform_(-0.5, 0.5).mul_(SCALE_NOISE / GRID_SIZE)

    def forward(self, x: Tensor) -> Tensor:
        base = F.linear(F.silu(x), self.base_weight)
        bases = b_spline_bases(x, self.grid).reshape(x.shape[0], -1)
        coef = (self.spline_weight * self.spline_scaler[..., None]).reshape(self.out_features, -1)
        return base + F.linear(bases, coef)

    @torch.no_grad()
    def set_affine(self, weight: Tensor, bias: Tensor) -> None:
        """Make the layer compute ``weight @ x + bias`` exactly for ``x`` in the grid range.

        Cubic B-splines reproduce polynomials up to degree 3 there: ``sum_k B_k = 1`` and
        ``sum_k xi_k B_k(x) = x`` (Greville abscissae ``xi``).  So the spline coefficients become
        ``weight[o, i] * xi_k + bias[o] / in``, the scalers 1 and the base weights 0.
        ``weight (out, in)``, ``bias (out,)``.
        """
        xi = greville_abscissae(self.grid)  # (in, n_bases)
        coef = weight[..., None] * xi[None] + (bias / self.in_features)[:, None, None]
        self.base_weight.zero_()
        self.spline_scaler.fill_(1.0)
        self.spline_weight.copy_(coef)
