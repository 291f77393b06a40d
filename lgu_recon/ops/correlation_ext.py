"""Compiled twins of :mod:`lgu_recon.ops.correlation` (same names, arguments and results): the
window lookups of a correlation volume and of on-the-fly features, and LGU's Gaussian mask, each
with its autograd wrapper around the extension's forward and backward.  Where no extension serves
the tensors (:func:`lgu_recon.ops.build.module_for`), the reference runs."""

from __future__ import annotations

import torch

from . import correlation as ref
from .build import module_for

Tensor = torch.Tensor


class _CorrLookup(torch.autograd.Function):
    """Window lookup of a correlation volume; gradients to the volume, coords and offsets."""

    @staticmethod
    def forward(ctx, volume, coords, offsets, radius, level, top_left):
        mod = module_for(volume)
        off = offsets.contiguous() if offsets is not None else volume.new_empty(0)
        ctx.save_for_backward(volume, coords, off)
        ctx.cfg = (mod, radius, level, top_left, offsets is not None)
        return mod.corr_lookup_forward(volume, coords, off, radius, level, top_left)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        volume, coords, off = ctx.saved_tensors
        mod, radius, level, top_left, has_off = ctx.cfg
        nv, nc, no = ctx.needs_input_grad[:3]
        no = bool(no and has_off)
        gv, gc, go = mod.corr_lookup_backward(volume, coords, off, grad.contiguous(), radius,
                                              level, top_left, bool(nv), bool(nc), no)
        return (gv if nv else None, gc if nc else None, go if no else None, None, None, None)


def sample_window(volume: Tensor, coords: Tensor, radius: int, level: int = 0,
                  offsets: Tensor | None = None, border: str = "corner") -> Tensor:
    """``sample_volume(volume, sample_points(coords, radius, level, offsets), border)`` ->
    ``(N, h, w, (2r+1)^2)``, compiled when available (differentiable in all three tensors).

    ``volume (N, h, w, H_l, W_l)``, ``coords (N, h, w, 2)`` level-0 pixels, ``offsets``
    ``(N, h, w, 2r+1, 2r+1, 2)`` or None; see :mod:`lgu_recon.ops.correlation`.
    """
    if border not in ("corner", "top_left"):
        raise ValueError(f"unknown border rule {border!r}; use 'corner' or 'top_left'")
    tensors = [volume, coords] + ([offsets] if offsets is not None else [])
    mod = module_for(*tensors)
    if (mod is None or any(t.dtype != volume.dtype for t in tensors) or volume.dim() != 5
            or coords.shape != (*volume.shape[:3], 2)):
        return ref.sample_volume(volume, ref.sample_points(coords, radius, level, offsets), border)
    return _CorrLookup.apply(volume.contiguous(), coords.contiguous(), offsets, int(radius),
                             int(level), border == "top_left")


def lookup(pyramid: list[Tensor], coords: Tensor, radius: int = 3,
           offsets: list[Tensor | None] | None = None, border: str = "corner") -> Tensor:
    """:func:`lgu_recon.ops.correlation.lookup` (same arguments, same ``(N, L*K, h, w)``
    result), each level through :func:`sample_window`."""
    out = []
    for level, vol in enumerate(pyramid):
        off = offsets[level] if offsets is not None else None
        out.append(sample_window(vol, coords, radius, level, off, border).permute(0, 3, 1, 2))
    return torch.cat(out, dim=1)


def window_variance(volume: Tensor, coords: Tensor, radius: int, level: int,
                    border: str = "corner") -> Tensor:
    """:func:`lgu_recon.ops.correlation.window_variance` through :func:`sample_window`."""
    return sample_window(volume, coords, radius, level, None, border).var(dim=-1)


class _CorrFeatures(torch.autograd.Function):
    """On-the-fly correlation window from channels-last features; gradients to both feature
    maps, the coords and the offsets."""

    @staticmethod
    def forward(ctx, f1, f2, coords, offsets, radius, level, top_left):
        mod = module_for(f1)
        off = offsets.contiguous() if offsets is not None else f1.new_empty(0)
        ctx.save_for_backward(f1, f2, coords, off)
        ctx.cfg = (mod, radius, level, top_left, offsets is not None)
        return mod.corr_features_forward(f1, f2, coords, off, radius, level, top_left)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        f1, f2, coords, off = ctx.saved_tensors
        mod, radius, level, top_left, has_off = ctx.cfg
        n1, n2, nc, no = (bool(x) for x in ctx.needs_input_grad[:4])
        no = no and has_off
        g1, g2, gc, go = mod.corr_features_backward(f1, f2, coords, off, grad.contiguous(),
                                                    radius, level, top_left, n1, n2, nc, no)
        return (g1 if n1 else None, g2 if n2 else None, gc if nc else None, go if no else None,
                None, None, None)


