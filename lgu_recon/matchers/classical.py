"""A matcher that needs no weights: dense optical flow (OpenCV DIS) with confidence checks.

For an edge ``(i, j)`` it computes the flow ``i -> j`` and ``j -> i`` at the working resolution,
turns forward-backward consistency, photometric agreement and local texture into a per-pixel
confidence, and pools flow and confidence over the 8x8 blocks of the SLAM grid.

Like the network, it refines around the current estimate: frame ``j`` is first warped by the
flow the current poses and depths induce, so DIS only has to find the (small) remaining
displacement, which keeps wide-baseline edges accurate.  A measurement is cached under the
frames' input indices (so keyframe removal and the global BA reuse it), dropped when either frame
leaves the buffer, and redone only when the estimate has moved by more than ``remeasure`` grid
pixels since.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import cv2
import numpy as np
import torch

from ..config.options import ClassicalOptions
from ..geometry.grid import BLOCKS
from .base import Correspondences, Matcher

LOG = logging.getLogger("lgu_recon.matcher")

Tensor = torch.Tensor

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def _flow(dis, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """DIS flow ``(H, W, 2)`` float32 from grey image ``a`` to ``b``."""
    return dis.calc(a, b, None)


@lru_cache(maxsize=8)
def pixel_grid(H: int, W: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``xs, ys`` ``(H, W)`` float32 (cached: read-only arrays)."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    xs.setflags(write=False)
    ys.setflags(write=False)
    return xs, ys


def flow_ends(flow: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where ``flow (H, W, 2)`` carries each pixel: ``mx, my (H, W)`` float32 (the maps
    ``cv2.remap`` takes), and whether that lies inside an ``(H, W)`` image."""
    H, W = flow.shape[:2]
    xs, ys = pixel_grid(H, W)
    mx, my = xs + flow[..., 0], ys + flow[..., 1]
    return mx, my, (mx >= 0) & (mx <= W - 1) & (my >= 0) & (my <= H - 1)


