"""The SLAM loop: motion filter and frontend over the stream, then global BA and filling."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..config.options import BAOptions, Config
from ..errors import InputError
from ..eval.profile import StageMeter, StageRecord
from ..geometry import se3
from ..geometry.grid import Grid
from ..matchers.base import Matcher
from .backend import global_ba
from .buffer import KeyframeBuffer
from .features import RESIDENT, FeatureStore
from .calibration import FocalCalibrator, FocalEstimate, estimates_focal
from .filler import fill_trajectory
from .frontend import Frontend
from .graph import FactorGraph
from .motion_filter import MotionFilter
from .quality import FrameQuality
from .registration import SparseRegistrar

LOG = logging.getLogger("lgu_recon")

Tensor = torch.Tensor
Progress = Callable[[str, int, int], None]

FILL_CHUNK = 16
INITIAL_SLOTS = 64  # keyframe buffer slots to start with; it grows by doubling
UNORDERED_SHARE = 0.2
"""Where this share of a segment's placed frames (and at least 3) are keyframes whose features
match an earlier keyframe better than the one just before them, or in-between frames far from
where interpolation in time puts them, the input is reported as out of order: in-order photos
are placed against their neighbours, and an in-order video moves smoothly between keyframes."""


@dataclass
class SlamResult:
    """What tracking produced, for every input frame and for the keyframes."""

    poses_c2w: np.ndarray  # (N, 7) camera-to-world [t, qxyzw] of every input frame (NaN: not placed here)
    keyframes: np.ndarray  # (K,) indices of the keyframes in the input sequence
    keyframe_poses_c2w: np.ndarray  # (K, 7)
    keyframe_disps: Tensor  # (K, h, w) inverse depth on the 1/8 grid
    grid: Grid  # the matcher's grid, on which keyframe_disps live
    metric: bool  # True when sensor depth fixed the scale
    quality: list[FrameQuality]  # (N,) how each input frame was placed, in every segment
    segment: int = 0  # which segment this is (0: the one with the most frames)
    backend_edges: int = 0
    focal: FocalEstimate | None = None  # where the focal was estimated: the one used throughout

    @property
    def placed(self) -> np.ndarray:
        """``(N,) bool``: the frames placed in this segment (the others have NaN poses)."""
        return np.array([q.segment == self.segment for q in self.quality], dtype=bool)


def sensor_disparity(depth: np.ndarray | None, grid: Grid, device, dtype) -> Tensor | None:
    """Inverse depth ``(h, w)`` on ``grid`` from metric depth ``(H, W)`` (0 = invalid): the mean
    inverse depth of the valid pixels in the box of each grid pixel, 0 where under half are valid
    (:meth:`~lgu_recon.geometry.grid.Grid.pool`)."""
    if depth is None:
        return None
    d = torch.as_tensor(depth, dtype=dtype, device=device)
    valid = d > 0
    inv = torch.where(valid, 1.0 / d.clamp(min=1e-6), torch.zeros_like(d))
    return grid.pool(inv, valid)


def _warn_if_unordered(start: int, end: int, keyframes: int, jumped: list[int],
                       filled: dict[int, FrameQuality]) -> None:
    """Warn when frames ``start..end-1`` look out of order (see :data:`UNORDERED_SHARE`)."""
    jumped = sorted(jumped + [start + i for i, q in filled.items() if q.status == "registered"])
    placed = keyframes + sum(q.status != "lost" for q in filled.values())
    if len(jumped) >= max(3, UNORDERED_SHARE * placed):
        LOG.warning("frames %d-%d look out of order: %d of the %d placed were not where the frames "
                    "around them predict (frames %s); if they are photos, name them in the order "
                    "they were taken; if a video, it may be edited", start, end - 1, len(jumped),
                    placed, ", ".join(map(str, jumped[:10])) + (", ..." if len(jumped) > 10 else ""),
                    extra={"event": "unordered"})


class Slam:
    """Runs LGU-SLAM's tracking structure with any :class:`Matcher` on a frame sequence."""

    def __init__(self, cfg: Config, matcher: Matcher, *, device: str = "cpu"):
        self.cfg, self.matcher, self.device = cfg, matcher, torch.device(device)
        tr = cfg.tracking
        self.ba = BAOptions(huber=tr.huber, depth_weight=tr.depth_weight,
                            depth_gate=tr.depth_gate, sensor=cfg.sensor)

    def run(self, seq, progress: Progress | None = None,
            meter: StageMeter | None = None) -> list[SlamResult]:
        """Track ``seq`` (an :class:`lgu_recon.io.frames.Sequence`): one result per segment, the
        segment with the most placed frames first.  ``meter`` records the stages ``tracking``
        (input frames), ``global_ba`` (keyframes) and ``filling`` (frames between keyframes).

        A segment ends where ``tracking.cut_after`` keyframe candidates in a row can neither be
        tracked nor relocalised (a cut, or the camera moved where the map does not reach), or
        where its last ``cut_after`` or more frames could not be placed in it; the next segment
        starts, with a fresh map, at the first of them.
        """
        tr = self.cfg.tracking
        n_frames = len(seq)
        if n_frames < tr.warmup:
            raise InputError(f"{seq.source}: {n_frames} frames selected but the warm-up needs "
                             f"{tr.warmup}; select more frames (--start/--end/--stride) or lower "
                             "tracking.warmup")
        kind = self.cfg.input.kind_of(seq.kind)
        if kind == "photos":
            LOG.info("the %d images are photos (%s): every one is a keyframe candidate", n_frames,
                     "no capture times" if seq.timestamp_source == "frame index"
                     else "frames 0.5 s or more apart")
        def image(k: int) -> Tensor:  # read again at each use: the frames are not all held
            return torch.from_numpy(np.ascontiguousarray(seq[k].image)).permute(2, 0, 1)

        registrar = (SparseRegistrar(self.matcher.grid, image, valid=seq.valid)
                     if tr.sparse_fallback else None)

        quality: list[FrameQuality] = [FrameQuality("lost", None)] * n_frames
        meter = StageMeter() if meter is None else meter
        results: list[SlamResult] = []
        start = 0
        while start < n_frames:
            res, start = self._segment(seq, image, start, len(results), kind, registrar, quality,
                                       meter, progress)
            if res is not None:
                results.append(res)
        if not results:
            raise InputError(f"{seq.source}: the camera never moves: no frame moved more than "
                             f"{tr.filter_thresh} grid px from the first; check the input or lower "
                             "tracking.filter_thresh")
        order = sorted(range(len(results)), key=lambda i: -int(results[i].placed.sum()))
        renumber = {old: new for new, old in enumerate(order)}
        for k, q in enumerate(quality):
            if q.segment >= 0:
                quality[k] = replace(q, segment=renumber[q.segment])
        return [replace(results[i], segment=renumber[i]) for i in order]

    def _track(self, seq, image: Callable[[int], Tensor], start: int, buffer: KeyframeBuffer,
               frontend: Frontend, motion: MotionFilter, record: StageRecord,
               progress: Progress | None) -> int:
        """The frontend over frames ``start ..`` until the end or a cut (``tracking.cut_after``
        keyframe candidates in a row that cannot be placed); returns the first frame after the
        segment and counts the frames it looked at in ``record.frames``."""
        tr = self.cfg.tracking
        n_frames = len(seq)
        lost_run: list[int] = []
        for k in range(start, n_frames):
            record.frames += 1
            frame = seq[k]
            feats = self.matcher.features(image(k))
            candidate = motion(feats)
            if candidate:
                sens = sensor_disparity(frame.depth, buffer.grid, self.device, buffer.dtype)
                slot = buffer.append(k, float(frame.timestamp), feats, sens)
                frontend.init_new_keyframe(slot)
                if frontend(confirm=candidate == "unfollowed") == "lost":  # the next frames move from the last placed keyframe
                    motion.reset(buffer.features_of(buffer.n - 1))
                    lost_run.append(k)
                else:
                    lost_run = []
                if len(lost_run) >= tr.cut_after:
                    end = lost_run[0]
                    frontend.lost = [f for f in frontend.lost if f < end]
                    LOG.warning("frames %d-%d: %d keyframe candidates in a row cannot be placed "
                                "(a cut?); a new segment starts at frame %d", lost_run[0], k,
                                len(lost_run), end, extra={"event": "segment_started"})
                    return end
            if progress:
                progress("tracking", k + 1, n_frames)
        return n_frames

    def _segment(self, seq, image: Callable[[int], Tensor], start: int, segment: int, kind: str,
                 registrar: SparseRegistrar | None, quality: list[FrameQuality],
                 meter: StageMeter, progress: Progress | None) -> tuple[SlamResult | None, int]:
        """Track from frame ``start`` until the end or a cut; fills ``quality`` for the frames it
        covers and returns its result (None when it holds under two keyframes: its frames stay
        lost) and the first frame after it."""
        tr = self.cfg.tracking
        n_frames = len(seq)
        metric = bool(seq.has_depth)
        dtype = torch.float32
        buffer = KeyframeBuffer(INITIAL_SLOTS, seq.size, torch.as_tensor(seq.intrinsics),
                                self.matcher.grid, device=self.device, dtype=dtype, valid=seq.valid,
                                features=FeatureStore(max(RESIDENT, 2 * tr.frontend_window)))
        graph = FactorGraph(buffer, self.matcher, max_factors=tr.max_factors, ba=self.ba)
        calibrator = (FocalCalibrator(self.cfg.calibration, buffer, photos=kind == "photos")
                      if estimates_focal(self.cfg.calibration, seq.calibration.nominal) else None)
        frontend = Frontend(graph, tr, registrar, calibrator,
                            keep_pairs=self.cfg.backend.radius if self.cfg.backend.enabled else -1)
        motion = MotionFilter(self.matcher, -1.0 if kind == "photos" else tr.filter_thresh)

        with meter.stage("tracking") as tracking:
            end = self._track(seq, image, start, buffer, frontend, motion, tracking, progress)
            if buffer.n >= 2 and not frontend.initialized:
                frontend.initialize()
        if buffer.n < 2:
            LOG.info("frames %d-%d: under two keyframes, no segment; they are lost", start, end - 1)
            return None, max(end, start + 1)

        with meter.stage("global_ba", frames=buffer.n):
            edges, residuals, fit = 0, [None] * buffer.n, graph.focal_fit
            if self.cfg.backend.enabled:
                edges, residuals, fit = global_ba(
                    buffer, self.matcher, self.cfg.backend, tr.beta, tr.proximity_max_flow, self.ba,
                    normalize=not metric,
                    progress=(lambda d, n: progress("global BA", d, n)) if progress else None,
                    free_focal=calibrator and calibrator.cfg.free)
            elif not metric:
                buffer.normalize()
            if calibrator is not None and fit is not None:
                calibrator.log_std = float(fit.log_std.max())
            # no pair of keyframes is measured again (the filler measures frames against them):
            # their measurements would stay through the filling (24 KB a global-BA edge)
            self.matcher.forget_pairs(buffer, buffer.n, -1)

        with meter.stage("filling", frames=end - start - buffer.n):
            # photos keep the tracking matcher: their flow spans wide baselines
            fill = self.matcher.for_filling(self.cfg.filler.flow_scale) if kind == "video" else self.matcher
            if fill is not self.matcher:  # the keyframes' features as the filler measures them
                buffer.refeature(lambda f: fill.features(image(f)))
            w2c, filled = fill_trajectory(
                buffer, fill, [(k, float(seq.timestamps[k])) for k in range(start, end)],
                lambda k: (image(k), sensor_disparity(seq[k].depth, buffer.grid, self.device, dtype)),
                iters=self.cfg.filler.iters, tolerance=self.cfg.filler.tolerance, ba=self.ba, chunk=FILL_CHUNK,
                skip=set(frontend.lost), trusted=frontend.trusted, registrar=registrar,
                min_agreement=tr.min_agreement,
                progress=(lambda d, n: progress("filling", d, n)) if progress else None)

        n = buffer.n
        _warn_if_unordered(start, end, n, frontend.jumped, filled)
        keyframe_slot = {f: slot for slot, f in enumerate(buffer.frame_ids[:n].tolist())}
        for idx, k in enumerate(range(start, end)):
            if idx in filled:
                q = filled[idx]
            elif k in keyframe_slot:
                q = FrameQuality("keyframe", frontend.frame_confidence.get(k), frontend.registered.get(k, 0),
                                 residual=residuals[keyframe_slot[k]])
            else:
                q = FrameQuality("lost", None, 0)
            quality[k] = q if q.status == "lost" else replace(q, segment=segment)
        tail = end
        while tail > start and quality[tail - 1].status == "lost":
            tail -= 1
        if end - tail >= tr.cut_after and tail > start:  # the frames after a cut were never
            LOG.warning("frames %d-%d cannot be placed in the map of frames %d-%d (a cut?); a new "
                        "segment starts at frame %d", tail, end - 1, start, tail - 1, tail,
                        extra={"event": "segment_started"})
            end = tail  # keyframe candidates (the motion filter saw little motion): track them anew
        c2w = np.full((n_frames, 7), np.nan)
        c2w[start:end] = se3.inv(w2c[:end - start].double()).cpu().numpy()
        return SlamResult(
            poses_c2w=c2w,
            keyframes=buffer.frame_ids[:n].cpu().numpy(),
            keyframe_poses_c2w=se3.inv(buffer.poses[:n].double()).cpu().numpy(),
            keyframe_disps=buffer.disps[:n].clone(),
            grid=buffer.grid,
            metric=metric,
            quality=quality,
            segment=segment,
            backend_edges=edges,
            focal=None if calibrator is None else calibrator.estimate(),
        ), end
