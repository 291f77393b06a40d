"""Placing a frame by sparse features when dense flow has no usable prediction.

The dense matchers refine around the pose and depth the SLAM state predicts; across a wide
baseline or a jump that prediction is far from the truth and the flow converges to nothing.
:class:`SparseRegistrar` gives such a slot of the keyframe buffer a pose and a depth from SIFT
matches instead (:mod:`lgu_recon.matchers.sparse`):

- against slots that already have depth, by PnP on their keypoints lifted with that depth
  (the map's scale carries over);
- at the very start, with no depth anywhere, by the essential matrix to one neighbour (unit
  baseline; the monocular gauge is fixed later by the map normalisation);

and the slot's own depth is initialised from the matches it shares with its reference,
triangulated with both poses.  The dense BA then refines both.  :meth:`SparseRegistrar.agreement`
checks an estimated relative pose against the matches, independently of the dense matcher.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..geometry import se3
from ..geometry.grid import Grid, inset
from ..matchers import sparse
from .buffer import KeyframeBuffer

Tensor = torch.Tensor

CACHED_FRAMES = 32
"""Frames whose SIFT keypoints (and matches) the registrar keeps, the most recently used: it
registers against the latest keyframes and the filler's chunk, and a long recording's keypoints
would otherwise all be held (0.9 MB a frame at 240x320); older ones are detected again if asked
for."""

BORDER_MARGIN_PX = 8


@dataclass(frozen=True)
class Registration:
    """How a slot was placed (its pose is in the buffer): the verified match count."""

    inliers: int
    reference: int  # the slot whose matches placed it


def pose_matrix(pose: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """``[t, qxyzw] (7,)`` -> OpenCV ``(R (3, 3), t (3,))`` float64."""
    M = se3.to_matrix(pose.double().cpu()).numpy()
    return M[:3, :3], M[:3, 3]


def matrix_pose(R: np.ndarray, t: np.ndarray, like: Tensor) -> Tensor:
    """OpenCV ``(R, t)`` -> ``[t, qxyzw] (7,)`` with the dtype and device of ``like``."""
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return se3.from_matrix(torch.from_numpy(M)).to(like)


def densify(uv: np.ndarray, disp: np.ndarray, size: tuple[int, int], sigma: float) -> np.ndarray:
    """Inverse depth ``(h, w)`` float32 from samples ``disp (M,)`` at grid positions
    ``uv (M, 2)``: a normalised Gaussian convolution of width ``sigma`` grid pixels, the samples'
    median where no sample is near."""
    h, w = size
    total = np.zeros((h, w), np.float32)
    count = np.zeros((h, w), np.float32)
    u = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
    np.add.at(total, (v, u), disp.astype(np.float32))
    np.add.at(count, (v, u), 1.0)
    total = cv2.GaussianBlur(total, (0, 0), sigma)
    count = cv2.GaussianBlur(count, (0, 0), sigma)
    near = count > 1e-3
    out = np.full((h, w), float(np.median(disp)), np.float32)
    out[near] = total[near] / count[near]
    return out


def camera_matrix(intrinsics) -> np.ndarray:
    """``(3, 3)``: the camera matrix of ``[fx, fy, cx, cy]``."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


def _recent(cache: OrderedDict, key, limit: int):
    """``cache[key]``, marked the most recently used; the least recently used entries beyond
    ``limit`` are dropped."""
    cache.move_to_end(key)
    while len(cache) > limit:
        cache.popitem(last=False)
    return cache[key]