def guided_flow(dis, a: np.ndarray, b: np.ndarray, init: np.ndarray) -> np.ndarray:
    """Flow ``(H, W, 2)`` from ``a`` to ``b`` around the prediction ``init (H, W, 2)``.

    ``b`` is warped by ``init``; DIS measures the residual ``r`` from ``a`` to the warped image,
    and the flow is ``r(p) + init(p + r(p))``.
    """
    xs, ys = pixel_grid(*a.shape)
    warped = cv2.remap(b, xs + init[..., 0], ys + init[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    r = _flow(dis, a, warped)
    return r + cv2.remap(init, xs + r[..., 0], ys + r[..., 1], cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)


def match_exposure(a: np.ndarray, b: np.ndarray, init: np.ndarray) -> np.ndarray:
    """Grey image ``b (H, W)`` uint8 with its exposure matched to ``a (H, W)``.

    Auto-exposure scales the brightness of a whole frame; DIS and the photometric check both
    assume it constant.  The gain is the ratio of the mean intensities over the pixels of ``a``
    whose predicted flow ``init (H, W, 2)`` lands inside ``b`` (means, unlike contrasts, survive
    the warp's interpolation), kept within [1/4, 4].  A gain within 3 % is left alone: the
    photometric check tolerates it (3 % of mid-grey is 0.015, ``photo_sigma`` is 0.1), and the
    ratio wanders by about that much with none: within 2.2 % for 90 % of the pairs of the
    synthetic room, whose exposure is constant (4.6 % at most); KITTI's pairs: 3.8 % median,
    18 % at the 90th percentile.
    """
    mx, my, inside = flow_ends(init)
    if inside.sum() < 16:
        return b
    warped = cv2.remap(b, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mean_a, mean_b = float(a[inside].mean()), float(warped[inside].mean())
    if mean_a < 1.0 or mean_b < 1.0:
        return b
    gain = float(np.clip(mean_a / mean_b, 0.25, 4.0))
    if abs(gain - 1.0) < 0.03:
        return b
    return np.clip(b.astype(np.float32) * gain + 0.5, 0, 255).astype(np.uint8)


def explained_share(a: np.ndarray, b: np.ndarray, flow: np.ndarray, texture: np.ndarray,
                    tol: float) -> float:
    """Share of the ``texture (H, W)``-weighted pixels of grey image ``a (H, W)`` that ``flow
    (H, W, 2)`` carries onto a pixel of ``b`` within ``tol`` grey levels (``b``'s exposure matched
    to ``a`` first, :func:`match_exposure`); pixels carried out of ``b`` are not explained.  An
    image without texture has nothing the flow fails to explain: 1."""
    total = float(texture.sum())
    if total < 1e-6:
        return 1.0
    mx, my, inside = flow_ends(flow)
    warped = cv2.remap(match_exposure(a, b, flow), mx, my, cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
    ok = inside & (cv2.absdiff(warped, a) < tol)
    return float(texture[ok].sum()) / total


def upsample_flow(coords: np.ndarray, stride: int = BLOCKS.stride) -> np.ndarray:
    """Grid reprojection ``(h, w, 2)`` -> flow ``(stride h, stride w, 2)`` float32 in the pixels
    of an image with ``stride`` pixels per grid cell (8: the working resolution)."""
    h, w = coords.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    flow = (coords - np.stack([xs, ys], axis=-1)) * stride
    return cv2.resize(flow.astype(np.float32), (w * stride, h * stride),
                      interpolation=cv2.INTER_LINEAR)


def texture_confidence(gray: np.ndarray, sigma: float) -> np.ndarray:
    """Confidence ``(H, W)`` float32 in [0, 1) from the smoothed gradient magnitude."""
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    mag = cv2.GaussianBlur(np.sqrt(gx * gx + gy * gy), (0, 0), 2.0)
    return 1.0 - np.exp(-((mag / sigma) ** 2))


def texture_of(features: dict[str, Tensor]) -> np.ndarray:
    """The ``(H, W)`` float32 texture confidence of a frame's :meth:`ClassicalMatcher.features`
    (kept in float16)."""
    return features["texture"].numpy().astype(np.float32)


def flow_confidence(fwd: np.ndarray, bwd: np.ndarray, a: np.ndarray, b: np.ndarray,
                    texture: np.ndarray, opt: ClassicalOptions) -> np.ndarray:
    """Confidence ``(H, W)`` float32 of the flow ``fwd`` from ``a`` to ``b``.

    ``bwd`` is the flow ``b -> a``; both ``(H, W, 2)`` in the pixels of ``a`` (at ``opt.scale``
    of the working size; ``fb_sigma`` is in working pixels).  Pixels that leave the image get 0.
    """
    mx, my, inside = flow_ends(fwd)
    loop = fwd + cv2.remap(bwd, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    warped = cv2.remap(b, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    photo = cv2.absdiff(warped, a).astype(np.float32)  # grey levels
    # the exponent in float32 throughout: (|fb| / fb_sigma)^2 + (photo / photo_sigma)^2
    arg = (loop[..., 0] ** 2 + loop[..., 1] ** 2) * np.float32(1 / (opt.fb_sigma * opt.scale) ** 2)
    arg += photo * photo * np.float32(1 / (255 * opt.photo_sigma) ** 2)
    conf = np.exp(-arg) * texture
    # confidences under 1e-4 carry nothing; cutting them keeps denormal floats (100x slower
    # arithmetic on x86) out of the BA
    return np.where(inside & (conf > 1e-4), conf, np.float32(0))


def pool_to_grid(flow: np.ndarray, conf: np.ndarray,
                 stride: int = BLOCKS.stride) -> tuple[np.ndarray, np.ndarray]:
    """Pool flow ``(H, W, 2)`` and confidence ``(H, W)`` onto the SLAM grid, ``stride`` x
    ``stride`` pixels per cell (8 at the working resolution).

    Returns target positions ``(h, w, 2)`` in grid pixels (confidence-weighted mean of the block's
    flow end points; the plain mean where the block has no confidence) and the block's mean
    confidence ``(h, w)``.
    """
    H, W = conf.shape
    s = stride
    h, w = H // s, W // s
    xs, ys = pixel_grid(H, W)
    end = np.stack([xs + flow[..., 0], ys + flow[..., 1]], axis=-1)

    def block_mean(x):  # exact 8x8 block means (INTER_AREA at an integer factor)
        return cv2.resize(x, (w, h), interpolation=cv2.INTER_AREA)

    c = block_mean(conf)
    weighted = block_mean(end * conf[..., None]) / np.maximum(c, 1e-6)[..., None]
    mean_end = np.where(c[..., None] > 1e-6, weighted, block_mean(end))
    target = (mean_end - (s - 1) / 2) / s
    return target.astype(np.float32), c.astype(np.float32)


class ClassicalMatcher(Matcher):
    """Weight-free matcher: DIS optical flow plus consistency checks (see module docstring)."""

    name = "classical"
    grid = BLOCKS  # flow pooled over 8x8 blocks: grid pixel u is the block centre 8u + 3.5

    def __init__(self, options: ClassicalOptions = ClassicalOptions(remeasure=1.0, scale=1.0)):
        if not options.settled:
            raise ValueError("the classical matcher needs settled options: "
                             "options.for_input(kind, depth, size) settles 'auto'")
        if options.preset not in PRESETS:
            raise ValueError(f"unknown DIS preset {options.preset!r}; use one of {sorted(PRESETS)}")
        self.options = options
        self._dis = cv2.DISOpticalFlow_create(PRESETS[options.preset])
        self._dis_back = cv2.DISOpticalFlow_create(PRESETS[options.preset])  # the other direction's
        self._pool: ThreadPoolExecutor | None = None  # made on first use
        # (id_i, id_j) -> (target (h, w, 2), weight (h, w), reprojection used (h, w, 2))
        self._cache: dict[tuple[int, int], tuple[Tensor, Tensor, Tensor]] = {}
        self._keys_of: dict[int, set[tuple[int, int]]] = {}  # frame id -> its keys in the cache

    def for_filling(self, scale: float) -> ClassicalMatcher:
        """This matcher, or one at ``scale`` times its flow resolution (a quarter of the working
        size at least): a frame between keyframes needs only its six pose parameters against
        two keyframes whose poses and depths are fixed."""
        if scale == 1.0:
            return self
        return ClassicalMatcher(dataclasses.replace(self.options, scale=max(self.options.scale * scale, 0.25)))

    @property
    def stride(self) -> int:
        """Flow pixels per grid cell."""
        return int(BLOCKS.stride * self.options.scale)

    def features(self, image: Tensor) -> dict[str, Tensor]:
        rgb = image.permute(1, 2, 0).contiguous().cpu().numpy()
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if self.options.scale != 1.0:
            H, W = gray.shape
            size = (W * self.stride // BLOCKS.stride, H * self.stride // BLOCKS.stride)
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        # gradients per pixel grow as the pixels shrink
        tex = texture_confidence(gray, self.options.texture_sigma / self.options.scale)
        # half precision: a confidence needs no more than float16's 3 digits, and a keyframe's
        # features are most of what the SLAM holds per keyframe (at 320x240: 77 KB of grey and
        # 154 KB of texture, not 307 KB; 555 keyframes at the end of the room's 4000-frame walk)
        return {"gray": torch.from_numpy(gray), "texture": torch.from_numpy(tex.astype(np.float16))}

    def motion(self, ref: dict[str, Tensor], new: dict[str, Tensor],
               state: np.ndarray | None = None) -> tuple[float, np.ndarray]:
        """Texture-weighted mean DIS flow from ``ref`` to ``new``, measured at half the working
        resolution or less (a keyframe decision needs no sub-pixel accuracy), and that flow as
        the state: given back with the next frame, it seeds that frame's flow
        (:func:`guided_flow`), so that DIS measures one frame's motion however far the camera
        has moved since ``ref``.  Unseeded, DIS loses track once the displacement outgrows its
        pyramid, and the motion seems to stop: on the rendered room's walk the value from
        keyframe 55 read 2.25 grid px at frame 60, then 1.2-2.4 while the true flow grew past
        4.6 and the camera went round its loop (frames 56-127 got no keyframe); seeded it grows
        with the motion.

        The motion is ``inf`` where the flow has lost track of ``new`` (:meth:`_lost_track`): a
        seed carries its flow on across a cut to another scene, where DIS then finds little to
        add, and the motion would read small."""
        shrink = max(self.stride // (BLOCKS.stride // 2), 1)

        def small(x):
            if shrink == 1:
                return x
            return cv2.resize(x, (x.shape[1] // shrink, x.shape[0] // shrink), interpolation=cv2.INTER_AREA)

        a, b = small(ref["gray"].numpy()), small(new["gray"].numpy())
        flow = _flow(self._dis, a, b) if state is None else guided_flow(self._dis, a, b, state)
        w = small(texture_of(ref))
        if self._lost_track(a, b, flow, w, texture_of(new)):
            return math.inf, flow
        mag = np.linalg.norm(flow, axis=-1)
        return float((mag * w).sum() / max(w.sum(), 1e-6)) * shrink / self.stride, flow

    def _lost_track(self, a: np.ndarray, b: np.ndarray, flow: np.ndarray, texture_a: np.ndarray,
                    texture_b: np.ndarray) -> bool:
        """Whether ``flow`` from grey image ``a`` to ``b`` explains less than ``follow_min`` of
        ``a``'s ``texture_a`` (:func:`explained_share`).  A frame ``b`` that holds less than that
        share of ``a``'s texture (``texture_b``, at any resolution: blank, dark, blurred) is not
        judged: nothing in it could explain ``a``, and it is not another scene."""
        floor = self.options.follow_min
        if floor <= 0 or texture_b.mean() < floor * texture_a.mean():
            return False
        return explained_share(a, b, flow, texture_a, 255 * self.options.photo_sigma) < floor

    def _both(self, first, second):
        """``first()`` and ``second()``, on two threads when torch may use more than one (OpenCV
        and numpy release the GIL; each direction has its own DIS instance)."""
        if torch.get_num_threads() < 2:
            return first(), second()
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1)
        later = self._pool.submit(second)
        return first(), later.result()

    def _measure(self, fa, fb, init_ab: np.ndarray, init_ba: np.ndarray):
        """Both directions of one frame pair, seeded with the predicted flows ``(H, W, 2)``:
        ``((target_ab, weight_ab), (target_ba, weight_ba))``; the two directions run side by
        side (:meth:`_both`)."""
        a = fa["gray"].numpy()
        b = match_exposure(a, fb["gray"].numpy(), init_ab)
        fwd, bwd = self._both(lambda: guided_flow(self._dis, a, b, init_ab),
                              lambda: guided_flow(self._dis_back, b, a, init_ba))

        def pooled(f, r, x, y, tex):
            conf = flow_confidence(f, r, x, y, tex, self.options)
            target, weight = pool_to_grid(f, conf, self.stride)
            return torch.from_numpy(target), torch.from_numpy(weight)

        return self._both(lambda: pooled(fwd, bwd, a, b, texture_of(fa)),
                          lambda: pooled(bwd, fwd, b, a, texture_of(fb)))

    def _stale(self, key: tuple[int, int], coords: Tensor) -> bool:
        entry = self._cache.get(key)
        if entry is None:
            return True
        d = coords.cpu() - entry[2]
        moved = torch.hypot(d[..., 0], d[..., 1]).mean()
        return bool(moved > self.options.remeasure)

    def _forget(self, gone: set[int]) -> None:
        """Drop the measurements of frames ``gone`` from the buffer (removed keyframes, filled
        frames): they never come back."""
        for f in gone:
            for key in list(self._keys_of.get(f, ())):
                self._drop(key)
            self._keys_of.pop(f, None)

    def _drop(self, key: tuple[int, int]) -> None:
        self._cache.pop(key, None)
        for f in key:
            if f in self._keys_of:
                self._keys_of[f].discard(key)

    def forget_pairs(self, buffer, before: int, keep_within: int) -> None:
        """Drop the measurements the SLAM will not ask for again (:meth:`Matcher.forget_pairs`):
        without this the cache holds every pair ever measured (24 KB a pair at 320x240; 2252
        directed pairs, 51.5 MB, at the end of the room's 1000-frame walk, 3x the global BA's edges)."""
        slot = {f: k for k, f in enumerate(buffer.frame_ids[: buffer.n].tolist())}
        old = [f for f, k in slot.items() if k < before and f in self._keys_of]
        for f in old:
            for key in list(self._keys_of[f]):
                a, b = slot.get(key[0]), slot.get(key[1])
                if a is not None and b is not None and abs(a - b) > keep_within:
                    self._drop(key)

    def match(self, buffer, ii: Tensor, jj: Tensor, coords: Tensor) -> Correspondences:
        ids = buffer.frame_ids[: buffer.n].tolist()
        self._forget(set(self._keys_of) - set(ids))
        edges = list(zip(ii.tolist(), jj.tolist()))
        keys = [(ids[i], ids[j]) for i, j in edges]
        given = {e: coords[k].cpu() for k, e in enumerate(edges)}
        pairs = {tuple(sorted(e)) for e, key in zip(edges, keys) if self._stale(key, given[e])}
        for i, j in sorted(pairs):
            LOG.debug("measuring frames %d and %d", ids[i], ids[j], extra={"event": "edge_measured"})
            c = {}
            for e in ((i, j), (j, i)):
                if e not in given:
                    rep = buffer.reproject(torch.tensor([e[0]]), torch.tensor([e[1]]))
                    given[e] = rep.coords[0].cpu()
                c[e] = given[e]
            ab, ba = self._measure(buffer.features_of(i), buffer.features_of(j),
                                   upsample_flow(c[(i, j)].numpy(), self.stride),
                                   upsample_flow(c[(j, i)].numpy(), self.stride))
            # copies: a view of the batch of coordinates would keep the whole batch alive
            self._cache[(ids[i], ids[j])] = (*ab, c[(i, j)].clone())
            self._cache[(ids[j], ids[i])] = (*ba, c[(j, i)].clone())
            for f in (ids[i], ids[j]):
                self._keys_of.setdefault(f, set()).update({(ids[i], ids[j]), (ids[j], ids[i])})
        targets = torch.stack([self._cache[k][0] for k in keys]).to(coords)
        conf = torch.stack([self._cache[k][1] for k in keys]).to(coords)
        weights = conf[..., None].expand(*conf.shape, 2).contiguous()
        # one value for every pixel: a view, not E x h x w copies of it
        damping = torch.full((1,) * conf.dim(), self.options.damping, dtype=coords.dtype,
                             device=coords.device).expand(conf.shape)
        return Correspondences(targets, weights, damping)
