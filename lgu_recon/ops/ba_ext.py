"""Compiled twins of the dense BA's inner loops (:mod:`lgu_recon.ops.ba`): the per-edge
linearisation and the Schur-complement system with its depth back-substitution.  Call them only
where :func:`lgu_recon.ops.build.use` said yes; they raise
:class:`~lgu_recon.ops.build.ExtensionUnavailable` otherwise."""

from __future__ import annotations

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


def ba_assemble(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor,
                weights: Tensor, eta: Tensor, disps_sens: Tensor | None, ii: Tensor, jj: Tensor,
                kidx: Tensor, kx: Tensor, pi: Tensor, pj: Tensor, pk: Tensor, F: int,
                huber: float | None, sensor_weight: float, depth: bool,
                reuse: Tensor | None = None, nk: int = 0):
    """One Gauss-Newton system of ``ops.ba.dense_ba`` with the depths eliminated:
    ``(S (6F, 6F), rhs (6F,), Ad (E, 6, 6), Eij (E, 6, hw), Q (K, hw), bz (K, hw))``, float64
    for the first three, where ``S = H - E C^-1 E^T``, ``rhs = v - E C^-1 bz``,
    ``Q = C^-1`` (damping and sensor prior included); without ``depth`` (motion only) just
    ``H`` and ``v`` (the last three None).

    With ``nk`` (1 or 2, CPU only) free log-focals (``ops.ba.calibrating_ba``'s system): ``S``
    and ``rhs`` bordered by them (``6F + nk``, the focal rows last, the depths eliminated from
    them too), and three more: the depth frames' focal couplings ``Ef (K, nk, hw)`` for
    :func:`ba_backsub`, and the weighted squared residual ``r^T W r`` and the number of positive
    weights, float64 scalars, for the focal's marginal deviation.

    Inputs as ``dense_ba`` takes them (``targets``/``weights (E, h, w, 2)``, ``eta`` and
    ``disps_sens (P, h, w)``), plus the depth frame of each edge ``kidx (E,)``, the frame of each
    depth frame ``kx (K,)`` and the window indices of the poses (``F`` where fixed) ``pi, pj
    (E,)``, ``pk (K,)``.  ``reuse``: the ``Eij`` of an earlier call, overwritten instead of a new
    buffer (fresh large buffers page-fault).  Call only where :func:`use` said yes for
    ``("ba_schur", disps)``.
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
    S, rhs, Eij, Q, bz, *focal = mod.ba_assemble(
        G, Ad, disps.contiguous(), intrinsics.reshape(-1, 4).to(dtype).contiguous(),
        targets.to(dtype).contiguous(), weights.to(dtype).contiguous(),
        kidx.to(**long).contiguous(), kx.to(**long).contiguous(),
        eta.to(dtype).expand_as(disps).contiguous(), sens, float(sensor_weight),
        -1.0 if huber is None else float(huber), pi.to(**long).contiguous(),
        pj.to(**long).contiguous(), pk.to(**long).contiguous(), int(F), bool(depth),
        disps.new_empty(0) if reuse is None else reuse, int(nk))
    if not depth:
        return S, rhs, Ad, None, None, None
    if nk:
        Ef, stats = focal
        return S, rhs, Ad, Eij, Q, bz, Ef, stats[0], stats[1]
    return S, rhs, Ad, Eij, Q, bz


def ba_backsub(dx: Tensor, Ad: Tensor, Eij: Tensor, Q: Tensor, bz: Tensor, kidx: Tensor,
               pi: Tensor, pj: Tensor, pk: Tensor, F: int, Ef: Tensor | None = None,
               df: Tensor | None = None) -> Tensor:
    """Depth steps ``(K, hw)``: ``C^-1 (bz - E^T dx - Ef^T df)`` for the pose step
    ``dx (F, 6)`` (float64; fixed poses step 0) and, with free focals, their step ``df (nk,)``
    and couplings ``Ef``; other arguments as :func:`ba_assemble` takes and returns them."""
    mod = module_for(Ad)
    if mod is None or not hasattr(mod, "ba_backsub"):
        raise ExtensionUnavailable("ba_schur: no extension for these tensors")
    long = dict(device=Ad.device, dtype=torch.long)
    return mod.ba_backsub(dx.double().contiguous(), Ad.contiguous(), Eij.contiguous(),
                          Q.contiguous(), bz.contiguous(), kidx.to(**long).contiguous(),
                          pi.to(**long).contiguous(), pj.to(**long).contiguous(),
                          pk.to(**long).contiguous(), int(F),
                          Q.new_empty(0) if Ef is None else Ef.contiguous(),
                          dx.new_empty(0, dtype=torch.float64) if df is None
                          else df.double().contiguous())
