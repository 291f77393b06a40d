"""Trajectory accuracy metrics: association, Umeyama alignment, ATE and RPE.

Definitions (positions in metres, rotations in degrees):

* **ATE** (absolute trajectory error): after aligning the estimate to the reference, the per-frame
  error is ``|p_est_aligned[k] - p_ref[k]|``; its RMSE/mean/median/max/std are reported.
* **RPE** (relative pose error) between frames ``i`` and ``j``: with camera-to-world matrices
  ``P`` (estimate) and ``Q`` (reference), ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``; the translational
  error is ``|trans(E)|`` and the rotational error is the angle of ``rot(E)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.spatial.transform import Rotation

from lgu_recon.errors import InputError
from lgu_recon.io.trajectory import Trajectory

ALIGNMENTS = ("sim3", "se3", "none")


def _nearest_sorted(queries: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Index into ascending ``values`` (M,) of the value nearest to each query (K,).

    Ties go to the lower index, so that every caller breaks them the same way.
    """
    right = np.searchsorted(values, queries, side="left")
    left = np.searchsorted(values, values[np.maximum(right - 1, 0)], side="left")
    right_c = np.minimum(right, len(values) - 1)
    d_left = np.where(right > 0, queries - values[left], np.inf)
    d_right = np.where(right < len(values), values[right_c] - queries, np.inf)
    return np.where(d_left <= d_right, left, right_c)


