"""Dense bundle adjustment over poses and per-pixel inverse depth (DROID-SLAM's formulation).

Each edge ``(i, j)`` observes, for every pixel of frame ``i`` on the grid, a target position in
frame ``j`` with a confidence per coordinate.  The variables are the poses in the window
``[t0, t1)`` (the others are fixed) and the inverse depth of every source frame.  One
Gauss-Newton step eliminates the depths with the Schur complement (their Hessian is diagonal),
solves the damped pose system by Cholesky, and back-substitutes the depths.

This is the reference implementation in plain vectorised torch (``index_add_``, no loop over
edges or pixels, only over chunks of them).  It never returns NaN: degenerate systems (no
weight, no parallax) leave the variables where they are.

Only ``J_j`` is formed per pixel (``J_i = -J_j Ad(G_ij)`` is applied to the reduced blocks),
the per-edge Hessian and gradient come from one batched product per chunk of edges, and the
Schur complement ``E C^-1 E^T`` from one ``(6m, hw) @ (hw, 6m)`` product per depth frame with
``m`` edges.  Per-pixel tensors are float32 (the input dtype); the pose system is assembled and
solved in float64.

:func:`calibrating_ba` adds a global intrinsics block (one log-focal, or log fx and log fy) to
the same system: it borders the pose system, couples to every depth, and its marginal variance
comes from the solved system.  The compiled CPU twins take it too; on CUDA it runs this
module's torch (the CUDA linearisation keeps the focal fixed).

With sensor depth and ``options.depth_weight``, both add the point-to-plane term between the
depth maps (:mod:`.point_to_plane`; its linearisation compiled on the CPU where built) to the
reduced pose system, in either path, with its focal blocks in :func:`calibrating_ba` (the
focal's marginal deviation keeps the flow's residual variance: the term's residuals are in
metres, not pixels).

Where the C++ ops are built, :func:`dense_ba` runs their twin of one step instead
(``ba_ext.ba_assemble``, then the same solve, then ``ba_ext.ba_backsub``): each depth frame's edges
are linearised, their depth blocks summed and the frame's Gram matrix formed in one pass, with
the edges left in their order; the back-substitution reads the edges' ``E`` rows kept from the
assembly or, above :data:`KEEP_ROWS_MB` of them (a global BA's memory), linearises each frame
again.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch

from ..config.options import BAOptions
from ..geometry import projective, se3
from . import ba_ext, build, point_to_plane, point_to_plane_ext

LOG = logging.getLogger("lgu_recon.ba")

Tensor = torch.Tensor

WEIGHT_SCALE = 1e-3
"""DROID scales the confidences by 1e-3 before the BA, which sets the balance with ``eta``."""

DISP_MIN = 1e-3

KEEP_ROWS_MB = 64
"""The compiled BA keeps every edge's ``E`` rows (``E x 6 x h x w`` floats) from the assembly
for the back-substitution up to this size, and linearises each depth frame again there beyond
it: a local BA's rows are a few MB (100 edges at 40x30: 2.9 MB) and linearising twice cost
KITTI 07's tracking about a fifth of its time (24.0 s against 17.4 s before, while the sparse
stage, untouched, took 15 % longer); the room's 4000-frame global BA would keep 96 MB (3330 edges)."""

MARGINAL_DAMPING = 1e-9
"""Relative damping of the system whose inverse gives the focal's marginal deviation."""


def _solve(S: Tensor, rhs: Tensor, lm: float, ep: float) -> Tensor:
    """Damped Cholesky solve of ``S x = rhs`` in float64; zero where it fails.

    ``S`` may be overwritten (callers pass a temporary).
    """
    U = _damped_cholesky(S, lm, ep)
    if U is None:
        return torch.zeros_like(rhs)
    x = _cholesky_solve(U, rhs.double()[:, None])[:, 0]
    return torch.where(torch.isfinite(x), x, torch.zeros_like(x)).to(rhs.dtype)


def _damped_cholesky(S: Tensor, lm: float, ep: float) -> Tensor | None:
    """Upper Cholesky factor ``U`` (``U^T U``) of the symmetric ``S`` with ``ep + lm * diag``
    added to its diagonal (float64, in ``S``'s memory where that is float64 and contiguous);
    None, with a log line, where it is not positive definite.

    Factored in place as the column-major view ``S^T`` (the same matrix): LAPACK works on
    column-major matrices, and torch copies a row-major one first (one more matrix of the
    system's size, 84 MB at the 555 keyframes of the room's 4000-frame walk)."""
    S = S.double().contiguous()
    diag = torch.diagonal(S)
    diag.add_(ep + lm * diag)
    St = S.mT
    info = torch.empty((), dtype=torch.int32, device=S.device)
    U, info = torch.linalg.cholesky_ex(St, upper=True, out=(St, info))
    if int(info) != 0 or not _all_finite(U):
        LOG.info("BA: the damped pose system of %d unknowns is not positive definite (Cholesky "
                 "failed); the step is skipped", len(S), extra={"event": "ba_solve_failed"})
        return None
    return U


def _cholesky_solve(U: Tensor, B: Tensor) -> Tensor:
    """``X (n, k)`` of ``U^T U X = B`` by two triangular solves, which take the column-major
    factor of :func:`_damped_cholesky` as it is (``torch.cholesky_solve`` copies it)."""
    Y = torch.linalg.solve_triangular(U.mT, B, upper=False)
    return torch.linalg.solve_triangular(U, Y, upper=True)


def _all_finite(x: Tensor, rows: int = 256) -> bool:
    """Whether every element of ``x (n, m)`` is finite, ``rows`` rows at a time: no temporary
    of its size."""
    return all(bool(torch.isfinite(x[r:r + rows]).all()) for r in range(0, len(x), rows))


