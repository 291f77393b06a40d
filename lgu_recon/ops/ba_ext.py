"""Compiled twins of the dense BA's inner loops (:mod:`lgu_recon.ops.ba`): the per-edge
linearisation and the Schur-complement system with its depth back-substitution.  Call them only
where :func:`lgu_recon.ops.build.use` said yes; they raise
:class:`~lgu_recon.ops.build.ExtensionUnavailable` otherwise."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import se3
from .build import ExtensionUnavailable, edge_transforms, module_for

Tensor = torch.Tensor


def ba_linearize(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor,
                 weights: Tensor, ii: Tensor, jj: Tensor, huber: float | None, depth: bool,
                 nk: int = 0):
    """The pieces of ``lgu_recon.ops.ba._Linearization`` ``(Ad, Hjj, gj, Eij, Cz, bz)``
    computed by the extension (the per-depth ones None unless ``depth``); with ``nk`` (1 or 2)
    free log-focals also ``(Hjf, Hff, gf, Ef, chi2, nobs)`` after them (``Ef`` None unless
    ``depth``), in the order of the dataclass's fields.

    Inputs as ``_linearize`` takes them: ``targets``/``weights`` planar ``(E, 2, h*w)``,
    ``intrinsics (1 or E, 4)``, ``ii``/``jj (E,)``.  Call only where :func:`use` said yes
    for ``("ba_linearize", disps)``; free focals need CPU tensors (the CUDA build's
    linearisation keeps the focal fixed).
    """
    mod = module_for(disps, poses, targets, weights)
    if mod is None:
        raise ExtensionUnavailable("ba_linearize: no extension for these tensors")
    cpu = disps.device.type == "cpu"
    if nk and not cpu:
        raise ExtensionUnavailable("ba_linearize: free focals run on the CPU only")
    dtype = disps.dtype
    G, Gij = edge_transforms(poses, ii, jj, dtype)
    # the CUDA build's ba_linearize takes no nk
    Hjj, gj, Eij, Cz, bz, *focal = mod.ba_linearize(
        G, disps.contiguous(), intrinsics.reshape(-1, 4).to(dtype).contiguous(),
        targets.to(dtype).contiguous(), weights.to(dtype).contiguous(),
        ii.to(device=disps.device, dtype=torch.long).contiguous(),
        -1.0 if huber is None else float(huber), bool(depth), *((int(nk),) if cpu else ()))
    Ad = se3.adjoint(Gij.double())
    pieces = (Ad, Hjj, gj, Eij, Cz, bz) if depth else (Ad, Hjj, gj, None, None, None)
    if not nk:
        return pieces
    Hjf, Hff, gf, Ef, chi2, nobs = focal
    return (*pieces, Hjf, Hff, gf, Ef if depth else None, chi2, nobs)


@dataclass(frozen=True)
class LinearizationPoint:
    """What :func:`ba_assemble` linearised at, in the extension's layouts (``G .. F`` of its C++
    twin), and every edge's ``E`` rows ``(E, 6, hw)`` where it kept them (empty where not: then
    :func:`ba_backsub` computes each depth frame's rows again from ``args``)."""

    args: tuple
    rows: Tensor


