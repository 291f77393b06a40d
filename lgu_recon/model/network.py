"""The whole network: DROID-SLAM's (``DroidNet``) and LGU-SLAM's (``LGUNet``).

Module names are the checkpoint's: ``fnet``, ``cnet``, (LGU: ``GA``, ``ofsMap``,
``ofs_residual``), ``update``.  The network is stateless; per-edge state (hidden state,
correlation) belongs to the caller (:class:`lgu_recon.matchers.network.NetworkMatcher`).

A caller encodes frames (:meth:`DroidNet.encode_features`, :meth:`DroidNet.encode_context`),
builds the correlation of each new edge once (:meth:`DroidNet.correlation`), and on every update
looks it up at the current reprojection (:meth:`DroidNet.lookup`) and runs ``update``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

from ..ops import correlation_ext
from ..ops import correlation as corr_ops
from .deformable import level_offsets, offset_decoder, soft_mask
from .encoders import BasicEncoder, normalize_images
from .gaussian import GaussianMask, GaussianParams
from ..config.model import NetworkOptions
from .update import UpdateModule

Tensor = torch.Tensor

FEATURE_DIM = 128
MIN_GRID = 2 ** (corr_ops.LEVELS - 1)
"""The coarsest pyramid level needs the grid to be at least this big (8: images >= 64 px)."""


@dataclass
class CorrState:
    """Correlation data of ``E`` edges.

    ``levels`` are the pyramid volumes ``(E, h, w, H_l, W_l)`` (LGU: Gaussian-filtered), or in
    on-the-fly mode the target feature pyramid ``(E, C, H_l, W_l)`` with the raw source features
    ``fmap1 (E, C, h, w)``.  LGU adds the level-0/level-1 ``offsets (E, h, w, 7, 7, 2)``, the
    unfiltered level-1 volume ``theta_level`` when the soft mask reads the original volume, and
    the Gaussian parameters (for the training loss; volume mode only).
    """

    levels: list[Tensor]
    fmap1: Tensor | None = None
    offsets: tuple[Tensor, Tensor] | None = None
    theta_level: Tensor | None = None
    gaussian: GaussianParams | None = None

    @property
    def on_the_fly(self) -> bool:
        return self.fmap1 is not None

    def select(self, index: slice | Tensor) -> CorrState:
        """The state of a subset of the edges."""
        def pick(x):
            return None if x is None else x[index]
        return CorrState(
            [x[index] for x in self.levels], pick(self.fmap1),
            None if self.offsets is None else (self.offsets[0][index], self.offsets[1][index]),
            pick(self.theta_level),
            None if self.gaussian is None else GaussianParams(*(x[index] for x in self.gaussian)))

    def nbytes(self) -> int:
        """Memory held by the state's tensors."""
        tensors = [*self.levels, self.fmap1, *(self.offsets or ()), self.theta_level, *(self.gaussian or ())]
        return sum(t.numel() * t.element_size() for t in tensors if t is not None)