def dense_ba(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor, weights: Tensor,
             eta: Tensor | float, ii: Tensor, jj: Tensor, t0: int, t1: int,
             options: BAOptions = BAOptions(),
             disps_sens: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Run ``options.iters`` Gauss-Newton steps of dense BA; returns new ``(poses, disps)``.

    Args:
        poses: ``(P, 7)`` world-to-camera poses.
        disps: ``(P, h, w)`` inverse depths.
        intrinsics: ``(4,)`` of the ``(h, w)`` grid.
        targets: ``(E, h, w, 2)`` observed positions in frame ``jj`` of the pixels of ``ii``.
        weights: ``(E, h, w, 2)`` confidences in [0, 1].
        eta: ``(P, h, w)`` depth damping per frame, or a constant.
        ii, jj: ``(E,)`` long edge endpoints.
        t0, t1: poses ``t0 <= k < t1`` are optimised, the others stay fixed.
        disps_sens: ``(P, h, w)`` sensor inverse depth (0 where missing) for the depth prior.
    """
    poses, disps, _, _ = _iterate(poses, disps, intrinsics, targets, weights, eta, ii, jj, t0,
                                  t1, options, disps_sens, 0)
    return poses, disps


@dataclass
class FocalFit:
    """What :func:`calibrating_ba` measured of the focal in its last step."""

    log_std: Tensor  # (n,) marginal standard deviation of each free log-focal (from the
    #                  solved system times the residual variance; pixels taken as independent,
    #                  so a lower bound where the flow's errors are correlated)


def calibrating_ba(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor,
                   weights: Tensor, eta: Tensor | float, ii: Tensor, jj: Tensor, t0: int,
                   t1: int, options: BAOptions = BAOptions(), disps_sens: Tensor | None = None,
                   free: str = "focal") -> tuple[Tensor, Tensor, Tensor, FocalFit]:
    """:func:`dense_ba` with the focal length free as well; returns ``(poses, disps,
    intrinsics (4,), fit)``.  ``free``: a key of :data:`~lgu_recon.geometry.projective.FOCAL_PARAMS`
    (``focal``: fx and fy scaled together; ``fxfy``: each).  The intrinsics must be shared by all
    edges (``(4,)``); poses outside ``[t0, t1)`` stay fixed, and with ``t0 = 0`` the monocular
    gauge is held by the damping alone (fix a pose)."""
    nk = projective.FOCAL_PARAMS[free]
    if intrinsics.numel() != 4:
        raise ValueError("calibrating_ba: the intrinsics must be one (4,) shared by all edges")
    if options.motion_only:
        raise ValueError("calibrating_ba: the focal needs the depths free (motion_only is off)")
    return _iterate(poses, disps, intrinsics, targets, weights, eta, ii, jj, t0, t1, options,
                    disps_sens, nk)


def _iterate(poses, disps, intrinsics, targets, weights, eta, ii, jj, t0, t1, options,
             disps_sens, nk: int) -> tuple[Tensor, Tensor, Tensor, FocalFit | None]:
    """The Gauss-Newton iterations of :func:`dense_ba` (``nk = 0``) and :func:`calibrating_ba`
    (``nk`` free log-focals); inputs as they take them."""
    P, h, w = disps.shape
    poses, disps = poses.clone(), disps.clone()
    intrinsics = intrinsics.clone()
    t0, t1 = max(int(t0), 0), min(int(t1), P)
    F = max(t1 - t0, 0)
    if len(ii) == 0:
        return poses, disps, intrinsics, None
    if not torch.is_tensor(eta):
        eta = torch.full_like(disps, float(eta))
    E = len(ii)
    ii = ii.to(device=disps.device, dtype=torch.long)
    jj = jj.to(device=disps.device, dtype=torch.long)
    surf = _depth_surfaces(disps_sens, intrinsics, ii, jj, options) if F > 0 else None
    if (nk == 0 or disps.device.type == "cpu") and build.use(
            "ba_schur", disps, poses, targets, weights) and (
            options.huber is None or options.huber >= 0):
        return _compiled_ba(poses, disps, intrinsics, targets, weights, eta, ii, jj, t0, F,
                            options, disps_sens, nk, surf)
    graph = _Graph(ii, jj, t0, F, h * w, options.chunk)
    # the observations as planar (E, 2, hw) copies, in graph order
    order = graph.perm if graph.perm is not None else torch.arange(E, device=disps.device)
    targets = targets.reshape(E, h * w, 2).transpose(1, 2).index_select(0, order)
    weights = weights.reshape(E, h * w, 2).transpose(1, 2).index_select(0, order)
    intrinsics = intrinsics.reshape(-1, 4)
    if len(intrinsics) > 1:  # per edge
        intrinsics = intrinsics.index_select(0, order)
    ws = _Workspace(disps.dtype, disps.device)
    fit = None
    for _ in range(options.iters):
        lin = _linearize(poses, disps, intrinsics, targets, weights, graph.ii, graph.jj,
                         options, not options.motion_only, ws, nk)
        geo = None if surf is None else (
            lambda S, v: _add_depth_system(S, v, poses, surf, intrinsics.reshape(4), ii, jj, t0,
                                           F, options, nk))
        if options.motion_only:
            if F > 0:
                H, v = _pose_system(lin, graph)
                S = _dense(H, F)
                if geo is not None:
                    geo(S, v)
                dx = _solve(S, v, options.lm, options.ep).view(F, 6)
                poses[t0:t1] = se3.retr(dx.to(poses.dtype), poses[t0:t1])
            continue
        dx, dz, dk, fit = _schur_step(lin, graph, disps, eta, disps_sens, options, geo)
        if dx is not None:
            poses[t0:t1] = se3.retr(dx.to(poses.dtype), poses[t0:t1])
        if dk is not None:  # (1, 4) like the input
            intrinsics = projective.scale_focal(intrinsics.reshape(4), dk)[None]
            if surf is not None:  # the depth maps are back-projected through the focal
                surf = _depth_surfaces(disps_sens, intrinsics.reshape(4), ii, jj, options)
        kx = graph.kx
        disps[kx] = (disps[kx] + dz).nan_to_num(nan=1.0).clamp(min=DISP_MIN)
    return poses, disps, intrinsics.reshape(-1)[:4] if nk else intrinsics, fit


def _compiled_ba(poses, disps, intrinsics, targets, weights, eta, ii, jj, t0, F, options,
                 disps_sens, nk: int, surf: point_to_plane.Surfaces | None
                 ) -> tuple[Tensor, Tensor, Tensor, FocalFit | None]:
    """The iterations of :func:`_iterate` with the compiled system and back-substitution
    (``ba_ext.ba_assemble``/``ba_backsub``: the function of ``_linearize`` and ``_schur_step``,
    in the edges' own order), plus the point-to-plane term of ``surf`` (None: off) in torch;
    inputs already copied and checked by the caller, returns as :func:`_iterate`."""
    P, h, w = disps.shape
    kx, kidx, pi, pj, pk = _frame_index(ii, jj, t0, F)
    depth = not options.motion_only
    # the extension's layouts and dtype, once for all iterations
    dtype = disps.dtype
    targets, weights, eta = (t.to(dtype).contiguous() for t in (targets, weights, eta))
    k_in = intrinsics
    intrinsics = intrinsics.reshape(-1, 4).to(dtype).contiguous()
    keep = len(ii) * 6 * h * w * disps.element_size() <= KEEP_ROWS_MB * 2**20
    fit, Ef, df, last = None, None, None, None
    for _ in range(options.iters):
        S, rhs, Ad, point, Q, bz, *focal = ba_ext.ba_assemble(
            poses, disps, intrinsics, targets, weights, eta, disps_sens, ii, jj, kidx, kx, pi,
            pj, pk, F, options.huber, options.sensor_weight, depth, nk=nk, keep_rows=keep,
            reuse=last)
        if surf is not None:  # added in place: no second matrix of the system's size
            _add_depth_system(S, rhs, poses, surf, intrinsics.reshape(4), ii, jj, t0, F, options,
                              nk)
        if nk:
            Ef, chi2, nobs = focal
            x, fit = _solve_bordered(S, rhs, float(chi2), float(nobs), options, nk)
            dx, df = x[:6 * F].view(F, 6), x[6 * F:]
        elif F > 0:
            dx = _solve(S, rhs, options.lm, options.ep).view(F, 6)
        else:
            dx = S.new_zeros(0, 6)
        S = rhs = None  # solved: the next assembly must not hold two pose systems
        if depth:  # at the linearisation point: before the poses, focal and depths move
            dz = ba_ext.ba_backsub(dx, point, Q, bz, Ef, df).view(-1, h, w)
            last = point if keep else None  # its rows, overwritten by the next assembly
            disps[kx] = (disps[kx] + dz).nan_to_num(nan=1.0).clamp(min=DISP_MIN)
        if F > 0:
            poses[t0:t0 + F] = se3.retr(dx.to(poses.dtype), poses[t0:t0 + F])
        if nk:
            intrinsics = projective.scale_focal(intrinsics.reshape(4), df)[None]
            if surf is not None:  # the depth maps are back-projected through the focal
                surf = _depth_surfaces(disps_sens, intrinsics.reshape(4), ii, jj, options)
    return poses, disps, (intrinsics.reshape(4).to(k_in.dtype) if nk else k_in), fit


def _frame_index(ii: Tensor, jj: Tensor, t0: int, F: int) -> tuple[Tensor, ...]:
    """The depth frames of edges ``ii -> jj``: ``kx (K,)`` the frames with outgoing edges,
    ``kidx (E,)`` each edge's index into ``kx``, and the window indices (``F`` where fixed) of
    each edge's source and target ``pi, pj (E,)`` and of each depth frame ``pk (K,)``."""
    kx, kidx = torch.unique(ii, return_inverse=True)
    return kx, kidx, _free_index(ii - t0, F), _free_index(jj - t0, F), _free_index(kx - t0, F)


class _Workspace:
    """Buffers reused over the iterations of one call (fresh large allocations page-fault)."""

    def __init__(self, dtype, device):
        self.dtype, self.device, self.bufs = dtype, device, {}

    def get(self, name: str, *shape: int) -> Tensor:
        buf = self.bufs.get(name)
        if buf is None or buf.shape != shape:
            buf = self.bufs[name] = torch.empty(shape, dtype=self.dtype, device=self.device)
        return buf


class _Graph:
    """Index structure of the edges (fixed over the iterations of one :func:`dense_ba` call).

    The edges are reordered (``perm``, None when already in order) so that the edges leaving
    one depth frame are contiguous and the frames are sorted by their number of edges ``m``:
    the coupling blocks of all frames with the same ``m`` are then one ``(n, 6m, hw)`` view.
    Poses are addressed by their window index ``p - t0``; fixed poses map to ``F``, a dump
    slot that is dropped, so that no boolean-mask copies are needed.
    """

    def __init__(self, ii: Tensor, jj: Tensor, t0: int, F: int, hw: int, chunk: int):
        dev = ii.device
        self.F = F
        kx, kidx, pi, pj, pk = _frame_index(ii, jj, t0, F)
        K = len(kx)
        counts = torch.bincount(kidx, minlength=K)
        # frames by (edge count, frame), edges by frame (stable)
        frame_order = torch.argsort(counts * K + torch.arange(K, device=dev))
        rank = torch.empty_like(frame_order)
        rank[frame_order] = torch.arange(K, device=dev)
        perm = torch.argsort(rank[kidx], stable=True)
        if torch.equal(perm, torch.arange(len(ii), device=dev)):
            self.perm = None
        else:
            self.perm = perm
            ii, jj, kidx, pi, pj = ii[perm], jj[perm], kidx[perm], pi[perm], pj[perm]
        self.ii, self.jj, self.kx, self.kidx, self.K = ii, jj, kx, kidx, K
        self.pi, self.pj, self.pk = pi, pj, pk
        self.h_idx, self.g_idx = _pose_index(pi, pj, F)
        fj = pj < F
        # Schur groups: runs of frames (in frame_order) with the same edge count m, skipping
        # frames whose pose and targets are all fixed; chunked to ``chunk`` elements
        counts_sorted = counts[frame_order]
        edge_start = torch.cumsum(counts_sorted, 0) - counts_sorted
        needed = torch.zeros(K, dtype=torch.bool, device=dev)
        needed[kidx[fj]] = True
        needed |= pk < F
        needed = needed[frame_order]
        self.groups = []
        cs, es, nd = counts_sorted.tolist(), edge_start.tolist(), needed.tolist()
        a = 0
        while a < K:
            m, b = cs[a], a
            while b < K and cs[b] == m:
                b += 1
            step = max(1, chunk // (m * 6 * hw))
            r = a
            while r < b:  # runs of needed frames, at most ``step`` long
                if not nd[r]:
                    r += 1
                    continue
                q = r
                while q < b and nd[q] and q - r < step:
                    q += 1
                fr = frame_order[r:q]
                e0, e1 = es[r], es[q - 1] + m
                blk_e = torch.arange(e0, e1, device=dev).view(q - r, m)
                self.groups.append((m, fr, e0, e1, blk_e))
                r = q
            a = b


def _free_index(p: Tensor, F: int) -> Tensor:
    """Window index of a pose, or ``F`` (the dump slot) where the pose is fixed."""
    return torch.where((p >= 0) & (p < F), p, torch.full_like(p, F))


@dataclass
class _Linearization:
    """Per-edge normal-equation pieces of one Gauss-Newton step."""

    Ad: Tensor  # (E, 6, 6) Ad(G_ij) in float64: J_i = -J_j Ad(G_ij)
    Hjj: Tensor  # (E, 6, 6) float64, sum over pixels of J_j^T W J_j
    gj: Tensor  # (E, 6) float64, J_j^T W r
    Eij: Tensor | None = None  # (E, 6, hw) per pixel J_j^T W J_z (pose j - depth i coupling)
    Cz: Tensor | None = None  # (E, hw) per pixel J_z^T W J_z
    bz: Tensor | None = None  # (E, hw) per pixel J_z^T W r
    # with n free log-focals (J_f: d uv / d log f): float64 sums over pixels, and per pixel
    Hjf: Tensor | None = None  # (E, 6, n) J_j^T W J_f
    Hff: Tensor | None = None  # (E, n, n) J_f^T W J_f
    gf: Tensor | None = None  # (E, n) J_f^T W r
    Ef: Tensor | None = None  # (E, n, hw) per pixel J_f^T W J_z
    chi2: Tensor | None = None  # (E,) r^T W r
    nobs: Tensor | None = None  # (E,) residual coordinates with a positive weight


# elements of the (ec, 7, 2, hw) Jacobian block of one linearisation chunk of ec edges: small
# enough to stay in cache, large enough to amortise the per-op overhead
_LIN_CHUNK_ELEMS = 1 << 20


def _linearize(poses, disps, intrinsics, targets, weights, ii, jj, options,
               depth: bool, ws: _Workspace, nk: int = 0) -> _Linearization:
    """Residuals, weights and Jacobians per edge, reduced to the normal-equation pieces.

    ``targets``/``weights`` are planar ``(E, 2, hw)``, ``intrinsics`` ``(1 or E, 4)``.  The
    residual ``r = target - coords`` and weight ``W = 1e-3 * weights * valid`` are zeroed where
    either is non-finite, and scaled by the Huber factor when ``options.huber`` is set.  Only
    ``J_j`` is formed: ``J_i = -J_j Ad(G_ij)`` is applied to the reduced blocks instead.
    ``depth``: also the per-pixel depth pieces; ``nk``: also those of ``nk`` free log-focals
    (rows ``6 .. 6 + nk`` of the Jacobian block, after ``J_j``).  Edges are processed in chunks
    that fit in cache, into buffers of ``ws``.  The compiled twin (csrc/) runs instead when it is
    built (with free focals: the CPU one only).
    """
    if (nk == 0 or disps.device.type == "cpu") and build.use(
            "ba_linearize", disps, poses, targets, weights) and (
            options.huber is None or options.huber >= 0):
        return _Linearization(*ba_ext.ba_linearize(poses, disps, intrinsics, targets, weights,
                                                 ii, jj, options.huber, depth, nk))
    P, h, w = disps.shape
    hw = h * w
    E = len(ii)
    dtype, dev = disps.dtype, disps.device
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))  # (E, 7)
    R = se3.quat_to_matrix(Gij[:, 3:])
    rays = projective.planar_rays(intrinsics, h, w, dtype=dtype, device=dev)
    per_edge_k = len(intrinsics) > 1
    nr = 7 + nk  # rows of the Jacobian block: J_j (6), J_f (nk), r
    H7 = torch.empty(E, nr, nr, dtype=dtype, device=dev)
    if depth:
        Eij, Cz, bz = ws.get("Eij", E, 6, hw), ws.get("Cz", E, hw), ws.get("bz", E, hw)
        Ef = ws.get("Ef", E, nk, hw) if nk else None
    nobs = torch.empty(E, dtype=dtype, device=dev) if nk else None
    ec = min(E, max(1, _LIN_CHUNK_ELEMS // (2 * nr * hw)))
    JR = ws.get("JR", ec, nr, 2, hw)  # rows J_j (6), J_f (nk) and r
    Jz, Wt = ws.get("Jz", ec, 2, hw), ws.get("Wt", ec, 2, hw)
    for s in range(0, E, ec):
        e = min(s + ec, E)
        n = e - s
        k = intrinsics[s:e] if per_edge_k else intrinsics
        pl = projective.reproject_planar(Gij[s:e], R[s:e], disps[ii[s:e]].reshape(n, hw),
                                          rays[s:e] if per_edge_k else rays, k)
        J, jz = JR[:n], Jz[:n]
        res = torch.sub(targets[s:e], pl.uv, out=J[:, nr - 1])
        wts = torch.mul(weights[s:e], pl.valid.mul_(WEIGHT_SCALE)[:, None], out=Wt[:n])
        if not math.isfinite(float(res.sum() + wts.sum())):  # a sum is finite iff all are
            bad = ~(torch.isfinite(res).all(1, keepdim=True)
                    & torch.isfinite(wts).all(1, keepdim=True))
            res.masked_fill_(bad, 0.0)
            wts.masked_fill_(bad, 0.0)
        if options.huber is not None:
            norm = torch.hypot(res[:, 0], res[:, 1])[:, None]  # a strided 2-element norm is slow
            if options.huber > 1e-12:  # huber / max(norm, huber): huber / norm or exactly 1
                wts.mul_(options.huber / norm.clamp_(min=options.huber))
            else:
                wts.mul_(torch.where(norm > options.huber,
                                     options.huber / norm.clamp(min=1e-12), torch.ones_like(norm)))
        if nk:
            nobs[s:e] = (wts > 0).sum((1, 2))
        Jf = J.view(n, nr, 2 * hw)
        if float(wts.min()) >= 0.0:
            # fold W^1/2 into J and r (via fx/Z, fy/Z, which every entry of J_j and J_z has as
            # a factor): H = J~ J~^T, E = J~ J~z, C = J~z^2, b = J~z r~
            sw = wts.sqrt_()
            pl = replace(pl, fxa=pl.fxa * sw[:, 0], fya=pl.fya * sw[:, 1])
            res.mul_(sw)
            _jacobians(pl, J, jz, nk, R[s:e], rays[s:e] if per_edge_k else rays)
            torch.bmm(Jf, Jf.transpose(1, 2), out=H7[s:e])
            wjz = jz
        else:  # negative weights: explicit W
            _jacobians(pl, J, jz, nk, R[s:e], rays[s:e] if per_edge_k else rays)
            WJ = ws.get("WJ", ec, nr, 2 * hw)[:n]
            torch.bmm(torch.mul(Jf, wts.view(n, 1, 2 * hw), out=WJ), Jf.transpose(1, 2),
                      out=H7[s:e])
            wjz = wts.mul_(jz)  # W J_z
        if depth:
            torch.mul(J[:, :6, 0], wjz[:, None, 0], out=Eij[s:e])
            Eij[s:e].addcmul_(J[:, :6, 1], wjz[:, None, 1])
            torch.sum(wjz * jz, 1, out=Cz[s:e])
            torch.sum(wjz * res, 1, out=bz[s:e])
            if nk:
                torch.mul(J[:, 6:6 + nk, 0], wjz[:, None, 0], out=Ef[s:e])
                Ef[s:e].addcmul_(J[:, 6:6 + nk, 1], wjz[:, None, 1])
    H7 = H7.double()
    lin = _Linearization(se3.adjoint(Gij.double()), H7[:, :6, :6], H7[:, :6, -1])
    if depth:
        lin.Eij, lin.Cz, lin.bz = Eij, Cz, bz
    if nk:
        lin.Hjf, lin.Hff, lin.gf = H7[:, :6, 6:6 + nk], H7[:, 6:6 + nk, 6:6 + nk], H7[:, 6:6 + nk, -1]
        lin.chi2, lin.nobs = H7[:, -1, -1], nobs.double()
        lin.Ef = Ef if depth else None
    return lin


def _jacobians(pl, J: Tensor, jz: Tensor, nk: int, R: Tensor, rays: Tensor) -> None:
    """The rows ``J_j`` (0..5) and ``J_f`` (6..6+nk) of ``J (n, 7 + nk, 2, hw)`` and ``J_z``."""
    projective.jacobians_planar(pl, J, jz)
    if nk:
        projective.focal_jacobians_planar(pl, R, rays, J[:, 6:6 + nk])


def _pose_system(lin: _Linearization, graph: _Graph) -> tuple[Tensor, Tensor]:
    """Pose Hessian as ``(F*F + 1, 6, 6)`` blocks (the last one the dump) and gradient
    ``(6F,)``, in float64 (depth not eliminated); see :func:`_dense` and :func:`_pose_blocks`."""
    return _pose_blocks(lin.Ad, lin.Hjj, lin.gj, graph.h_idx, graph.g_idx, graph.F)


def _pose_index(pi: Tensor, pj: Tensor, F: int) -> tuple[Tensor, Tensor]:
    """Where the blocks ``[H_ii, H_ij, H_ji, H_jj]`` of edges with window indices ``pi -> pj``
    (``F`` = fixed) go among ``F*F + 1`` blocks (``(4E,)``, the last block the dump), and their
    gradients ``[g_i, g_j]`` among ``F + 1`` (``(2E,)``)."""
    fi, fj = pi < F, pj < F
    dump = F * F
    h_idx = torch.cat([torch.where(fi, pi * F + pi, dump),
                       torch.where(fi & fj, pi * F + pj, dump),
                       torch.where(fi & fj, pj * F + pi, dump),
                       torch.where(fj, pj * F + pj, dump)])
    return h_idx, torch.cat([pi, pj])


def _edge_blocks(Ad: Tensor, Hjj: Tensor, gj: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Each edge's blocks of its source pose from the per-edge pieces ``Ad, Hjj (E, 6, 6)``,
    ``gj (E, 6)`` (float64): ``(H_ii, H_ij, g_i)``.  With ``J_i = -J_j A`` (``A = Ad(G_ij)``):
    ``H_ii = A^T H_jj A``, ``H_ij = -A^T H_jj`` (``H_ji = H_ij^T``), ``g_i = -A^T g_j``."""
    AT = Ad.transpose(1, 2)
    Hij = -(AT @ Hjj)
    return -(Hij @ Ad), Hij, -(AT @ gj[..., None])[..., 0]


def _pose_blocks(Ad: Tensor, Hjj: Tensor, gj: Tensor, h_idx: Tensor, g_idx: Tensor,
                 F: int) -> tuple[Tensor, Tensor]:
    """The pose system of per-edge pieces ``Ad, Hjj (E, 6, 6)``, ``gj (E, 6)`` (float64), placed
    by :func:`_pose_index`: ``(F*F + 1, 6, 6)`` blocks and ``(6F,)`` (the blocks of
    :func:`_edge_blocks`; those of fixed poses go to the dump slot)."""
    Hii, Hij, gi = _edge_blocks(Ad, Hjj, gj)
    blocks = torch.cat([Hii, Hij, Hij.transpose(1, 2), Hjj])
    H = torch.zeros(F * F + 1, 6, 6, dtype=torch.float64, device=Hjj.device)
    H.index_add_(0, h_idx, blocks)
    v = torch.zeros(F + 1, 6, dtype=torch.float64, device=Hjj.device)
    v.index_add_(0, g_idx, torch.cat([gi, gj]))
    return H, v[:-1].reshape(-1)


def _add_pose_matrix(S: Tensor, v: Tensor, Ad: Tensor, Hjj: Tensor, gj: Tensor, pi: Tensor,
                     pj: Tensor, F: int) -> None:
    """Add the pose system of :func:`_pose_blocks` into the first ``6F`` rows and columns of the
    dense ``S (n, n)`` and ``v (n,)`` in place (float64, ``n >= 6F``), for edges with window
    indices ``pi -> pj`` (``F``: fixed): each edge's blocks are added where they go, without
    :func:`_pose_blocks`' ``F*F`` blocks, their rearranged copy or a matrix of its own (each one
    more matrix of the system's size: 88 MB at 555 keyframes)."""
    Hii, Hij, gi = _edge_blocks(Ad, Hjj, gj)
    S4 = S[:6 * F, :6 * F].unflatten(0, (F, 6)).unflatten(2, (F, 6))  # a view: (F, 6, F, 6)
    r = torch.arange(6, device=Hjj.device)
    fi, fj = pi < F, pj < F
    for a, b, blocks, keep in ((pi, pi, Hii, fi), (pi, pj, Hij, fi & fj),
                               (pj, pi, Hij.transpose(1, 2), fi & fj), (pj, pj, Hjj, fj)):
        a, b = a[keep][:, None, None], b[keep][:, None, None]
        S4.index_put_((a, r[:, None], b, r[None, :]), blocks[keep], accumulate=True)
    g = torch.zeros(F + 1, 6, dtype=torch.float64, device=Hjj.device)
    g.index_add_(0, torch.cat([pi, pj]), torch.cat([gi, gj]))
    v[:6 * F] += g[:-1].reshape(-1)


def _depth_surfaces(disps_sens: Tensor | None, intrinsics: Tensor, ii: Tensor, jj: Tensor,
                    options: BAOptions) -> point_to_plane.Surfaces | None:
    """The sensor surfaces of the edges' frames for the point-to-plane term, or None where it is
    off: no weight, no sensor depth, or intrinsics per edge."""
    if options.depth_weight <= 0 or disps_sens is None or intrinsics.numel() != 4:
        return None
    return point_to_plane.surfaces(disps_sens, intrinsics, options.sensor,
                                   torch.unique(torch.cat([ii, jj])))


_DEPTH_CHUNK_PAIRS = 1 << 18
"""Pixel pairs of the point-to-plane term linearised at once (its taps: 96 bytes a pair)."""


def _add_depth_system(S: Tensor, v: Tensor, poses: Tensor, surf: point_to_plane.Surfaces,
                      intrinsics: Tensor, ii: Tensor, jj: Tensor, t0: int, F: int,
                      options: BAOptions, nk: int = 0) -> None:
    """Add the point-to-plane term's pose system into ``S (6F + nk, 6F + nk)`` and ``v (6F +
    nk,)`` (float64, in place) for the edges ``ii -> jj`` with the window ``[t0, t0 + F)`` free
    and ``nk`` free log-focals bordering it as in :func:`_focal_border`; linearised in chunks of
    edges with at most :data:`_DEPTH_CHUNK_PAIRS` pixel pairs (a global BA has thousands of
    edges)."""
    step = max(1, _DEPTH_CHUNK_PAIRS // surf.sample.shape[2])
    parts = [point_to_plane_ext.linearize(poses, surf, intrinsics, ii[s:s + step], jj[s:s + step],
                                          options.depth_weight * WEIGHT_SCALE, options.depth_gate,
                                          nk)
             for s in range(0, len(ii), step)]
    Ad = torch.cat([p.Ad for p in parts])
    pi, pj = _free_index(ii - t0, F), _free_index(jj - t0, F)
    _add_pose_matrix(S, v, Ad, torch.cat([p.Hjj for p in parts]), torch.cat([p.gj for p in parts]),
                     pi, pj, F)
    if nk:
        _add_border(S, v, torch.cat([p.Hjf for p in parts]), Ad, pi, pj,
                    torch.cat([p.Hff for p in parts]).sum(0), torch.cat([p.gf for p in parts]).sum(0))


def _border(Bj: Tensor, A: Tensor, pi: Tensor, pj: Tensor, F: int) -> Tensor:
    """The focal-pose rows ``(6F, n)`` of ``n`` focals: the blocks ``Bj (E, 6, n)`` of each
    edge's pose ``pj`` and ``-A^T Bj`` of its pose ``pi`` (window indices, ``F``: fixed)."""
    Spf = torch.zeros(F + 1, 6, Bj.shape[2], dtype=torch.float64, device=Bj.device)
    Spf.index_add_(0, torch.cat([pj, pi]), torch.cat([Bj, -(A.transpose(1, 2) @ Bj)]))
    return Spf[:-1].reshape(6 * F, Bj.shape[2])


def _bordered(S: Tensor, rhs: Tensor, Bj: Tensor, A: Tensor, pi: Tensor, pj: Tensor, Sff: Tensor,
              rf: Tensor) -> tuple[Tensor, Tensor]:
    """The pose system ``S (6F, 6F)``, ``rhs (6F,)`` bordered by ``n`` focals: ``(6F + n,
    6F + n)``, ``(6F + n,)`` with the focal-pose rows of :func:`_border`, the focal block
    ``Sff (n, n)`` and gradient ``rf (n,)``."""
    Spf = _border(Bj, A, pi, pj, S.shape[0] // 6)
    return torch.cat([torch.cat([S, Spf], 1), torch.cat([Spf.T, Sff], 1)]), torch.cat([rhs, rf])


def _add_border(S: Tensor, rhs: Tensor, Bj: Tensor, A: Tensor, pi: Tensor, pj: Tensor,
                Sff: Tensor, rf: Tensor) -> None:
    """Add the border of :func:`_bordered` into the already bordered ``S (6F + n, 6F + n)`` and
    ``rhs (6F + n,)`` in place."""
    n = Bj.shape[2]
    F = (S.shape[0] - n) // 6
    Spf = _border(Bj, A, pi, pj, F)
    S[:6 * F, 6 * F:] += Spf
    S[6 * F:, :6 * F] += Spf.T
    S[6 * F:, 6 * F:] += Sff
    rhs[6 * F:] += rf


def _dense(blocks: Tensor, F: int) -> Tensor:
    """``(F*F + 1, 6, 6)`` blocks (row-major pose pairs, then the dump) -> ``(6F, 6F)``."""
    return blocks[:-1].view(F, F, 6, 6).permute(0, 2, 1, 3).reshape(6 * F, 6 * F)


def _schur_step(lin: _Linearization, graph: _Graph, disps, eta, disps_sens, options,
                geo: Callable[[Tensor, Tensor], None] | None = None
                ) -> tuple[Tensor | None, Tensor, Tensor | None, FocalFit | None]:
    """One Schur-complement step; returns ``(dx (F, 6) or None, dz (K, h, w), df (n,) or None,
    fit or None)``, the last two with ``n`` free log-focals (``lin.Hff`` set).  ``geo(S, rhs)``
    adds a term without depths to the reduced system ``(6F + n, 6F + n)``, ``(6F + n,)`` in
    place (the point-to-plane one, :func:`_add_depth_system`).

    The pose-depth coupling of edge ``e = (k -> j)`` is ``E_e = J_j^T W J_z`` for pose ``j``
    and ``-A_e^T E_e`` for pose ``k`` (``A_e = Ad(G_kj)``).  For each depth frame ``k`` the
    Gram matrix ``G[e, f] = E_e C_k^-1 E_f^T`` of its ``m`` edges is one ``(6m, hw) @ (hw, 6m)``
    product (frames of equal ``m`` batched); the blocks of pose ``k`` follow from it by 6x6
    products with ``A``.  Free focals border the pose system (:func:`_focal_border`).
    """
    P, h, w = disps.shape
    hw = h * w
    dtype, dev = disps.dtype, disps.device
    F, K, kx, kidx = graph.F, graph.K, graph.kx, graph.kidx
    # depth blocks: C (diagonal) and gradient bz, per source frame
    C = torch.zeros(K, hw, dtype=dtype, device=dev).index_add_(0, kidx, lin.Cz)
    bz = torch.zeros(K, hw, dtype=dtype, device=dev).index_add_(0, kidx, lin.bz)
    C = C.add_(eta[kx].reshape(K, hw)).add_(1e-7)
    if disps_sens is not None:
        sens = disps_sens[kx].reshape(K, hw)
        has = (sens > 0).to(dtype)
        C = C + options.sensor_weight * has
        bz = bz - options.sensor_weight * has * (disps[kx].reshape(K, hw) - sens)
    Q = 1.0 / C
    nk = 0 if lin.Hff is None else lin.Hff.shape[1]
    if F == 0 and nk == 0:
        return None, (Q * bz).view(K, h, w), None, None
    S, v = _pose_system(lin, graph)  # S = H - E C^-1 E^T, accumulated in place
    Eij, A = lin.Eij, lin.Ad
    AT = A.transpose(1, 2)
    pj, pk = graph.pj, graph.pk
    # with C > 0 (the usual case) E is scaled in place by C^-1/2, so that E C^-1 E^T = E E^T
    # (lin.Eij is consumed)
    scaled = float(C.min()) > 0.0
    if scaled:
        sq = Q.sqrt()
        Eij.mul_(sq.index_select(0, kidx)[:, None])
        Qb = sq * bz
    else:
        Qb = Q * bz
    if nk:
        EfK = torch.zeros(K, nk, hw, dtype=dtype, device=dev).index_add_(0, kidx, lin.Ef)
        if scaled:  # both sides of E C^-1 Ef^T scaled by C^-1/2, as Eij
            EfK.mul_(sq[:, None])
            QEf = EfK
        else:
            QEf = EfK * Q[:, None]

    for m, fr, e0, e1, blk_e in graph.groups:
        n = len(fr)
        Ek = Eij[e0:e1].view(n, m * 6, hw)
        G = torch.bmm(Ek if scaled else Ek * Q[fr][:, None], Ek.transpose(1, 2))
        G = G.view(n, m, 6, m, 6).transpose(2, 3).double()  # (n, m, m, 6, 6): G[e, f]
        T = torch.einsum("neab,nefbc->nfac", AT[blk_e], G)  # sum_e A_e^T G[e, f]
        Skk = torch.einsum("nfab,nfbc->nac", T, A[blk_e])  # sum_ef A_e^T G[e, f] A_f
        pjg, pkg = pj[blk_e], pk[fr]  # (n, m), (n,)
        ok_j, ok_k = pjg < F, (pkg < F)[:, None]
        dump = F * F
        jj_idx = torch.where(ok_j[:, :, None] & ok_j[:, None, :],
                             pjg[:, :, None] * F + pjg[:, None, :], dump)
        kj = torch.where(ok_k & ok_j, pkg[:, None] * F + pjg, dump)
        jk = torch.where(ok_k & ok_j, pjg * F + pkg[:, None], dump)
        kk = torch.where(ok_k[:, 0], pkg * F + pkg, dump)
        S.index_add_(0, torch.cat([jj_idx.reshape(-1), kj.reshape(-1), jk.reshape(-1), kk]),
                     torch.cat([G.reshape(-1, 6, 6), -T.reshape(-1, 6, 6),
                                -T.transpose(-1, -2).reshape(-1, 6, 6), Skk]), alpha=-1)
    S = _dense(S, F)

    # rhs = v - E C^-1 bz: u_e = E_e C^-1 bz for pose j, -A_e^T u_e for pose k
    ue = torch.bmm(Eij, Qb.index_select(0, kidx)[:, :, None])[..., 0].double()  # (E, 6)
    u = torch.zeros(F + 1, 6, dtype=torch.float64, device=dev)
    u.index_add_(0, torch.cat([pj, graph.pi]), torch.cat([ue, -(AT @ ue[..., None])[..., 0]]))
    rhs = v - u[:-1].reshape(-1)
    fit = df = None
    if nk:
        S, rhs = _focal_border(lin, graph, S, rhs, Eij, EfK, QEf, Qb)
    if geo is not None:  # bordered too where the focal is free
        geo(S, rhs)
    if nk:
        x, fit = _solve_bordered(S, rhs, float(lin.chi2.sum()), float(lin.nobs.sum()), options,
                                 nk)
        dx, df = x[:6 * F].view(F, 6), x[6 * F:]
    else:
        dx = _solve(S, rhs, options.lm, options.ep).view(F, 6)

    # back-substitution: dz = C^-1 (bz - E^T dx), E^T dx = sum_e E_e^T (dx_j - A_e dx_k);
    # fixed poses have a zero step
    dxe = torch.cat([dx, dx.new_zeros(1, 6)])
    y = (dxe[pj] - (A @ dxe[graph.pi][..., None])[..., 0]).to(dtype)  # (E, 6)
    Edx = torch.bmm(y[:, None], Eij)[:, 0]  # (E, hw)
    EdxK = torch.zeros(K, hw, dtype=dtype, device=dev).index_add_(0, kidx, Edx)
    if nk:  # + Ef^T df (Ef scaled as Eij)
        EdxK.add_(torch.einsum("kah,a->kh", EfK, df.to(dtype)))
    dz = sq * (Qb - EdxK) if scaled else Q * (bz - EdxK)
    return (dx if F else None), dz.view(K, h, w), df, fit


def _focal_border(lin: _Linearization, graph: _Graph, S: Tensor, rhs: Tensor, Eij: Tensor,
                  EfK: Tensor, QEf: Tensor, Qb: Tensor) -> tuple[Tensor, Tensor]:
    """The pose system ``S (6F, 6F)``, ``rhs (6F,)`` bordered by ``n`` free log-focals, the
    depths eliminated: ``(6F + n, 6F + n)`` and ``(6F + n,)``.

    Focal-pose blocks ``H_jf`` for pose ``j`` and ``-A^T H_jf`` for pose ``i`` of each edge, minus
    ``E_e C^-1 Ef_k^T`` (pose ``i``: ``-A^T`` of it); the focal block ``sum H_ff - Ef C^-1 Ef^T``
    and gradient ``sum g_f - Ef C^-1 bz`` over the depth frames ``k``.  ``Eij``, ``Qb`` as
    :func:`_schur_step` scaled them; ``EfK (K, n, hw)`` the depth frames' focal couplings
    (scaled like ``Eij``), ``QEf`` the same times ``C^-1`` where they are not scaled.
    """
    X = torch.bmm(Eij, QEf.index_select(0, graph.kidx).transpose(1, 2)).double()  # (E, 6, n)
    Sff = lin.Hff.sum(0) - torch.einsum("kah,kbh->ab", QEf, EfK).double()
    rf = lin.gf.sum(0) - torch.einsum("kah,kh->a", EfK, Qb).double()
    return _bordered(S, rhs, lin.Hjf - X, lin.Ad, graph.pi, graph.pj, Sff, rf)


def _solve_bordered(S: Tensor, rhs: Tensor, chi2: float, nobs: float, options,
                    n: int) -> tuple[Tensor, FocalFit]:
    """The damped step of the bordered system, and the focal's marginal standard deviation
    ``sqrt(sigma^2 [S^-1]_ff)``, ``sigma^2 = chi2 / (nobs - unknowns)`` the weighted squared
    residual per observation (``chi2 = r^T W r`` over the ``nobs`` positively weighted residual
    coordinates; the weights' scale cancels).  The marginal is taken of ``S`` damped by
    :data:`MARGINAL_DAMPING` of its mean diagonal only: enough to bound the gauge directions (the
    monocular scale, which the focal does not move along), too little to hide a focal that the
    motion does not observe (pure translation), whose deviation then comes out large."""
    sigma2 = chi2 / max(nobs - len(rhs), 1.0)
    x = _solve(S.clone(), rhs, options.lm, options.ep)
    U = _damped_cholesky(S, 0.0, MARGINAL_DAMPING * float(torch.diagonal(S).mean()))
    if U is None:
        return x, FocalFit(torch.full((n,), float("inf"), dtype=torch.float64, device=S.device))
    unit = torch.zeros(len(rhs), n, dtype=torch.float64, device=S.device)
    unit[-n:] = torch.eye(n, dtype=torch.float64, device=S.device)
    var = torch.diagonal(_cholesky_solve(U, unit)[-n:]).clamp(min=0)
    return x, FocalFit((sigma2 * var).sqrt())