def ba_assemble(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor,
                weights: Tensor, eta: Tensor, disps_sens: Tensor | None, ii: Tensor, jj: Tensor,
                kidx: Tensor, kx: Tensor, pi: Tensor, pj: Tensor, pk: Tensor, F: int,
                huber: float | None, sensor_weight: float, depth: bool, nk: int = 0,
                keep_rows: bool = True, reuse: LinearizationPoint | None = None):
    """One Gauss-Newton system of ``ops.ba.dense_ba`` with the depths eliminated:
    ``(S (6F, 6F), rhs (6F,), Ad (E, 6, 6), point, Q (K, hw), bz (K, hw))``, float64
    for the first three, where ``S = H - E C^-1 E^T``, ``rhs = v - E C^-1 bz``,
    ``Q = C^-1`` (damping and sensor prior included) and ``point`` the
    :class:`LinearizationPoint` for :func:`ba_backsub` (it holds ``disps``: change them only
    after the back-substitution); without ``depth`` (motion only) just ``H`` and ``v`` (the
    last three None).

    With ``nk`` (1 or 2, CPU only) free log-focals (``ops.ba.calibrating_ba``'s system): ``S``
    and ``rhs`` bordered by them (``6F + nk``, the focal rows last, the depths eliminated from
    them too), and three more: the depth frames' focal couplings ``Ef (K, nk, hw)`` for
    :func:`ba_backsub`, and the weighted squared residual ``r^T W r`` and the number of positive
    weights, float64 scalars, for the focal's marginal deviation.

    Inputs as ``dense_ba`` takes them (``targets``/``weights (E, h, w, 2)``, ``eta`` and
    ``disps_sens (P, h, w)``), plus the depth frame of each edge ``kidx (E,)``, the frame of each
    depth frame ``kx (K,)`` and the window indices of the poses (``F`` where fixed) ``pi, pj
    (E,)``, ``pk (K,)``.  ``keep_rows``: keep every edge's ``E`` rows for :func:`ba_backsub`
    (28.8 KB an edge at 40x30); without, it linearises each depth frame again.  ``reuse``: the
    point of an earlier call, whose rows are overwritten instead of a new buffer (fresh large
    buffers page-fault).  Call only where :func:`use` said yes for ``("ba_schur", disps)``.
    """
    mod = module_for(disps, poses, targets, weights)
    if mod is None or not hasattr(mod, "ba_assemble"):
        raise ExtensionUnavailable("ba_schur: no extension for these tensors")
    if nk and disps.device.type != "cpu":
        raise ExtensionUnavailable("ba_schur: free focals run on the CPU only")
    dtype = disps.dtype
    G, Gij = edge_transforms(poses, ii, jj, dtype)
    Ad = se3.adjoint(Gij.double()).contiguous()
    long = dict(device=disps.device, dtype=torch.long)
    sens = disps.new_empty(0) if disps_sens is None else disps_sens.to(dtype).contiguous()
    args = (
        G, Ad, disps.contiguous(), intrinsics.reshape(-1, 4).to(dtype).contiguous(),
        targets.to(dtype).contiguous(), weights.to(dtype).contiguous(),
        kidx.to(**long).contiguous(), kx.to(**long).contiguous(),
        eta.to(dtype).expand_as(disps).contiguous(), -1.0 if huber is None else float(huber),
        pi.to(**long).contiguous(), pj.to(**long).contiguous(), pk.to(**long).contiguous(),
        int(F))
    # the C++ signature takes the sensor prior between eta and huber
    S, rhs, Q, bz, rows, *focal = mod.ba_assemble(
        *args[:9], sens, float(sensor_weight), *args[9:], bool(depth), int(nk), bool(keep_rows),
        disps.new_empty(0) if reuse is None else reuse.rows)
    point = LinearizationPoint(args, rows)
    if not depth:
        return S, rhs, Ad, None, None, None
    if nk:
        Ef, stats = focal
        return S, rhs, Ad, point, Q, bz, Ef, stats[0], stats[1]
    return S, rhs, Ad, point, Q, bz


def ba_backsub(dx: Tensor, point: LinearizationPoint, Q: Tensor, bz: Tensor,
               Ef: Tensor | None = None, df: Tensor | None = None) -> Tensor:
    """Depth steps ``(K, hw)``: ``C^-1 (bz - E^T dx - Ef^T df)`` for the pose step
    ``dx (F, 6)`` (float64; fixed poses step 0) and, with free focals, their step ``df (nk,)``
    and couplings ``Ef``; ``point``, ``Q``, ``bz`` and ``Ef`` as :func:`ba_assemble` returned
    them."""
    Ad = point.args[1]
    mod = module_for(Ad)
    if mod is None or not hasattr(mod, "ba_backsub"):
        raise ExtensionUnavailable("ba_schur: no extension for these tensors")
    return mod.ba_backsub(*point.args, dx.double().contiguous(), Q.contiguous(), bz.contiguous(),
                          point.rows, Q.new_empty(0) if Ef is None else Ef.contiguous(),
                          dx.new_empty(0, dtype=torch.float64) if df is None
                          else df.double().contiguous())
