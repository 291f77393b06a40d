"""The update operator (``update.*``): correlation/motion encoders, ConvGRU, heads, GraphAgg.

All tensors are flat over edges: ``E`` edges on an ``(h, w)`` grid, ``U`` unique source frames.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ..ops.correlation import LEVELS, RADIUS
from .kan import KANLinear

Tensor = torch.Tensor
GruBias = Literal["conv", "kan"]

HIDDEN = 128
CORR_CHANNELS = LEVELS * (2 * RADIUS + 1) ** 2  # 196
MOTION_CLAMP = 64.0
GRAD_CLIP = 0.01
ETA_SCALE = 0.01
UPSAMPLE = 8
UPMASK_CHANNELS = UPSAMPLE * UPSAMPLE * 9  # 576


class _GradientClipFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        return torch.where((g.abs() > GRAD_CLIP) | torch.isnan(g), torch.zeros_like(g), g)


class GradientClip(nn.Module):
    """Identity forward; backward zeroes gradient entries with ``|g| > 0.01`` and NaNs (DROID)."""

    def forward(self, x: Tensor) -> Tensor:
        return _GradientClipFn.apply(x)


class ConvGRU(nn.Module):
    """ConvGRU with a global (spatially pooled) gate bias.

    ``pooled = mean_hw(sigmoid(w(h)) * h)``; the biases ``g_z, g_r, g_q`` are 1x1 convs of it
    (DROID, ``conv*_glo``) or ``KANLinear`` layers (LGU, ``kan*_glo``), broadcast over the grid.
    """

    def __init__(self, bias: GruBias, hidden: int = HIDDEN, inputs: int = 320):
        super().__init__()
        self.bias = bias
        self.convz = nn.Conv2d(hidden + inputs, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + inputs, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + inputs, hidden, 3, padding=1)
        self.w = nn.Conv2d(hidden, hidden, 1)
        if bias == "conv":
            self.convz_glo = nn.Conv2d(hidden, hidden, 1)
            self.convr_glo = nn.Conv2d(hidden, hidden, 1)
            self.convq_glo = nn.Conv2d(hidden, hidden, 1)
        elif bias == "kan":
            self.kanz_glo = KANLinear(hidden, hidden)
            self.kanr_glo = KANLinear(hidden, hidden)
            self.kanq_glo = KANLinear(hidden, hidden)
        else:
            raise ValueError(f"unknown GRU bias {bias!r}; use 'conv' or 'kan'")

    def global_biases(self, h: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Gate biases ``(E, hidden, 1, 1)`` each from the hidden state ``h (E, hidden, h, w)``."""
        pooled = (torch.sigmoid(self.w(h)) * h).mean(dim=(2, 3), keepdim=True)
        if self.bias == "conv":
            return self.convz_glo(pooled), self.convr_glo(pooled), self.convq_glo(pooled)
        flat = pooled.flatten(1)
        return tuple(m(flat)[..., None, None] for m in (self.kanz_glo, self.kanr_glo, self.kanq_glo))

    def forward(self, h: Tensor, x: Tensor) -> Tensor:
        """New hidden state ``(E, hidden, h, w)`` from ``h`` and the input ``x (E, inputs, h, w)``."""
        gz, gr, gq = self.global_biases(h)
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx) + gz)
        r = torch.sigmoid(self.convr(hx) + gr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)) + gq)
        return (1 - z) * h + z * q


def scatter_mean(x: Tensor, index: Tensor, size: int) -> Tensor:
    """Mean of the rows of ``x (E, ...)`` sharing ``index (E,)`` in ``[0, size)`` -> ``(size, ...)``."""
    sums = torch.zeros(size, *x.shape[1:], dtype=x.dtype, device=x.device).index_add_(0, index, x)
    counts = torch.bincount(index, minlength=size).clamp(min=1).to(x.dtype)
    return sums / counts.view(-1, *([1] * (x.dim() - 1)))