class DroidNet(nn.Module):
    """DROID-SLAM's network (``droid.pth`` layout, heads sliced to 2 channels)."""

    variant = "droid"
    gru_bias = "conv"

    def __init__(self, options: NetworkOptions = NetworkOptions()):
        super().__init__()
        self.options = options
        self.fnet = BasicEncoder(FEATURE_DIM, "instance")
        self.cnet = BasicEncoder(2 * FEATURE_DIM, "none")
        self._add_correlation_modules()
        self.update = UpdateModule(self.gru_bias)

    def _add_correlation_modules(self) -> None:
        """Modules between the encoders and the update operator (none in DROID)."""

    def encode_features(self, images: Tensor) -> Tensor:
        """uint8 RGB ``(B, 3, H, W)`` -> correlation features ``(B, 128, H/8, W/8)``."""
        return self.fnet(normalize_images(images, self.fnet.conv1.weight.dtype))

    def encode_context(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """uint8 RGB ``(B, 3, H, W)`` -> hidden state ``tanh`` and context ``relu`` ``(B, 128, h, w)``."""
        x = self.cnet(normalize_images(images, self.cnet.conv1.weight.dtype))
        net, inp = x.split(FEATURE_DIM, dim=1)
        return torch.tanh(net), torch.relu(inp)

    def correlation(self, fmap1: Tensor, fmap2: Tensor, on_the_fly: bool = False,
                    volume_dtype: torch.dtype | None = None) -> CorrState:
        """Correlation state of edges with source/target features ``fmap1, fmap2 (E, 128, h, w)``.

        ``volume_dtype``: store the volume pyramid in this dtype (e.g. float16 on CUDA, as DROID
        does; lookups return the coordinates' dtype).  Computed in the features' dtype.
        """
        _check_grid(fmap1)
        if on_the_fly:
            return CorrState(corr_ops.feature_pyramid(fmap2), fmap1)
        levels = corr_ops.volume_pyramid(corr_ops.all_pairs_volume(fmap1, fmap2))
        return CorrState(_cast(levels, volume_dtype))

    def lookup(self, state: CorrState, coords: Tensor) -> tuple[Tensor, CorrState]:
        """Correlation features ``(E, 196, h, w)`` at ``coords (E, h, w, 2)``, and the state to keep."""
        if state.on_the_fly:
            return correlation_ext.lookup_on_the_fly(state.fmap1, state.levels, coords), state
        return correlation_ext.lookup(state.levels, coords), state


class LGUNet(DroidNet):
    """LGU-SLAM's network: Gaussian-masked volume, deformable multi-scale lookup, KAN-bias GRU.

    In on-the-fly mode (LGU's backend) there is no Gaussian mask, as upstream.
    """

    variant = "lgu"
    gru_bias = "kan"

    def _add_correlation_modules(self) -> None:
        o = self.options.lgu
        self.GA = GaussianMask(2 * FEATURE_DIM, alpha=o.cov_alpha, beta=o.cov_beta,
                               activation=o.encoder_activation)
        self.ofsMap = offset_decoder(2 * FEATURE_DIM)
        self.ofs_residual = offset_decoder(2 * FEATURE_DIM)

    def correlation(self, fmap1: Tensor, fmap2: Tensor, on_the_fly: bool = False,
                    volume_dtype: torch.dtype | None = None) -> CorrState:
        _check_grid(fmap1)
        o = self.options.lgu
        pair = torch.cat([fmap1, fmap2], dim=1)
        offsets = level_offsets(self.ofsMap, self.ofs_residual, pair, o.offset_scale)
        if on_the_fly:
            return CorrState(corr_ops.feature_pyramid(fmap2), fmap1, offsets)
        volume = corr_ops.all_pairs_volume(fmap1, fmap2)
        params = self.GA(pair.permute(0, 2, 3, 1))
        filtered = correlation_ext.gaussian_mask(volume, params.mean, params.cov, radius=o.gaussian_radius,
                                      strength=o.gaussian_strength, two_pi=o.two_pi)
        theta = corr_ops.volume_pyramid(volume, 2)[1] if o.theta_source == "original" else None
        return CorrState(_cast(corr_ops.volume_pyramid(filtered), volume_dtype), None, offsets,
                         None if theta is None else _cast([theta], volume_dtype)[0], params)

    def lookup(self, state: CorrState, coords: Tensor) -> tuple[Tensor, CorrState]:
        o = self.options.lgu
        off0, off1 = state.offsets
        rest = [None] * (len(state.levels) - 2)
        if state.on_the_fly:
            var = correlation_ext.window_variance_on_the_fly(state.fmap1, state.levels[1], coords, o.theta_radius, 1)
            off1 = soft_mask(off1, var)
            out = correlation_ext.lookup_on_the_fly(state.fmap1, state.levels, coords, offsets=[off0, off1, *rest])
            return out, state
        level1 = state.theta_level if state.theta_level is not None else state.levels[1]
        off1 = soft_mask(off1, correlation_ext.window_variance(level1, coords, o.theta_radius, 1, o.border))
        out = correlation_ext.lookup(state.levels, coords, offsets=[off0, off1, *rest], border=o.border)
        return out, (replace(state, offsets=(off0, off1)) if o.decay_level1_offsets else state)


def _cast(levels: list[Tensor], dtype: torch.dtype | None) -> list[Tensor]:
    return levels if dtype is None else [x.to(dtype) for x in levels]


def _check_grid(fmap: Tensor) -> None:
    h, w = fmap.shape[-2:]
    if h < MIN_GRID or w < MIN_GRID:
        raise ValueError(f"the network needs a feature grid of at least {MIN_GRID}x{MIN_GRID} "
                         f"(images of {8 * MIN_GRID}x{8 * MIN_GRID} px); got {w}x{h}")


def build_network(options: NetworkOptions = NetworkOptions()) -> DroidNet:
    """A freshly initialised :class:`DroidNet` or :class:`LGUNet` per ``options.variant``."""
    return (LGUNet if options.variant == "lgu" else DroidNet)(options)