def sample_features_window(fmap1: Tensor, fmap2: Tensor, coords: Tensor, radius: int,
                           level: int = 0, offsets: Tensor | None = None,
                           border: str = "corner") -> Tensor:
    """``sample_features(fmap1, fmap2, sample_points(coords, radius, level, offsets), border)``
    -> ``(N, h, w, (2r+1)^2)``, compiled when available (differentiable in all four tensors).

    ``fmap1 (N, C, h, w)`` and ``fmap2 (N, C, H_l, W_l)`` already scaled (see
    :func:`lgu_recon.ops.correlation.feature_pyramid`), ``coords (N, h, w, 2)`` level-0
    pixels, ``offsets (N, h, w, 2r+1, 2r+1, 2)`` or None.  The extension reads the features
    channels last (one contiguous vector per pixel) and never forms a volume: memory is the
    output's.
    """
    if border not in ("corner", "top_left"):
        raise ValueError(f"unknown border rule {border!r}; use 'corner' or 'top_left'")
    tensors = [fmap1, fmap2, coords] + ([offsets] if offsets is not None else [])
    mod = module_for(*tensors)
    if (mod is None or any(t.dtype != fmap1.dtype for t in tensors) or fmap1.dim() != 4
            or fmap2.dim() != 4 or fmap2.shape[:2] != fmap1.shape[:2]
            or coords.shape != (fmap1.shape[0], *fmap1.shape[2:], 2)):
        return ref.sample_features(fmap1, fmap2, ref.sample_points(coords, radius, level, offsets),
                                   border)
    f1 = fmap1.permute(0, 2, 3, 1).contiguous()
    f2 = fmap2.permute(0, 2, 3, 1).contiguous()
    return _CorrFeatures.apply(f1, f2, coords.contiguous(), offsets, int(radius), int(level),
                               border == "top_left")


def lookup_on_the_fly(fmap1: Tensor, pyramid: list[Tensor], coords: Tensor, radius: int = 3,
                      offsets: list[Tensor | None] | None = None, border: str = "corner") -> Tensor:
    """:func:`lgu_recon.ops.correlation.lookup_on_the_fly` (same arguments and result), each
    level through :func:`sample_features_window`."""
    f1 = fmap1 / ref.FEATURE_SCALE
    out = []
    for level, f2 in enumerate(pyramid):
        off = offsets[level] if offsets is not None else None
        out.append(sample_features_window(f1, f2, coords, radius, level, off, border).permute(0, 3, 1, 2))
    return torch.cat(out, dim=1)


def window_variance_on_the_fly(fmap1: Tensor, fmap2_level: Tensor, coords: Tensor, radius: int,
                               level: int, border: str = "corner") -> Tensor:
    """:func:`lgu_recon.ops.correlation.window_variance_on_the_fly` through
    :func:`sample_features_window`."""
    return sample_features_window(fmap1 / ref.FEATURE_SCALE, fmap2_level, coords, radius, level,
                                  None, border).var(dim=-1)


class _GaussianMask(torch.autograd.Function):
    """LGU's Gaussian mask; gradients to the volume, the means and the variances."""

    @staticmethod
    def forward(ctx, volume, mean, cov, radius, strength, two_pi):
        mod = module_for(volume)
        ctx.save_for_backward(volume, mean, cov)
        ctx.cfg = (mod, radius, strength, two_pi)
        return mod.gaussian_mask_forward(volume, mean, cov, radius, strength, two_pi)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        volume, mean, cov = ctx.saved_tensors
        mod, radius, strength, two_pi = ctx.cfg
        nv, nm, nc = (bool(x) for x in ctx.needs_input_grad[:3])
        gv, gm, gc = mod.gaussian_mask_backward(volume, mean, cov, grad.contiguous(), radius,
                                                strength, two_pi, nv, nm or nc)
        return gv if nv else None, gm if nm else None, gc if nc else None, None, None, None


def gaussian_mask(volume: Tensor, mean: Tensor, cov: Tensor, *, radius: int = 4,
                  strength: float = 3.0, two_pi: float = 6.28) -> Tensor:
    """:func:`lgu_recon.ops.correlation.gaussian_mask` (same arguments and result), compiled
    when available: only the ``(2r+1)^2`` window of each slice is computed, and no mask tensor
    of the volume's size is formed (the reference's is, forward and backward)."""
    tensors = [volume, mean, cov]
    mod = module_for(*tensors)
    if (mod is None or any(t.dtype != volume.dtype for t in tensors) or volume.dim() != 5
            or mean.shape != (*volume.shape[:3], 2) or cov.shape != mean.shape):
        return ref.gaussian_mask(volume, mean, cov, radius=radius, strength=strength,
                                 two_pi=two_pi)
    return _GaussianMask.apply(volume.contiguous(), mean.contiguous(), cov.contiguous(),
                               int(radius), float(strength), float(two_pi))
