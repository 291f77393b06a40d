"""Feature tracks measured in the images, with the SLAM's poses and depth as the prior.

Every track has an anchor: the frame and pixel where its corner was found.  Each measurement of
the track is a correspondence with the anchor, not with the frame before it, so the error of one
measurement does not carry into the next (frame-to-frame tracking drifts along a track).

To measure a track in frame ``t``, the image of ``t`` is warped into the anchor's view: pixel
``x`` of the anchor is lifted at the anchor's depth prior and projected with the two poses to
``m(x)`` in ``t``, and the warped image takes ``t``'s colour at ``m(x)``.  Pyramidal
Lucas-Kanade then finds the anchor's own patch in the warped image, at ``q``; the measurement is
``m(q)``.  The warp undoes most of the viewpoint change (scale, rotation, the foreshortening of a
slanted surface), so the patches compared look alike even between photos tens of degrees apart;
an error of the depth prior moves where the search starts and shears the patch a little, but the
correspondence itself is measured in the image.  Comparing in the anchor's view keeps the template
the anchor's real pixels, never a resampled copy.  A measurement is kept when the flow tracked
back lands within ``fb_thresh`` px of the anchor's pixel and it lies within ``gate`` (a fraction
of the image's long side) of the track's prediction (its observation in the frame before, moved
by that frame's depth prior and the poses).

Frames are taken in order.  In frame ``n`` the live tracks are measured, then Shi-Tomasi corners
top the frame up to ``max_features``, ``spacing`` apart and away from the live tracks; each new
corner is anchored at ``n`` and searched back through the ``back`` frames before it until it is
lost, so a point is observed from the first frame that sees it, not only from the frame where its
corner stood out.  A track ends where it is lost.  Tracks seen in fewer than ``min_length`` frames
are dropped, as COLMAP's triangulator ignores two-view tracks by default: a point seen twice
always fits, and its error checks nothing.

The tracks' verification by geometry (triangulation with RANSAC, bundle adjustment with a robust
loss) is :mod:`lgu_recon.recon.sparse_model`'s.

Depth prior: each frame's depth is the depth map of its nearest keyframe on the 1/8 grid, splatted
into the frame (z-buffered at the grid's resolution); holes take the frame's median depth.  Between
grid points it is interpolated bilinearly (:class:`DepthPrior`).
"""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from lgu_recon.config.options import TrackOptions
from lgu_recon.geometry import projective, se3
from lgu_recon.geometry.grid import Grid
from lgu_recon.ops import lattice_ext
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


@dataclass
class DepthPrior:
    """The frames' depth on a lattice of image pixels: lattice point ``(i, j)`` is image pixel
    ``origin + step * (j, i)``, its depth ``depth[n, i, j]`` in frame ``n``; bilinear between.

    ``depth (N, h, w)``; ``origin (2,)`` and ``step (2,)`` in image pixels (x, y).
    """

    depth: np.ndarray
    origin: np.ndarray
    step: np.ndarray

    def coords(self, uv: np.ndarray) -> np.ndarray:
        """Image pixels ``(..., 2)`` -> lattice coordinates ``(..., 2)`` (x, y)."""
        return (uv - self.origin) / self.step

    def at(self, n: int, uv: np.ndarray) -> np.ndarray:
        """Depth ``(P,)`` of frame ``n`` at image pixels ``uv (P, 2)`` (clamped to the lattice)."""
        return bilinear(self.depth[n][None], self.coords(np.asarray(uv, np.float64)))[:, 0]

    def extended(self) -> np.ndarray:
        """``(N, h + 2, w + 2)``: the depth on the lattice extended by one point on each side, at
        the edge's depth (:class:`Warp`)."""
        return np.pad(self.depth, ((0, 0), (1, 1), (1, 1)), mode="edge")

    def rays(self, intrinsics: np.ndarray) -> np.ndarray:
        """``(h + 2, w + 2, 3)``: the rays (z = 1) of the extended lattice's points through the
        pinhole ``intrinsics (4,)``."""
        h, w = self.depth.shape[1:]
        j, i = np.meshgrid(np.arange(w + 2) - 1.0, np.arange(h + 2) - 1.0)
        uv = self.origin + self.step * np.stack([j, i], axis=-1)
        fx, fy, cx, cy = intrinsics
        return np.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy, np.ones((h + 2, w + 2))], -1)