class GraphAgg(nn.Module):
    """Per-frame aggregation over the edges leaving it: damping ``eta`` and the upsampling mask."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(HIDDEN, HIDDEN, 3, padding=1)
        self.conv2 = nn.Conv2d(HIDDEN, HIDDEN, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.eta = nn.Sequential(nn.Conv2d(HIDDEN, 1, 3, padding=1), GradientClip(), nn.Softplus())
        self.upmask = nn.Sequential(nn.Conv2d(HIDDEN, UPMASK_CHANNELS, 1))

    def forward(self, net: Tensor, ii: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``net (E, 128, h, w)``, source frames ``ii (E,)`` -> ``eta (U, h, w)``,
        ``upmask (U, 576, h, w)`` and the frames ``(U,)`` (sorted unique ``ii``) they belong to."""
        return self.aggregate(self.embed(net), ii)

    def embed(self, net: Tensor) -> Tensor:
        """The per-edge part ``(E, 128, h, w)`` (can run in chunks of edges)."""
        return self.relu(self.conv1(net))

    def aggregate(self, x: Tensor, ii: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The rest of :meth:`forward`, from the :meth:`embed` output ``x`` of all edges."""
        frames, ix = torch.unique(ii, return_inverse=True)
        x = scatter_mean(x, ix, len(frames))
        x = self.relu(self.conv2(x))
        return ETA_SCALE * self.eta(x)[:, 0], self.upmask(x), frames


class UpdateOutput(NamedTuple):
    net: Tensor  # (E, 128, h, w) new hidden state
    delta: Tensor  # (E, h, w, 2) flow revision, grid pixels
    weight: Tensor  # (E, h, w, 2) confidence in (0, 1)
    eta: Tensor | None  # (U, h, w) depth damping of the unique source frames
    upmask: Tensor | None  # (U, 576, h, w) convex-upsampling logits
    frames: Tensor | None  # (U,) the unique source frames, sorted


def _head(sigmoid: bool) -> nn.Sequential:
    """conv3x3 - ReLU - conv3x3 (2 channels) - GradientClip [- Sigmoid]."""
    layers = [nn.Conv2d(HIDDEN, HIDDEN, 3, padding=1), nn.ReLU(inplace=True),
              nn.Conv2d(HIDDEN, 2, 3, padding=1), GradientClip()]
    return nn.Sequential(*layers, *([nn.Sigmoid()] if sigmoid else []))


class UpdateModule(nn.Module):
    """DROID's update operator (``bias="conv"``) or LGU's KAN-bias variant (``bias="kan"``)."""

    def __init__(self, bias: GruBias = "conv"):
        super().__init__()
        self.corr_encoder = nn.Sequential(nn.Conv2d(CORR_CHANNELS, 128, 1), nn.ReLU(inplace=True),
                                          nn.Conv2d(128, 128, 3, padding=1), nn.ReLU(inplace=True))
        self.flow_encoder = nn.Sequential(nn.Conv2d(4, 128, 7, padding=3), nn.ReLU(inplace=True),
                                          nn.Conv2d(128, 64, 3, padding=1), nn.ReLU(inplace=True))
        self.weight = _head(sigmoid=True)
        self.delta = _head(sigmoid=False)
        self.gru = ConvGRU(bias, HIDDEN, 128 + 128 + 64)
        self.agg = GraphAgg()

    def forward(self, net: Tensor, inp: Tensor, corr: Tensor, motion: Tensor | None = None,
                ii: Tensor | None = None, chunk: int | None = None) -> UpdateOutput:
        """One update.  ``net, inp (E, 128, h, w)``; ``corr (E, 196, h, w)``; ``motion (E, 4, h, w)``
        = [flow (2), target residual (2)] (``None``: zeros, as in the motion filter; clamped to
        +-64); with source frames ``ii (E,)`` GraphAgg also runs.  ``chunk``: run the per-edge
        layers on at most this many edges at a time (same result, bounded peak memory)."""
        if motion is None:
            motion = torch.zeros(net.shape[0], 4, *net.shape[2:], dtype=net.dtype, device=net.device)
        E = net.shape[0]
        step = E if chunk is None else max(int(chunk), 1)
        parts = [self._per_edge(net[s:s + step], inp[s:s + step], corr[s:s + step],
                                motion[s:s + step], ii is not None) for s in range(0, E, step)]
        net, delta, weight, embedded = (
            torch.cat(x) if x[0] is not None else None for x in zip(*parts))
        if ii is None:
            return UpdateOutput(net, delta, weight, None, None, None)
        eta, upmask, frames = self.agg.aggregate(embedded, ii)
        return UpdateOutput(net, delta, weight, eta, upmask, frames)

    def _per_edge(self, net, inp, corr, motion, agg: bool):
        c = self.corr_encoder(corr)
        m = self.flow_encoder(motion.clamp(-MOTION_CLAMP, MOTION_CLAMP))
        net = self.gru(net, torch.cat([inp, c, m], dim=1))
        delta = self.delta(net).permute(0, 2, 3, 1)
        weight = self.weight(net).permute(0, 2, 3, 1)
        return net, delta, weight, (self.agg.embed(net) if agg else None)


def convex_upsample(data: Tensor, mask: Tensor) -> Tensor:
    """Convex 8x upsampling: ``data (B, h, w, D)``, logits ``mask (B, 576, h, w)`` -> ``(B, 8h, 8w, D)``.

    The mask is read as ``(9 neighbours, 8 sub-rows, 8 sub-columns)`` per grid pixel and
    softmaxed over the neighbours; each output pixel is the weighted sum of the 3x3 neighbourhood
    (zero padded) of its grid pixel.  Values are not rescaled (right for disparity; multiply a
    flow by 8 yourself).
    """
    B, h, w, D = data.shape
    s = UPSAMPLE
    weights = torch.softmax(mask.view(B, 1, 9, s, s, h, w), dim=2)
    nbrs = F.unfold(data.permute(0, 3, 1, 2), 3, padding=1).view(B, D, 9, 1, 1, h, w)
    up = (weights * nbrs).sum(dim=2)  # (B, D, s, s, h, w)
    return up.permute(0, 4, 2, 5, 3, 1).reshape(B, s * h, s * w, D)


def upsample_disparity(disp: Tensor, mask: Tensor) -> Tensor:
    """Grid inverse depth ``disp (B, h, w)`` -> ``(B, 8h, 8w)`` with :func:`convex_upsample`."""
    return convex_upsample(disp[..., None], mask)[..., 0]
