"""Feature tracks measured in the images, with the SLAM's poses and depth as the prior.

Each registered frame, in order, continues the tracks of the frame before it: every live keypoint
is predicted into the frame by the dense depth (its depth in the previous frame, back-projected
with that frame's pose and projected with this one's), then refined there by pyramidal
Lucas-Kanade starting from the prediction.  A measurement is kept when the flow tracked back lands
within ``fb_thresh`` px of where it started and it lies within ``gate`` (a fraction of the image's
long side) of the prediction.  Shi-Tomasi corners then top the frame up to ``max_features``,
``spacing`` apart and away from the live tracks.  Tracks end where they are lost: a point seen
again after a gap starts a new track.

The prediction is what makes wide baselines work: between photos the true motion is tens to
hundreds of pixels, far outside Lucas-Kanade's basin from zero flow, but within a few pixels of
what the SLAM's poses and depth predict.  The tracks' verification by geometry (triangulation with
RANSAC, bundle adjustment with a robust loss) is :mod:`lgu_recon.recon.sparse_model`'s.

Depth prior: each frame's depth is the depth map of its nearest keyframe on the 1/8 grid, splatted
into the frame (z-buffered at the grid's resolution); holes take the frame's median depth.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import cv2
import numpy as np
import torch

from lgu_recon.config.options import TrackOptions
from lgu_recon.geometry import projective, se3
from lgu_recon.geometry.grid import Grid
from lgu_recon.io.colmap import Observations

Tensor = torch.Tensor


def depth_priors(kf_c2w: Tensor, kf_disps: Tensor, grid: Grid, intrinsics: Tensor,
                 frames_c2w: Tensor, reference: Tensor) -> Tensor:
    """Depth ``(N, h, w)`` on the grid of each frame, from its reference keyframe's inverse depth.

    Args:
        kf_c2w: ``(K, 7)`` keyframe poses; kf_disps: ``(K, h, w)`` inverse depth (0 = unknown).
        grid: the grid ``kf_disps`` lives on; intrinsics: ``(4,)`` working-resolution pinhole.
        frames_c2w: ``(N, 7)`` frame poses; reference: ``(N,)`` keyframe index of each frame.
    Returns:
        ``(N, h, w)`` depth, z-buffered splat of the reference's grid points into each frame;
        pixels no point lands on take the frame's median depth (1 when nothing lands).
    """
    K, h, w = kf_disps.shape
    dtype = kf_c2w.dtype
    gi = grid.intrinsics(intrinsics.to(dtype))
    disp = kf_disps.to(dtype)
    X = projective.iproj(disp, gi)  # (K, h, w, 4)
    valid = disp > 0
    pts_c = X[..., :3] / disp.clamp(min=1e-9)[..., None]
    pts_w = se3.act(kf_c2w[:, None, None], pts_c).reshape(K, h * w, 3)
    ref = reference.long()
    cam = se3.act(se3.inv(frames_c2w)[:, None], pts_w[ref])  # (N, h*w, 3)
    z = cam[..., 2]
    uv = projective.pinhole(cam, torch.where(z.abs() < 1e-9, torch.ones_like(z), z), gi)
    u, v = torch.round(uv[..., 0]).long(), torch.round(uv[..., 1]).long()
    ok = valid.reshape(K, -1)[ref] & (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    N = len(frames_c2w)
    inf = torch.full((N, h * w), float("inf"), dtype=dtype)
    index = torch.where(ok, v * w + u, torch.zeros_like(u))
    depth = inf.scatter_reduce(1, index, torch.where(ok, z, torch.full_like(z, float("inf"))),
                               reduce="amin")
    hit = torch.isfinite(depth)
    fill = torch.stack([d[m].median() if m.any() else d.new_tensor(1.0) for d, m in zip(depth, hit)])
    return torch.where(hit, depth, fill[:, None]).reshape(N, h, w)


def sample_depth(depth: np.ndarray, uv: np.ndarray, grid: Grid) -> np.ndarray:
    """Depth ``(P,)`` at working-image pixels ``uv (P, 2)`` from a grid depth map ``(h, w)``
    (nearest grid pixel, clamped to the map)."""
    h, w = depth.shape
    g = np.rint((uv - grid.offset) / grid.stride).astype(np.int64)
    return depth[np.clip(g[:, 1], 0, h - 1), np.clip(g[:, 0], 0, w - 1)]


def predict(uv: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, c2w_from: np.ndarray,
            w2c_to: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``uv (P, 2)`` at ``depth (P,)`` in one view -> pixels ``(P, 2)`` in another and
    whether they are in front of it ``(P,) bool``; ``intrinsics (4,)`` of the images, poses
    ``(7,)``."""
    fx, fy, cx, cy = intrinsics
    rays = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], axis=1)
    G = se3.compose(torch.as_tensor(w2c_to), torch.as_tensor(c2w_from))
    cam = se3.act(G[None], torch.as_tensor(rays * depth[:, None]))
    z = cam[:, 2]
    uv = projective.pinhole(cam, torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z),
                            torch.as_tensor(np.asarray(intrinsics, np.float64)))
    return uv.numpy(), (z > 0).numpy()


def inside(uv: np.ndarray, size: tuple[int, int], margin: float = 0.0) -> np.ndarray:
    """``(P,) bool``: pixels at least ``margin`` inside the image ``(H, W)``."""
    H, W = size
    return ((uv[:, 0] >= margin - 0.5) & (uv[:, 0] < W - 0.5 - margin)
            & (uv[:, 1] >= margin - 0.5) & (uv[:, 1] < H - 0.5 - margin))