def bilinear(values: np.ndarray, coords: np.ndarray) -> np.ndarray:
    """``values (C, h, w)`` at lattice coordinates ``coords (P, 2)`` (x, y), bilinear in float64,
    clamped to the lattice -> ``(P, C)``."""
    a, b, c, d, fx, fy, _ = _cells(values, coords)
    top = a + fx * (b - a)
    return top + fy * (c + fx * (d - c) - top)


def bilinear_with_jacobian(values: np.ndarray, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`bilinear`, and its derivatives by the coordinates ``(P, C, 2)`` (x, y); zero along
    an axis where the coordinate was clamped."""
    a, b, c, d, fx, fy, (free_x, free_y) = _cells(values, coords)
    top, bottom = a + fx * (b - a), c + fx * (d - c)
    jac = np.stack([free_x * ((1 - fy) * (b - a) + fy * (d - c)), free_y * (bottom - top)], -1)
    return top + fy * (bottom - top), jac


def _cells(values: np.ndarray, coords: np.ndarray):
    """The lattice cell of each point of :func:`bilinear`: its corners' values ``(P, C)`` (top
    left, top right, bottom left, bottom right), the weights ``(P, 1)`` of its right and bottom
    corners, and ``(P, 1)`` 1 where the coordinate x (y) was not clamped, else 0."""
    h, w = values.shape[1:]
    x = np.minimum(np.maximum(coords[:, 0], 0), w - 1)
    y = np.minimum(np.maximum(coords[:, 1], 0), h - 1)
    x0 = np.minimum(x.astype(np.int64), max(w - 2, 0))
    y0 = np.minimum(y.astype(np.int64), max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    flat = values.reshape(len(values), -1)
    corners = [flat[:, r * w + col].T for r, col in ((y0, x0), (y0, x1), (y1, x0), (y1, x1))]
    free = ((coords[:, 0] == x)[:, None].astype(np.float64), (coords[:, 1] == y)[:, None].astype(np.float64))
    return (*corners, (x - x0)[:, None], (y - y0)[:, None], free)


def pinhole(cam: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """Camera points ``(..., 3)`` -> pixels ``(..., 2)`` (z floored at 1e-9 in magnitude, sign
    kept: points behind the camera project somewhere, and the callers test z themselves)."""
    fx, fy, cx, cy = intrinsics
    z = cam[..., 2]
    z = np.where(np.abs(z) < 1e-9, 1e-9, z)
    return np.stack([fx * cam[..., 0] / z + cx, fy * cam[..., 1] / z + cy], -1)


@dataclass
class Warp:
    """Frame ``a``'s pixels in frame ``t`` through ``a``'s depth prior: ``points (2, h + 2, w + 2)``
    the target pixels (x, y) of the anchor's lattice points, the lattice extended by one point on
    each side at its edge depth (so that pixels beyond the outermost lattice points are
    extrapolated, not clamped); bilinear between lattice points, in floating point.  (OpenCV's
    ``remap`` would round the lattice coordinates to 1/32 of a cell, 0.7 px on the 23-px cells of
    Strecha's fountain at its input resolution, which raised the tracks' mean error there from
    0.20 to 0.23 px.)  ``prior``: the lattice's place in the image."""

    points: np.ndarray
    prior: DepthPrior

    @classmethod
    def of(cls, prior: DepthPrior, rays: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray,
           t_from_a: np.ndarray) -> "Warp":
        """The warp through ``depth (h + 2, w + 2)`` (the anchor's :meth:`DepthPrior.extended`)
        along ``rays`` (:meth:`DepthPrior.rays`), ``t_from_a (4, 4)`` the anchor's pose in the
        target's camera frame."""
        cam = (rays * depth[..., None]) @ t_from_a[:3, :3].T + t_from_a[:3, 3]
        cam[..., 2] = np.maximum(cam[..., 2], 1e-9)
        return cls(np.moveaxis(pinhole(cam, intrinsics), -1, 0), prior)

    def coords(self, uv: np.ndarray) -> np.ndarray:
        """Image pixels ``(..., 2)`` -> coordinates ``(..., 2)`` on the extended lattice."""
        return self.prior.coords(uv) + 1

    def at(self, uv: np.ndarray) -> np.ndarray:
        """The target pixels ``(P, 2)`` of anchor pixels ``uv (P, 2)``."""
        return bilinear(self.points, self.coords(np.asarray(uv, np.float64)))

    @staticmethod
    def axes(prior: DepthPrior, size: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """``(W,)`` and ``(H,)`` float32: the extended lattice's coordinates of the columns and
        rows of an image ``(H, W)``, for :meth:`field`."""
        H, W = size
        (ox, oy), (sx, sy) = prior.origin, prior.step
        return (torch.from_numpy(((np.arange(W) - ox) / sx + 1).astype(np.float32)),
                torch.from_numpy(((np.arange(H) - oy) / sy + 1).astype(np.float32)))

    def field(self, cols: Tensor, rows: Tensor) -> np.ndarray:
        """``(2, len(rows), len(cols)) float32``: the target pixel of each anchor pixel of a box,
        whose columns and rows are at ``cols`` and ``rows`` (slices of :meth:`axes`) on the
        lattice (op ``lattice_interp``)."""
        return lattice_ext.interpolate(torch.from_numpy(self.points.astype(np.float32)), cols, rows).numpy()

    def inverse(self, target: np.ndarray, start: np.ndarray, iterations: int = 2) -> np.ndarray:
        """Anchor pixels ``x (P, 2)`` near ``start`` whose target pixels are ``target (P, 2)``:
        Newton steps on the warp's own Jacobian; where it is singular the point stays."""
        x = np.asarray(start, np.float64).copy()
        for _ in range(iterations):
            at, jac = bilinear_with_jacobian(self.points, self.coords(x))
            J = jac / self.prior.step  # by image pixels
            det = J[:, 0, 0] * J[:, 1, 1] - J[:, 0, 1] * J[:, 1, 0]
            good = np.abs(det) > 1e-6
            r = target - at
            safe = np.where(good, det, 1.0)
            step = np.stack([J[:, 1, 1] * r[:, 0] - J[:, 0, 1] * r[:, 1],
                             J[:, 0, 0] * r[:, 1] - J[:, 1, 0] * r[:, 0]], -1) / safe[:, None]
            x += np.where(good[:, None], step, 0.0)
        return x


def predict(uv: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray,
            to_from: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``uv (P, 2)`` at ``depth (P,)`` in one view, lifted with ``intrinsics (4,)`` and
    moved by ``to_from (4, 4)`` (the first view's pose in the second's camera frame) -> pixels
    ``(P, 2)`` in the second and whether they are in front of it ``(P,) bool``."""
    fx, fy, cx, cy = intrinsics
    rays = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], -1)
    cam = (rays * depth[:, None]) @ to_from[:3, :3].T + to_from[:3, 3]
    return pinhole(cam, intrinsics), cam[:, 2] > 0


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


def measure_in(anchor: np.ndarray, warp: Warp, box: tuple[int, int, int, int],
               axes: tuple[Tensor, Tensor], target: np.ndarray, pa: np.ndarray, pred: np.ndarray,
               options: TrackOptions) -> tuple[np.ndarray, np.ndarray]:
    """Anchored points ``pa (P, 2)`` of gray image ``anchor`` measured in gray image ``target``
    (see the module docstring), on the anchor's ``box`` ``(x0, y0, x1, y1)``: ``warp`` the
    anchor's pixels in the target, ``axes`` the image's :meth:`Warp.axes`, ``pred (P, 2)`` the
    predictions in the target.  Returns the measurements ``(P, 2)`` in the target and ``(P,)
    bool`` where Lucas-Kanade converged both ways and agreed within ``options.fb_thresh`` px (in
    the anchor's pixels)."""
    x0, y0, x1, y1 = box
    field = warp.field(axes[0][x0:x1], axes[1][y0:y1])
    warped = cv2.remap(target, field[0], field[1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    corner = np.array([x0, y0], np.float64)
    start = warp.inverse(pred, pa) - corner
    q, ok = lucas_kanade(anchor[y0:y1, x0:x1], warped, pa - corner, start, options)
    return warp.at(q + corner), ok


@contextlib.contextmanager
def opencv_threads(count: int | None):
    """OpenCV's own thread count set to ``count`` within the block (None: left alone), restored
    after.  Calls already spread over threads gain nothing from OpenCV's pool but its overhead:
    KITTI 07's sparse stage (2 cores, 2 workers) took 30.2 s with one OpenCV thread, 33.3 s with two."""
    if count is None:
        yield
        return
    before = cv2.getNumThreads()
    cv2.setNumThreads(count)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def measure_tracks(images: Iterable[np.ndarray], poses_c2w: np.ndarray, intrinsics: np.ndarray,
                   prior: DepthPrior, options: TrackOptions, valid: np.ndarray | None = None,
                   progress: Callable[[int, int], None] | None = None) -> tuple[Observations, np.ndarray]:
    """Tracks through ``images`` in their order (see the module docstring).

    Args:
        images: the ``N`` registered frames' RGB ``(H, W, 3) uint8`` images, in order (an
            iterator: only the anchors of live tracks and the last ``options.back`` frames are held).
        poses_c2w: ``(N, 7)`` float64 their poses; intrinsics: ``(4,)`` of the images.
        prior: the frames' depth prior (:class:`DepthPrior`, in the images' pixels).
        options: :class:`TrackOptions`; valid: ``(H, W) bool`` where the images hold scene
            (undistortion leaves a border), None for everywhere.
        progress: ``progress(done, N)`` after each frame, or None.
    Returns:
        the observations (``point``: track, ``image``: position in ``images``, ``uv``) of the
        tracks seen in ``min(options.min_length, N)`` frames or more, sorted by image, and each
        observation's colour ``(M, 3) uint8`` (its anchor's).
    """
    poses = np.asarray(poses_c2w, np.float64)
    c2w = se3.to_matrix(torch.as_tensor(poses)).numpy()
    w2c = np.linalg.inv(c2w)
    gray: dict[int, np.ndarray] = {}
    found_point, found_image, found_uv = [], [], []
    live_uv, live_id = np.zeros((0, 2)), np.zeros(0, np.int64)
    anchor, anchor_uv = np.zeros(0, np.int64), np.zeros((0, 2))
    colours: list[np.ndarray] = []
    next_id, area, axes = 0, None, None
    rays, padded = prior.rays(np.asarray(intrinsics, np.float64)), prior.extended()

    def observe(n: int, ids: np.ndarray, uv: np.ndarray) -> None:
        found_point.append(ids)
        found_image.append(np.full(len(ids), n, np.int64))
        found_uv.append(uv)

    def measure(a: int, t: int, pa: np.ndarray, s: int, us: np.ndarray,
                images: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Points ``pa`` anchored in frame ``a``, last seen at ``us`` in frame ``s``, in frame ``t``
        (gray ``images[a]`` and ``images[t]``): the warp and Lucas-Kanade run on the box around
        them that the pyramid's windows reach."""
        H, W = images[t].shape
        pred, ahead = predict(us, prior.at(s, us), intrinsics, w2c[t] @ c2w[s])
        reach = (options.window // 2 + 1) * 2 ** options.levels
        (x0, y0), (x1, y1) = np.maximum(np.floor(pa.min(0)).astype(int) - reach, 0), \
            np.minimum(np.ceil(pa.max(0)).astype(int) + reach + 1, [W, H])
        warp = Warp.of(prior, rays, padded[a], intrinsics, w2c[t] @ c2w[a])
        uv, ok = measure_in(images[a], warp, (x0, y0, x1, y1), axes, images[t], pa, pred, options)
        ok &= ahead & inside(uv, (H, W)) & (np.linalg.norm(uv - pred, axis=1) <= options.gate * max(H, W))
        ok[ok] &= area[np.rint(uv[ok, 1]).astype(int), np.rint(uv[ok, 0]).astype(int)] > 0
        return uv, ok

    def search_back(n: int, new: np.ndarray, ids: np.ndarray,
                    images: dict[int, np.ndarray]) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """The new corners ``new`` of frame ``n`` searched in the frames before it, each from its
        position in the frame after, until lost: ``(frame, ids, uv)`` per frame searched."""
        seen, last, back_ids = [], new, ids
        for k in range(n - 1, max(n - 1 - options.back, -1), -1):
            if not len(back_ids):
                break
            sel = np.isin(ids, back_ids)
            uv, ok = measure(n, k, new[sel], k + 1, last, images)
            seen.append((k, back_ids[ok], uv[ok]))
            last, back_ids = uv[ok], back_ids[ok]
        return seen

    # The anchors' groups of a frame are measured at once, on ``workers`` threads (OpenCV and
    # torch release the GIL); a frame's search back only adds observations to the frames before
    # it, so it runs beside the frames after.  The observations are gathered in the order of a
    # single thread: the result does not depend on ``workers``.
    workers = options.workers or torch.get_num_threads()
    searches: deque[Future] = deque()

    def gather_search() -> None:
        for k, ids, uv in searches.popleft().result():
            observe(k, ids, uv)

    with ThreadPoolExecutor(max_workers=workers) as pool, opencv_threads(1 if workers > 1 else None):
        for n, image in enumerate(images):
            H, W = image.shape[:2]
            spacing = max(round(options.spacing * max(H, W)), 2)
            if area is None:
                area = np.full((H, W), 255, np.uint8) if valid is None else (valid * 255).astype(np.uint8)
                area = cv2.erode(area, np.ones((3, 3), np.uint8), iterations=max(options.window // 2, 1))
                axes = Warp.axes(prior, (H, W))
            gray[n] = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
            if len(live_uv):
                kept, uv = np.zeros(len(live_uv), bool), live_uv.copy()
                groups = [np.flatnonzero(anchor == a) for a in np.unique(anchor)]
                jobs = [pool.submit(measure, int(anchor[sel[0]]), n, anchor_uv[sel], n - 1,
                                    live_uv[sel], gray) for sel in groups]
                for sel, job in zip(groups, jobs):
                    uv[sel], kept[sel] = job.result()
                live_uv, live_id, anchor, anchor_uv = uv[kept], live_id[kept], anchor[kept], anchor_uv[kept]
                observe(n, live_id, live_uv)
            mask = area.copy()
            for x, y in np.rint(live_uv).astype(int):
                cv2.circle(mask, (int(x), int(y)), spacing, 0, -1)
            new = corners(gray[n], mask, options.max_features - len(live_uv), spacing, options)
            ids = np.arange(next_id, next_id + len(new))
            next_id += len(new)
            px = np.rint(new).astype(int)
            colours.append(image[px[:, 1], px[:, 0]] if len(new) else np.zeros((0, 3), np.uint8))
            observe(n, ids, new)
            window = {k: gray[k] for k in range(max(n - options.back, 0), n + 1)}
            searches.append(pool.submit(search_back, n, new, ids, window))
            while searches and (searches[0].done() or len(searches) > workers):
                gather_search()
            live_uv, live_id = np.concatenate([live_uv, new]), np.concatenate([live_id, ids])
            anchor, anchor_uv = np.concatenate([anchor, np.full(len(new), n)]), np.concatenate([anchor_uv, new])
            anchors = set(anchor.tolist())
            for old in [f for f in gray if f <= n - options.back and f not in anchors]:
                del gray[old]
            if progress is not None:
                progress(n + 1, len(poses))
        while searches:
            gather_search()
    point = np.concatenate(found_point)
    image_of = np.concatenate(found_image)
    order = np.argsort(image_of, kind="stable")
    found = Observations(point[order], image_of[order], np.concatenate(found_uv)[order])
    rgb = np.concatenate(colours)[found.point] if len(found) else np.zeros((0, 3), np.uint8)
    long_enough = found.lengths()[found.point] >= min(options.min_length, len(poses))
    return found.select(long_enough), rgb[long_enough]