def associate(
    t_est: np.ndarray, t_ref: np.ndarray, max_diff: float = 0.02, offset: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Match estimate timestamps to reference timestamps, one to one.

    Pairs ``(i, j)`` with ``|t_est[i] + offset - t_ref[j]| <= max_diff`` are matched greedily
    closest-first: the result is what sorting all such pairs by time difference and taking each
    pair whose two frames are still free would give.  It is computed by repeatedly matching
    mutual nearest neighbours, without building the pair list.  Inputs need not be sorted.

    Args:
        t_est: ``(N,)`` estimate timestamps in seconds.
        t_ref: ``(M,)`` reference timestamps in seconds.
        max_diff: largest accepted time difference in seconds.
        offset: seconds added to ``t_est`` before matching, so that ``t_est + offset`` is on the
            reference clock.

    Returns:
        ``(idx_est, idx_ref)``: ``(K,)`` integer indices into the inputs, ordered by estimate time.
    """
    t_est = np.asarray(t_est, dtype=np.float64).reshape(-1) + offset
    t_ref = np.asarray(t_ref, dtype=np.float64).reshape(-1)
    if not (np.all(np.isfinite(t_est)) and np.all(np.isfinite(t_ref))):
        raise ValueError("timestamps must be finite")
    if not max_diff >= 0:
        raise ValueError(f"max_diff must be >= 0, got {max_diff}")
    order_e = np.argsort(t_est, kind="stable")
    order_r = np.argsort(t_ref, kind="stable")
    e, r = t_est[order_e], t_ref[order_r]
    free_e, free_r = np.arange(len(e)), np.arange(len(r))
    matched_e, matched_r = [], []
    while len(free_e) and len(free_r):
        near_r = _nearest_sorted(e[free_e], r[free_r])
        near_e = _nearest_sorted(r[free_r], e[free_e])
        ok_e = np.abs(e[free_e] - r[free_r[near_r]]) <= max_diff
        ok_r = np.abs(r[free_r] - e[free_e[near_e]]) <= max_diff
        mutual = ok_e & (near_e[near_r] == np.arange(len(free_e)))
        if not mutual.any():
            break
        matched_e.append(free_e[mutual])
        matched_r.append(free_r[near_r[mutual]])
        ok_r[near_r[mutual]] = False
        # A frame whose nearest free partner is out of tolerance can never be matched.
        free_e, free_r = free_e[ok_e & ~mutual], free_r[ok_r]
    pos_e = np.concatenate(matched_e) if matched_e else np.zeros(0, dtype=np.intp)
    pos_r = np.concatenate(matched_r) if matched_r else np.zeros(0, dtype=np.intp)
    by_time = np.argsort(pos_e)
    return order_e[pos_e[by_time]], order_r[pos_r[by_time]]


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool
) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (or rigid) transform with ``dst ≈ s · R · src + t``.

    Umeyama (1991): the rotation comes from the SVD of the cross-covariance, with the sign of the
    last singular direction flipped when needed so that ``R`` is a proper rotation (never a
    reflection).

    Args:
        src: ``(N, 3)`` points, ``N >= 3``.
        dst: ``(N, 3)`` corresponding points.
        with_scale: estimate ``s``; otherwise ``s = 1``.

    Returns:
        ``(s, R, t)``: scale, ``(3, 3)`` rotation with ``det(R) = +1``, ``(3,)`` translation.

    Raises:
        ValueError: shapes differ, ``N < 3``, or ``with_scale`` and all ``src`` points coincide.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src and dst must both be (N, 3), got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise ValueError(f"need at least 3 point pairs to align, got {len(src)}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    x_src, x_dst = src - mu_src, dst - mu_dst
    cov = x_dst.T @ x_src / len(src)
    U, sing, Vt = np.linalg.svd(cov)
    signs = np.array([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = (U * signs) @ Vt
    if with_scale:
        var_src = np.mean(np.sum(x_src**2, axis=1))
        if var_src <= np.finfo(np.float64).tiny:
            raise ValueError("all source points coincide, so the scale is undefined")
        s = float(np.dot(sing, signs) / var_src)
    else:
        s = 1.0
    return s, R, mu_dst - s * R @ mu_src


def path_length(positions: np.ndarray) -> float:
    """Length in metres of the polyline through ``(N, 3)`` positions (0 for ``N < 2``)."""
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())


def _stats(errors: np.ndarray) -> dict[str, float]:
    """RMSE, mean, median, max and (population) std of ``(N,)`` non-negative errors."""
    return {
        "rmse": float(np.sqrt(np.mean(errors**2))),
        "mean": float(np.mean(errors)),
        "median": float(np.median(errors)),
        "max": float(np.max(errors)),
        "std": float(np.std(errors)),
    }


def ate(est_pos: np.ndarray, ref_pos: np.ndarray) -> dict[str, float]:
    """Absolute trajectory error statistics of already aligned ``(N, 3)`` positions.

    Returns:
        ``{"rmse", "mean", "median", "max", "std"}`` of ``|est_pos[k] - ref_pos[k]|`` in metres.
    """
    return _stats(np.linalg.norm(np.asarray(est_pos) - np.asarray(ref_pos), axis=1))


def _relative_errors(
    est: np.ndarray, ref: np.ndarray, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Translational (m) and rotational (deg) RPE, each ``(K,)``, for frame pairs ``(i, j)``.

    ``est`` and ``ref`` are ``(N, 4, 4)`` camera-to-world matrices.
    """
    rel_est = np.linalg.inv(est[i]) @ est[j]
    rel_ref = np.linalg.inv(ref[i]) @ ref[j]
    err = np.linalg.inv(rel_ref) @ rel_est
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    rot = np.degrees(Rotation.from_matrix(err[:, :3, :3]).magnitude())
    return trans, rot


def rpe(est: np.ndarray, ref: np.ndarray, delta: int = 1) -> tuple[float, float]:
    """RMSE of the relative pose error over the frame pairs ``(i, i + delta)``.

    Args:
        est: ``(N, 4, 4)`` camera-to-world estimate (aligned, so that its scale is the reference's).
        ref: ``(N, 4, 4)`` camera-to-world reference, same frames.
        delta: frame step, ``1 <= delta < N``.

    Returns:
        ``(trans_rmse, rot_rmse_deg)``: translational RMSE in metres and rotational RMSE in degrees.
    """
    if not 1 <= delta < len(est):
        raise ValueError(f"delta must be in [1, {len(est) - 1}], got {delta}")
    i = np.arange(len(est) - delta)
    trans, rot = _relative_errors(est, ref, i, i + delta)
    return float(np.sqrt(np.mean(trans**2))), float(np.sqrt(np.mean(rot**2)))


def rpe_per_metre(est: np.ndarray, ref: np.ndarray, metre_step: float = 1.0) -> float:
    """Translational drift per metre travelled (metres of error per metre, i.e. a ratio).

    For every start frame ``i``, the segment ends at the first frame ``j`` where the reference has
    travelled at least ``metre_step`` metres along its path, ``d_ij = L_ref(j) - L_ref(i)``.  The
    result is the mean over all such segments of ``|trans(E_ij)| / d_ij`` (``E`` as in RPE).
    Multiply by 100 for percent.  NaN when the reference path is shorter than ``metre_step``.

    Args:
        est: ``(N, 4, 4)`` camera-to-world estimate (aligned, so that its scale is the reference's).
        ref: ``(N, 4, 4)`` camera-to-world reference, same frames.
        metre_step: segment length in metres, ``> 0``.
    """
    if not metre_step > 0:
        raise ValueError(f"metre_step must be > 0, got {metre_step}")
    travelled = np.concatenate(
        [[0.0], np.cumsum(np.linalg.norm(np.diff(ref[:, :3, 3], axis=0), axis=1))]
    )
    end = np.searchsorted(travelled, travelled + metre_step, side="left")
    start = np.nonzero(end < len(ref))[0]
    if not len(start):
        return math.nan
    end = end[start]
    trans, _ = _relative_errors(est, ref, start, end)
    return float(np.mean(trans / (travelled[end] - travelled[start])))


@dataclass
class EvalResult:
    """Accuracy of an estimated trajectory against a reference.

    Scalars (see :meth:`to_dict`): counts, the alignment, ATE statistics in metres, the ATE RMSE
    divided by the reference path length, the reference path length over the matched frames, RPE
    between consecutive matched frames (metres, degrees) and the drift per metre
    (:func:`rpe_per_metre`).  Arrays, for plots, over the ``M`` matched frames in time order:
    ``timestamps (M,)`` (estimate clock), ``est_aligned (M, 3)``, ``ref_positions (M, 3)`` and
    ``errors (M,)`` (per-frame ATE in metres).
    """

    matched: int
    n_est: int
    n_ref: int
    align: str
    max_diff: float
    scale: float
    ate_rmse: float
    ate_mean: float
    ate_median: float
    ate_max: float
    ate_std: float
    ate_over_path: float
    path_length: float
    rpe_trans_per_frame: float
    rpe_rot_deg_per_frame: float
    rpe_per_metre: float
    metre_step: float
    timestamps: np.ndarray
    est_aligned: np.ndarray
    ref_positions: np.ndarray
    errors: np.ndarray

    def to_dict(self) -> dict[str, int | float | str | None]:
        """The scalar fields as JSON-serialisable values; NaN and infinity become ``None``."""
        out: dict[str, int | float | str | None] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                continue
            if isinstance(value, float):
                value = value if math.isfinite(value) else None
            out[f.name] = value
        return out


def evaluate(
    est: Trajectory,
    ref: Trajectory,
    align: str = "sim3",
    max_diff: float = 0.02,
    *,
    metre_step: float = 1.0,
    est_name: str = "estimate",
    ref_name: str = "reference",
) -> EvalResult:
    """Associate, align and score ``est`` against ``ref``.

    Args:
        est: estimated trajectory.
        ref: reference (ground-truth) trajectory.
        align: ``"sim3"`` (rotation, translation and scale; for monocular runs), ``"se3"``
            (rotation and translation) or ``"none"``.
        max_diff: timestamp tolerance in seconds for :func:`associate`.
        metre_step: segment length in metres for :func:`rpe_per_metre`.
        est_name: how error messages name the estimate (e.g. its file path).
        ref_name: how error messages name the reference.

    Raises:
        InputError: fewer than 3 frames matched, or the matched estimate cannot be aligned.
    """
    if align not in ALIGNMENTS:
        raise ValueError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    idx_est, idx_ref = associate(est.timestamps, ref.timestamps, max_diff)
    if len(idx_est) < 3:
        raise InputError(
            f"only {len(idx_est)} poses of {est_name} match a pose of {ref_name} within "
            f"{max_diff:g} s (need 3); check that both use the same clock or raise --max-diff"
        )
    T_est = est.matrices()[idx_est]
    T_ref = ref.matrices()[idx_ref]
    p_ref = T_ref[:, :3, 3]
    if align == "none":
        s, R, t = 1.0, np.eye(3), np.zeros(3)
    else:
        try:
            s, R, t = umeyama(T_est[:, :3, 3], p_ref, with_scale=align == "sim3")
        except ValueError as exc:
            raise InputError(
                f"{est_name}: cannot {align}-align to {ref_name} ({exc}); "
                "try --align se3 or --align none"
            ) from None
    T_aligned = T_est.copy()
    T_aligned[:, :3, :3] = R @ T_est[:, :3, :3]
    T_aligned[:, :3, 3] = s * T_est[:, :3, 3] @ R.T + t
    p_aligned = T_aligned[:, :3, 3]
    errors = np.linalg.norm(p_aligned - p_ref, axis=1)
    stats = _stats(errors)
    length = path_length(p_ref)
    rpe_trans, rpe_rot = rpe(T_aligned, T_ref)
    return EvalResult(
        matched=len(idx_est),
        n_est=len(est),
        n_ref=len(ref),
        align=align,
        max_diff=float(max_diff),
        scale=float(s),
        ate_rmse=stats["rmse"],
        ate_mean=stats["mean"],
        ate_median=stats["median"],
        ate_max=stats["max"],
        ate_std=stats["std"],
        ate_over_path=stats["rmse"] / length if length > 0 else math.nan,
        path_length=length,
        rpe_trans_per_frame=rpe_trans,
        rpe_rot_deg_per_frame=rpe_rot,
        rpe_per_metre=rpe_per_metre(T_aligned, T_ref, metre_step),
        metre_step=float(metre_step),
        timestamps=est.timestamps[idx_est],
        est_aligned=p_aligned,
        ref_positions=p_ref,
        errors=errors,
    )
