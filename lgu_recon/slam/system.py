"""The SLAM loop: motion filter and frontend over the stream, then global BA and filling."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..config.options import BAOptions, Config
from ..errors import InputError
from ..geometry import se3
from ..geometry.grid import Grid
from ..matchers.base import Matcher
from .backend import global_ba
from .buffer import KeyframeBuffer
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


@dataclass
class SlamResult:
    """What tracking produced, for every input frame and for the keyframes."""

    poses_c2w: np.ndarray  # (N, 7) camera-to-world [t, qxyzw] of every input frame
    keyframes: np.ndarray  # (K,) indices of the keyframes in the input sequence
    keyframe_poses_c2w: np.ndarray  # (K, 7)
    keyframe_disps: Tensor  # (K, h, w) inverse depth on the 1/8 grid
    grid: Grid  # the matcher's grid, on which keyframe_disps live
    metric: bool  # True when sensor depth fixed the scale
    quality: list[FrameQuality]  # (N,) how each frame was placed
    timings: dict[str, float] = field(default_factory=dict)
    backend_edges: int = 0

    @property
    def placed(self) -> np.ndarray:
        """``(N,) bool``: the frames that have a pose (not lost)."""
        return np.array([q.status != "lost" for q in self.quality], dtype=bool)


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


class Slam:
    """Runs LGU-SLAM's tracking structure with any :class:`Matcher` on a frame sequence."""

    def __init__(self, cfg: Config, matcher: Matcher, *, device: str = "cpu"):
        self.cfg, self.matcher, self.device = cfg, matcher, torch.device(device)
        tr = cfg.tracking
        self.ba = BAOptions(huber=tr.huber)

    def run(self, seq, progress: Progress | None = None) -> SlamResult:
        """Track ``seq`` (an :class:`lgu_recon.io.frames.Sequence`)."""
        tr = self.cfg.tracking
        n_frames = len(seq)
        if n_frames < tr.warmup:
            raise InputError(f"{seq.source}: {n_frames} frames selected but the warm-up needs "
                             f"{tr.warmup}; select more frames (--start/--end/--stride) or lower "
                             "tracking.warmup")
        metric = bool(seq.has_depth)
        dtype = torch.float32
        buffer = KeyframeBuffer(n_frames + FILL_CHUNK, seq.size, torch.as_tensor(seq.intrinsics),
                                self.matcher.grid, device=self.device, dtype=dtype)
        graph = FactorGraph(buffer, self.matcher, max_factors=tr.max_factors, ba=self.ba)
        registrar = (SparseRegistrar(seq.intrinsics, buffer.grid) if tr.sparse_fallback else None)
        frontend = Frontend(graph, tr, registrar)
        kind = seq.kind if self.cfg.input.kind == "auto" else self.cfg.input.kind
        if kind == "photos":
            LOG.info("the %d images are photos (%s): every one is a keyframe candidate", n_frames,
                     "no capture times" if seq.timestamp_source == "frame index"
                     else "frames 0.5 s or more apart")
        motion = MotionFilter(self.matcher, -1.0 if kind == "photos" else tr.filter_thresh)
        timings: dict[str, float] = {}
        images = []

        t = time.perf_counter()
        for k, frame in enumerate(seq):
            image = torch.from_numpy(np.ascontiguousarray(frame.image)).permute(2, 0, 1)
            images.append(image)
            feats = self.matcher.features(image)
            if motion(feats):
                sens = sensor_disparity(frame.depth, buffer.grid, self.device, dtype)
                slot = buffer.append(k, float(frame.timestamp), image, feats, sens)
                frontend.init_new_keyframe(slot)
                if frontend() == "lost":  # the next frames move from the last placed keyframe
                    motion.reset(buffer.features_of(buffer.n - 1))
            if progress:
                progress("tracking", k + 1, n_frames)
        if buffer.n < 2:
            raise InputError(f"{seq.source}: the camera never moves: no frame moved more than "
                             f"{tr.filter_thresh} grid px from the first; check the input or lower "
                             "tracking.filter_thresh")
        if not frontend.initialized:
            frontend.initialize()
        timings["tracking"] = time.perf_counter() - t

        t = time.perf_counter()
        edges = 0
        if self.cfg.backend.enabled:
            edges = global_ba(buffer, self.matcher, self.cfg.backend, tr.beta, tr.proximity_max_flow,
                              self.ba,
                              normalize=not metric,
                              progress=(lambda d, n: progress("global BA", d, n)) if progress else None)
        elif not metric:
            buffer.normalize()
        timings["global_ba"] = time.perf_counter() - t

        t = time.perf_counter()
        frames = [(k, float(ts), images[k]) for k, ts in enumerate(seq.timestamps)]
        w2c, filled = fill_trajectory(
            buffer, self.matcher, frames, iters=self.cfg.filler.iters, ba=self.ba, chunk=FILL_CHUNK,
            skip=set(frontend.lost), trusted=frontend.trusted, registrar=registrar,
            min_agreement=tr.min_agreement,
            progress=(lambda d, n: progress("filling", d, n)) if progress else None)
        timings["filling"] = time.perf_counter() - t

        n = buffer.n
        keyframe_ids = set(buffer.frame_ids[:n].tolist())
        quality = []
        for k in range(n_frames):
            if k in filled:
                quality.append(filled[k])
            elif k in keyframe_ids:
                quality.append(FrameQuality("keyframe", frontend.frame_confidence.get(k),
                                            frontend.registered.get(k, 0)))
            else:
                quality.append(FrameQuality("lost", None, 0))
        c2w = se3.inv(w2c.double())
        return SlamResult(
            poses_c2w=c2w.cpu().numpy(),
            keyframes=buffer.frame_ids[:n].cpu().numpy(),
            keyframe_poses_c2w=se3.inv(buffer.poses[:n].double()).cpu().numpy(),
            keyframe_disps=buffer.disps[:n].clone(),
            grid=buffer.grid,
            metric=metric,
            quality=quality,
            timings=timings,
            backend_edges=edges,
        )
