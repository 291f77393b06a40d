"""The frontend: warm-up initialisation and local BA over a sliding window of keyframes."""

from __future__ import annotations

import torch

from ..config.options import TrackingConfig
from ..geometry import se3
from .buffer import KeyframeBuffer
from .graph import FactorGraph


def predict_pose(buffer: KeyframeBuffer, k: int, model: str) -> torch.Tensor:
    """Initial world-to-camera pose ``(7,)`` of new slot ``k`` from the slots before it.

    ``constant_velocity`` extrapolates the motion between the two previous keyframes in time;
    ``static`` repeats the previous pose.
    """
    prev = buffer.poses[k - 1]
    if model == "static" or k < 2:
        return prev.clone()
    dt_prev = float(buffer.tstamps[k - 1] - buffer.tstamps[k - 2])
    dt = float(buffer.tstamps[k] - buffer.tstamps[k - 1])
    if dt_prev <= 0:
        return prev.clone()
    vel = se3.log(se3.compose(prev, se3.inv(buffer.poses[k - 2])))
    return se3.retr(vel * (dt / dt_prev), prev)


class Frontend:
    """DROID-SLAM's frontend policy over a :class:`FactorGraph`."""

    def __init__(self, graph: FactorGraph, cfg: TrackingConfig):
        self.graph, self.buffer, self.cfg = graph, graph.buffer, cfg
        self.initialized = False

    def init_new_keyframe(self, k: int) -> None:
        """Pose and depth guess for a just-appended slot ``k``."""
        buf = self.buffer
        if not self.initialized or k == 0:
            return
        buf.poses[k] = predict_pose(buf, k, self.cfg.motion_model)
        buf.disps[k] = buf.disps[max(k - self.cfg.depth_init_window, 0):k].mean()
        sens = buf.disps_sens[k]
        buf.disps[k] = torch.where(sens > 0, sens, buf.disps[k])

    def __call__(self) -> bool:
        """Process the newest keyframe; returns False if it was removed as redundant."""
        if not self.initialized:
            if self.buffer.n >= self.cfg.warmup:
                self.initialize()
            return True
        return self._update()

    def initialize(self) -> None:
        """Warm-up over every frame so far: neighbourhood edges, BA, proximity edges, BA."""
        g, cfg, buf = self.graph, self.cfg, self.buffer
        n = buf.n
        sens = buf.disps_sens[:n]
        buf.disps[:n] = torch.where(sens > 0, sens, buf.disps[:n])
        g.add_neighborhood_factors(0, n, r=cfg.init_radius)
        for _ in range(cfg.init_iters):
            g.update(1, inactive_margin=cfg.inactive_margin)
        g.add_proximity_factors(0, 0, rad=cfg.init_proximity_radius, nms=cfg.init_proximity_nms,
                                beta=cfg.beta, thresh=cfg.frontend_thresh,
                                max_flow=cfg.proximity_max_flow, remove=False)
        for _ in range(cfg.init_iters):
            g.update(1, inactive_margin=cfg.inactive_margin)
        g.remove_factors(g.ii < n - cfg.init_keep, store=True)
        self.initialized = True

    def _update(self) -> bool:
        g, cfg, buf = self.graph, self.cfg, self.buffer
        t1 = buf.n
        g.remove_factors(g.age > cfg.max_age, store=True)
        g.add_proximity_factors(max(t1 - cfg.frontend_sources, 0), max(t1 - cfg.frontend_window, 0),
                                rad=cfg.frontend_radius, nms=cfg.frontend_nms, beta=cfg.beta,
                                thresh=cfg.frontend_thresh, max_flow=cfg.proximity_max_flow,
                                remove=True)
        for _ in range(cfg.iters1):
            g.update(None, None, inactive_margin=cfg.inactive_margin)
        if t1 < 3:
            return True
        ii = torch.tensor([t1 - 3], device=buf.device)
        d = buf.distance(ii, ii + 1, cfg.beta)
        if float(d) < cfg.keyframe_thresh:
            g.remove_keyframe(t1 - 2)
            buf.remove(t1 - 2)
            return False
        for _ in range(cfg.iters2):
            g.update(None, None, inactive_margin=cfg.inactive_margin)
        return True