class SparseRegistrar:
    """SIFT keypoints of buffer slots (the latest :data:`CACHED_FRAMES` kept by frame index) and
    the placements they give."""

    def __init__(self, grid: Grid, image: Callable[[int], torch.Tensor],
                 options: sparse.SparseOptions = sparse.SparseOptions(),
                 valid: np.ndarray | None = None):
        """``image(frame_id)``: the ``(3, H, W) uint8`` working image of an input frame (the
        buffer's frame ids), read again whenever its keypoints are not cached (the buffer holds
        no images).  ``valid (H, W) bool``: where keypoints may be (outside undistortion's black
        border, by a margin of ``BORDER_MARGIN_PX`` for the descriptor's support); None:
        anywhere.  The camera is the buffer's at each call (its focal may be under estimation)."""
        self.mask = None
        if valid is not None:
            self.mask = inset(torch.from_numpy(valid), BORDER_MARGIN_PX).numpy().astype(np.uint8)
        self.grid, self.image, self.options = grid, image, options
        self._keypoints: OrderedDict[int, sparse.Keypoints] = OrderedDict()
        self._pairs: OrderedDict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def keypoints(self, buffer: KeyframeBuffer, k: int) -> sparse.Keypoints:
        fid = int(buffer.frame_ids[k])
        if fid not in self._keypoints:
            rgb = self.image(fid).permute(1, 2, 0).contiguous().cpu().numpy()
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
            self._keypoints[fid] = sparse.detect(gray, self.options.max_keypoints, self.mask)
        return _recent(self._keypoints, fid, CACHED_FRAMES)

    def _matches(self, buffer: KeyframeBuffer, i: int, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Matched pixels ``(M, 2)`` in slot ``i`` and slot ``k`` (cached by frame index: a
        placement and its check match the same pair)."""
        key = int(buffer.frame_ids[i]), int(buffer.frame_ids[k])
        if key not in self._pairs:
            a, b = self.keypoints(buffer, i), self.keypoints(buffer, k)
            pairs = sparse.match(a, b, self.options.ratio)
            self._pairs[key] = a.xy[pairs[:, 0]], b.xy[pairs[:, 1]]
        return _recent(self._pairs, key, 2 * CACHED_FRAMES)

    def _grid_uv(self, xy: np.ndarray) -> np.ndarray:
        return self.grid.to_grid(torch.from_numpy(xy.astype(np.float64))).numpy()

    def _sample_disp(self, buffer: KeyframeBuffer, i: int, xy: np.ndarray) -> np.ndarray:
        """Inverse depth of slot ``i`` at working pixels ``xy (M, 2)``, bilinear on the grid."""
        h, w = buffer.grid_size
        uv = self._grid_uv(xy)
        gx = torch.from_numpy(2 * (uv[:, 0] + 0.5) / w - 1)
        gy = torch.from_numpy(2 * (uv[:, 1] + 0.5) / h - 1)
        g = torch.stack([gx, gy], -1).to(buffer.disps)[None, None]
        d = torch.nn.functional.grid_sample(buffer.disps[i][None, None], g, align_corners=False,
                                            padding_mode="border")
        return d.reshape(-1).double().cpu().numpy()

    def _set_depth(self, buffer: KeyframeBuffer, k: int, i: int, xk: np.ndarray, xi: np.ndarray) -> None:
        """Initialise slot ``k``'s inverse depth from its matches with slot ``i`` (both posed)."""
        Rk, tk = pose_matrix(buffer.poses[k])
        Ri, ti = pose_matrix(buffer.poses[i])
        R = Ri @ Rk.T
        t = ti - R @ tk
        K = camera_matrix(buffer.working_intrinsics())
        X = sparse.triangulate(R, t, xk, xi, K)  # in camera k
        Xi = X @ R.T + t
        ok = (X[:, 2] > 1e-6) & (Xi[:, 2] > 1e-6)
        if ok.sum() < self.options.min_inliers:
            return
        proj = Xi[ok] @ K.T
        err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - xi[ok], axis=1)
        good = np.flatnonzero(ok)[err < 4 * self.options.ransac_px]
        if len(good) < self.options.min_inliers:
            return
        disp = densify(self._grid_uv(xk[good]), 1.0 / X[good, 2], buffer.grid_size, sigma=2.0)
        buffer.seed_disps(k, torch.from_numpy(disp))

    def register(self, buffer: KeyframeBuffer, k: int, refs: list[int]) -> Registration | None:
        """Place slot ``k`` by PnP against the depth of slots ``refs`` (the one with the most
        verified matches wins), then initialise its depth; None when no reference gives
        ``min_inliers`` verified matches.  Sets ``buffer.poses[k]`` and ``buffer.disps[k]``."""
        best = None
        K = camera_matrix(buffer.working_intrinsics())
        for i in refs:
            xi, xk = self._matches(buffer, i, k)
            if len(xi) < self.options.min_inliers:
                continue
            disp = self._sample_disp(buffer, i, xi)
            ok = disp > 1e-6
            fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            z = 1.0 / disp[ok]
            Xc = np.stack([(xi[ok, 0] - cx) / fx * z, (xi[ok, 1] - cy) / fy * z, z], -1)
            Ri, ti = pose_matrix(buffer.poses[i])
            Xw = (Xc - ti) @ Ri  # R^T (x - t)
            found = sparse.absolute_pose(Xw, xk[ok], K, self.options.ransac_px)
            if found is None:
                continue
            R, t, inl = found
            if best is None or inl.sum() > best[0]:
                best = (int(inl.sum()), i, R, t, xi, xk)
        if best is None or best[0] < self.options.min_inliers:
            return None
        n_inl, i, R, t, xi, xk = best
        buffer.poses[k] = matrix_pose(R, t, buffer.poses[k])
        self._set_depth(buffer, k, i, xk, xi)
        return Registration(n_inl, i)

    def bootstrap(self, buffer: KeyframeBuffer, i: int, k: int) -> Registration | None:
        """Place slot ``k`` relative to slot ``i`` by the essential matrix (unit baseline), and
        initialise the depth of both from the triangulated matches; for when no slot has depth."""
        xi, xk = self._matches(buffer, i, k)
        rel = sparse.relative_pose(xi, xk, camera_matrix(buffer.working_intrinsics()), self.options.ransac_px)
        if rel is None or rel[2].sum() < self.options.min_inliers:
            return None
        R, t, inl = rel
        Ri, ti = pose_matrix(buffer.poses[i])
        buffer.poses[k] = matrix_pose(R @ Ri, R @ ti + t, buffer.poses[k])
        self._set_depth(buffer, i, k, xi[inl], xk[inl])
        self._set_depth(buffer, k, i, xk[inl], xi[inl])
        return Registration(int(inl.sum()), i)

    def agreement(self, buffer: KeyframeBuffer, i: int, k: int) -> tuple[float, int]:
        """How well the estimated relative pose of slots ``i`` and ``k`` explains their matches:
        the share of the essential-matrix RANSAC inliers within ``2 ransac_px`` of the estimate's
        epipolar geometry (Sampson) or of its rotation alone (a baseline too short for epipolar
        geometry; where the rotation explains a match the translation cannot move it much), and
        the inlier count (0 when the pair has no verified matches: nothing to check against)."""
        xi, xk = self._matches(buffer, i, k)
        K = camera_matrix(buffer.working_intrinsics())
        rel = sparse.relative_pose(xi, xk, K, self.options.ransac_px)
        if rel is None or rel[2].sum() < self.options.min_inliers:
            return 0.0, 0
        inl = rel[2]
        Rk, tk = pose_matrix(buffer.poses[k])
        Ri, ti = pose_matrix(buffer.poses[i])
        R = Rk @ Ri.T
        t = tk - R @ ti
        px = 2 * self.options.ransac_px
        agree = sparse.rotation_agreement(R, xi[inl], xk[inl], K, px)
        if np.linalg.norm(t) > 1e-9:
            agree |= sparse.sampson_agreement(R, t, xi[inl], xk[inl], K, px)
        return float(agree.mean()), int(inl.sum())

    def inliers(self, buffer: KeyframeBuffer, i: int, k: int, K: np.ndarray, px: float) -> int:
        """How many matches of slots ``i`` and ``k`` an essential matrix of camera ``K (3, 3)``
        explains within ``px`` working pixels (RANSAC; 0 when it cannot be estimated)."""
        xi, xk = self._matches(buffer, i, k)
        rel = sparse.relative_pose(xi, xk, K, px)
        return 0 if rel is None else int(rel[2].sum())

    def confirms(self, buffer: KeyframeBuffer, i: int, k: int, min_agreement: float) -> tuple[bool, float, int]:
        """Whether the estimated relative pose of slots ``i`` and ``k`` explains at least
        ``min_agreement`` of ``min_inliers`` or more verified matches (see :meth:`agreement`),
        with the share and the inlier count."""
        share, inliers = self.agreement(buffer, i, k)
        return inliers >= self.options.min_inliers and share >= min_agreement, share, inliers
