"""Sparse features for where dense flow cannot reach: SIFT keypoints, verified matches, and the
two poses they give (relative pose from the essential matrix, absolute pose by PnP).

Dense flow measures around a prediction; when the prediction is far off (photos with wide
baselines, a jump in a video) it has nothing to converge to.  SIFT matches do not need one.
Everything here works in the pixels of the working image and with a pinhole ``K (3, 3)``;
poses are world-to-camera ``(R (3, 3), t (3,))`` in OpenCV's convention ``x_c = R x_w + t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch


@dataclass(frozen=True)
class Keypoints:
    """``xy (N, 2) float32`` pixel positions and ``desc (N, 128) float32`` SIFT descriptors."""

    xy: np.ndarray
    desc: np.ndarray

    def __len__(self) -> int:
        return len(self.xy)


@dataclass(frozen=True)
class SparseOptions:
    """Detection and verification settings (fixed in code)."""

    max_keypoints: int = 2000
    ratio: float = 0.8  # Lowe's ratio test
    ransac_px: float = 1.0  # epipolar / reprojection inlier threshold, working pixels
    min_inliers: int = 30  # fewer verified matches than this and a pose is not trusted


def detect(gray: np.ndarray, max_keypoints: int, mask: np.ndarray | None = None) -> Keypoints:
    """SIFT keypoints of a grey image ``(H, W) uint8``, strongest ``max_keypoints`` first, only
    where ``mask (H, W) uint8`` is non-zero (None: anywhere)."""
    sift = cv2.SIFT_create(nfeatures=max_keypoints)
    kps, desc = sift.detectAndCompute(gray, mask)
    if desc is None:
        return Keypoints(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
    return Keypoints(np.float32([k.pt for k in kps]).reshape(-1, 2), desc.astype(np.float32))


def match(a: Keypoints, b: Keypoints, ratio: float) -> np.ndarray:
    """Index pairs ``(M, 2)`` of mutual nearest neighbours of ``a`` and ``b`` passing the ratio
    test in the direction ``a -> b``.  Exhaustive, by matrix products of the descriptors: the
    two nearest in ``b`` of every ``a``, then the nearest in ``a`` of only those ``b`` that pass
    the ratio test (24 ms for 1900 keypoints a side on 2 cores, against 47 ms when the mutual
    check reduced the whole distance matrix over its columns; the same pairs on 30 room and
    castle pairs)."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    x, y = torch.from_numpy(a.desc), torch.from_numpy(b.desc)
    xx, yy = (x * x).sum(1), (y * y).sum(1)
    # squared distances up to each row's |x|^2, which the ranking within a row does not need
    two = torch.topk(torch.addmm(yy[None], x, y.T, alpha=-2), 2, dim=1, largest=False)
    d = two.values + xx[:, None]  # nearest, second nearest
    ia = torch.nonzero(d[:, 0] < ratio ** 2 * d[:, 1]).reshape(-1)
    best = two.indices[ia, 0]
    back = torch.addmm(xx[None], y[best], x.T, alpha=-2).argmin(1)
    keep = back == ia
    return torch.stack([ia[keep], best[keep]], -1).numpy().astype(np.int64)


def relative_pose(xa: np.ndarray, xb: np.ndarray, K: np.ndarray,
                  ransac_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Pose of camera ``b`` relative to camera ``a`` from matched pixels ``xa, xb (M, 2)``:
    ``(R, t, inliers)`` with ``x_b = R x_a + t``, ``|t| = 1`` and ``inliers (M,) bool`` (the
    essential-matrix RANSAC inliers in front of both cameras); None if it cannot be estimated
    (under 8 matches, or samples OpenCV's five-point solver fails on: matches that do not move
    between the views, or all on one pixel)."""
    if len(xa) < 8:
        return None
    try:
        E, mask = cv2.findEssentialMat(xa, xb, K, cv2.RANSAC, 0.999, ransac_px)
    except cv2.error:  # its polynomial solver asserts on degenerate samples instead of failing
        return None
    if E is None or E.shape != (3, 3):
        return None
    _, R, t, mask = cv2.recoverPose(E, xa, xb, K, mask=mask)
    return R, t.reshape(3), mask.reshape(-1) > 0


def triangulate(R: np.ndarray, t: np.ndarray, xa: np.ndarray, xb: np.ndarray,
                K: np.ndarray) -> np.ndarray:
    """Points ``(M, 3)`` in camera ``a``'s frame seen at ``xa`` in ``a`` (pose identity) and at
    ``xb`` in ``b`` (pose ``R, t``)."""
    Pa = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    Pb = K @ np.hstack([R, t.reshape(3, 1)])
    X = cv2.triangulatePoints(Pa, Pb, xa.T.astype(np.float64), xb.T.astype(np.float64))
    return (X[:3] / X[3:]).T


def absolute_pose(X: np.ndarray, x: np.ndarray, K: np.ndarray,
                  ransac_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """World-to-camera ``(R, t, inliers)`` of a camera seeing world points ``X (M, 3)`` at pixels
    ``x (M, 2)``: P3P RANSAC, then Levenberg-Marquardt on the inliers; None if it fails."""
    if len(X) < 6:
        return None
    ok, rvec, tvec, idx = cv2.solvePnPRansac(X.astype(np.float64), x.astype(np.float64), K, None,
                                             iterationsCount=1000, reprojectionError=2.0 * ransac_px,
                                             confidence=0.999, flags=cv2.SOLVEPNP_AP3P)
    if not ok or idx is None or len(idx) < 6:
        return None
    idx = idx.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(X[idx].astype(np.float64), x[idx].astype(np.float64), K, None,
                                      rvec, tvec)
    inliers = np.zeros(len(X), bool)
    inliers[idx] = True
    return cv2.Rodrigues(rvec)[0], tvec.reshape(3), inliers


def sampson_agreement(R: np.ndarray, t: np.ndarray, xa: np.ndarray, xb: np.ndarray, K: np.ndarray,
                      px: float) -> np.ndarray:
    """Which matches ``xa <-> xb (M, 2)`` agree, within ``px`` pixels (Sampson distance), with the
    relative pose ``x_b = R x_a + t`` (``(M,) bool``); ``t`` of any length, not all zero."""
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ tx @ R @ Kinv
    a = np.hstack([xa, np.ones((len(xa), 1))])
    b = np.hstack([xb, np.ones((len(xb), 1))])
    Fa, Ftb = a @ F.T, b @ F
    num = np.sum(b * Fa, axis=1) ** 2
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2
    return num / np.maximum(den, 1e-12) < px * px


def rotation_agreement(R: np.ndarray, xa: np.ndarray, xb: np.ndarray, K: np.ndarray,
                       px: float) -> np.ndarray:
    """Which matches ``xa <-> xb (M, 2)`` the rotation ``R`` alone maps onto each other within
    ``px`` pixels (the homography ``K R K^-1``): the test of a pose whose baseline is too short
    for epipolar geometry (``(M,) bool``)."""
    H = K @ R @ np.linalg.inv(K)
    a = np.hstack([xa, np.ones((len(xa), 1))]) @ H.T
    return np.linalg.norm(a[:, :2] / a[:, 2:] - xb, axis=1) < px