def lucas_kanade(a: np.ndarray, b: np.ndarray, pts: np.ndarray, guess: np.ndarray,
                 options: TrackOptions) -> tuple[np.ndarray, np.ndarray]:
    """Track ``pts (P, 2)`` of gray image ``a`` into gray image ``b`` from ``guess (P, 2)``, and back:
    positions ``(P, 2)`` in ``b`` and ``(P,) bool`` where both directions converged and the
    backward track lands within ``options.fb_thresh`` px of the start."""
    if not len(pts):
        return np.zeros((0, 2)), np.zeros(0, bool)
    win = (options.window, options.window)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p0 = np.ascontiguousarray(pts, np.float32)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, np.ascontiguousarray(guess, np.float32).copy(),
                                          winSize=win, maxLevel=options.levels, criteria=crit, flags=flags)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, p1, p0.copy(), winSize=win, maxLevel=options.levels,
                                           criteria=crit, flags=flags)
    fb = np.linalg.norm(p0b - p0, axis=1)
    ok = (st1[:, 0] == 1) & (st2[:, 0] == 1) & (fb < options.fb_thresh)
    return p1.astype(np.float64), ok


def corners(gray: np.ndarray, mask: np.ndarray, count: int, spacing: int,
            options: TrackOptions) -> np.ndarray:
    """Up to ``count`` Shi-Tomasi corners ``(P, 2)`` of ``gray``, ``spacing`` px apart, where
    ``mask (H, W) uint8`` is nonzero."""
    if count <= 0:
        return np.zeros((0, 2))
    found = cv2.goodFeaturesToTrack(gray, maxCorners=count, qualityLevel=options.quality,
                                    minDistance=spacing, mask=mask, blockSize=7)
    return np.zeros((0, 2)) if found is None else found.reshape(-1, 2).astype(np.float64)


def measure_tracks(images: Iterable[np.ndarray], poses_c2w: np.ndarray, intrinsics: np.ndarray,
                   depth_of: Callable[[int, np.ndarray], np.ndarray], options: TrackOptions,
                   valid: np.ndarray | None = None,
                   progress: Callable[[int, int], None] | None = None) -> tuple[Observations, np.ndarray]:
    """Tracks through ``images`` in their order (see the module docstring).

    Args:
        images: the ``N`` registered frames' RGB ``(H, W, 3) uint8`` images, in order (an
            iterator: only two are held at a time).
        poses_c2w: ``(N, 7)`` float64 their poses; intrinsics: ``(4,)`` of the images.
        depth_of: ``depth_of(n, uv (P, 2)) -> (P,)`` depth prior of frame ``n`` at pixels ``uv``.
        options: :class:`TrackOptions`; valid: ``(H, W) bool`` where the images hold scene
            (undistortion leaves a border), None for everywhere.
        progress: ``progress(done, N)`` after each frame, or None.
    Returns:
        the observations (``point``: track, ``image``: position in ``images``, ``uv``) of the
        tracks seen in two frames or more, sorted by image, and their colours ``(M, 3) uint8``.
    """
    poses = np.asarray(poses_c2w, np.float64)
    w2c = se3.inv(torch.as_tensor(poses)).numpy()
    tracks, frames, uvs, colours = [], [], [], []
    live_uv, live_id = np.zeros((0, 2)), np.zeros(0, np.int64)
    next_id, prev, area = 0, None, None
    for n, image in enumerate(images):
        H, W = image.shape[:2]
        spacing, gate = max(round(options.spacing * max(H, W)), 2), options.gate * max(H, W)
        if area is None:
            area = np.full((H, W), 255, np.uint8) if valid is None else (valid * 255).astype(np.uint8)
            area = cv2.erode(area, np.ones((3, 3), np.uint8), iterations=max(options.window // 2, 1))
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if prev is not None and len(live_uv):
            guess, ahead = predict(live_uv, depth_of(n - 1, live_uv), intrinsics, poses[n - 1], w2c[n])
            guess = np.where(ahead[:, None], guess, live_uv)
            uv, ok = lucas_kanade(prev, gray, live_uv, guess, options)
            ok &= ahead & inside(uv, (H, W)) & (np.linalg.norm(uv - guess, axis=1) <= gate)
            ok[ok] &= area[np.rint(uv[ok, 1]).astype(int), np.rint(uv[ok, 0]).astype(int)] > 0
            live_uv, live_id = uv[ok], live_id[ok]
        mask = area.copy()
        for x, y in np.rint(live_uv).astype(int):
            cv2.circle(mask, (int(x), int(y)), spacing, 0, -1)
        new = corners(gray, mask, options.max_features - len(live_uv), spacing, options)
        live_uv = np.concatenate([live_uv, new])
        live_id = np.concatenate([live_id, np.arange(next_id, next_id + len(new))])
        next_id += len(new)
        px = np.rint(live_uv).astype(int)
        tracks.append(live_id)
        frames.append(np.full(len(live_id), n, np.int64))
        uvs.append(live_uv)
        colours.append(image[np.clip(px[:, 1], 0, H - 1), np.clip(px[:, 0], 0, W - 1)])
        prev = gray
        if progress is not None:
            progress(n + 1, len(poses))
    found = Observations(np.concatenate(tracks), np.concatenate(frames), np.concatenate(uvs))
    seen_twice = found.lengths()[found.point] >= 2
    return found.select(seen_twice), np.concatenate(colours)[seen_twice]
