"""The frontend: warm-up initialisation and local BA over a sliding window of keyframes, with
every keyframe checked and, where dense tracking fails, placed by sparse features or marked lost."""

from __future__ import annotations

import logging

import torch

from ..config.options import TrackingConfig
from ..geometry import se3
from .buffer import KeyframeBuffer
from .calibration import INLIERS, RESIDUAL, TWO_VIEW_PX, FocalCalibrator
from .graph import FactorGraph
from .registration import SparseRegistrar, camera_matrix

LOG = logging.getLogger("lgu_recon")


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


def preceding(k: int, skip: int, count: int) -> list[int]:
    """Up to ``count`` slots before slot ``k``, newest first, after skipping the ``skip`` newest."""
    return list(range(k - 1 - skip, max(k - 1 - skip - count, -1), -1))


class Frontend:
    """DROID-SLAM's frontend policy over a :class:`FactorGraph`, with a check on every keyframe.

    A keyframe whose edges' confidence falls under ``min_confidence`` of the accepted keyframes'
    median is checked against its SIFT matches with the keyframe before it; if its pose does not
    explain them, it had no usable prediction: the state is rolled back, the keyframe is placed by sparse
    features (``registrar``) and tracked again, and it is kept if the tracked pose explains at least
    ``min_agreement`` of its verified SIFT matches with the keyframe that placed it (dense
    confidence alone is no test there: a wider baseline overlaps less); otherwise it is removed and
    its frame marked lost (``lost``).  The warm-up is checked against the SIFT matches of consecutive
    keyframes and, where they disagree, placed by features and optimised again.

    With a ``calibrator`` the focal is estimated (:mod:`lgu_recon.slam.calibration`): short
    warm-ups try each focal hypothesis, the full warm-up runs with the best, and the focal is
    then free in the BA until ``frontend_keyframes`` keyframes after the warm-up.
    """

    def __init__(self, graph: FactorGraph, cfg: TrackingConfig, registrar: SparseRegistrar | None = None,
                 calibrator: FocalCalibrator | None = None, keep_pairs: int = -1):
        self.graph, self.buffer, self.cfg = graph, graph.buffer, cfg
        # pairs of slots at most this far apart keep their measurements behind the horizon
        # (the global BA's temporal neighbours; -1: none, there is no global BA)
        self.keep_pairs = keep_pairs
        self.registrar = registrar
        self.calibrator = calibrator
        self.initialized = False
        self.confidences: list[float] = []  # edge confidence of each accepted keyframe, in order
        self.frame_confidence: dict[int, float] = {}  # the same by input index
        self.lost: list[int] = []  # input indices of the frames marked lost
        self.registered: dict[int, int] = {}  # input index -> verified matches, placed by features
        self.jumped: list[int] = []  # input indices placed against a keyframe other than the one before

    def init_new_keyframe(self, k: int) -> None:
        """Pose and depth guess for a just-appended slot ``k``."""
        buf = self.buffer
        if not self.initialized or k == 0:
            return
        buf.poses[k] = predict_pose(buf, k, self.cfg.motion_model)
        buf.seed_disps(k, buf.disps[max(k - self.cfg.depth_init_window, 0):k].mean().expand_as(buf.disps[k]))

    def __call__(self, confirm: bool = False) -> str:
        """Process the newest keyframe: ``"pending"`` (warm-up not done), ``"kept"``,
        ``"redundant"`` (removed: too close to its neighbour) or ``"lost"`` (removed: it could
        not be placed).  With ``confirm`` (the motion filter's flow lost track of it) its
        tracked pose is checked against its SIFT matches whatever its confidence; in the
        warm-up, before it has a pose, it must share verified SIFT matches with the keyframe
        before it."""
        if not self.initialized:
            if confirm and self._shares_nothing(self.buffer.n - 1):
                self._lose(self.buffer.n - 1, "the flow from the last keyframe lost track of it "
                                              "and too few SIFT matches verify a pose between them")
                return "lost"
            if self.buffer.n >= self.cfg.warmup:
                self.initialize()
            return "pending"
        return self._update(confirm)

    def _shares_nothing(self, k: int) -> bool:
        """Whether slot ``k`` has too few verified SIFT matches with the slot before it for any
        pose (a warm-up slot has none yet to check); False without a registrar to tell."""
        reg = self.registrar
        if reg is None or k == 0:
            return False
        K = camera_matrix(self.buffer.working_intrinsics())
        return reg.inliers(self.buffer, k - 1, k, K, reg.options.ransac_px) < reg.options.min_inliers

    def _frame(self, k: int) -> int:
        return int(self.buffer.frame_ids[k])

    def _reference(self) -> float | None:
        """The median edge confidence of the last 20 accepted keyframes (None before 3)."""
        if len(self.confidences) < 3:
            return None
        return float(torch.tensor(self.confidences[-20:]).median())

    def trusted(self, confidence: float | None) -> bool:
        """Whether an edge confidence is good enough compared with the accepted keyframes'."""
        ref = self._reference()
        return confidence is None or ref is None or confidence >= self.cfg.min_confidence * ref

    def initialize(self) -> None:
        """Warm-up over every frame so far: neighbourhood edges, BA, proximity edges, BA; then the
        check against sparse features (see the class docstring)."""
        g, buf = self.graph, self.buffer
        state = buf.snapshot(), g.snapshot()
        if self.calibrator is not None:
            self._choose_focal(state)
        self._warm_up()
        if self.registrar is not None and not self._warm_up_agrees():
            LOG.info("warm-up: the dense estimate disagrees with the SIFT matches of its keyframes; "
                     "placing them by features", extra={"event": "warmup_placed_by_features"})
            buf.restore(state[0])
            g.restore(state[1])
            self._place_warm_up()
            self._warm_up()
            if not self._warm_up_agrees():
                LOG.warning("the first %d keyframes disagree with their SIFT matches even after "
                            "placing them by features; their poses may be wrong", buf.n)
        for k in range(buf.n):
            self._accept(k, g.confidence(k))
        self.initialized = True
        if self.calibrator is not None:
            g.free_focal = self.calibrator.cfg.free

    def _choose_focal(self, state) -> None:
        """Score each focal hypothesis (:mod:`lgu_recon.slam.calibration`) and give the buffer the
        best: for video by a short warm-up from ``state`` (restored after each), for photos by
        the warm-up keyframes' SIFT matches."""
        g, buf, cal = self.graph, self.buffer, self.calibrator
        if cal.photos and self.registrar is not None:
            pairs = [(a, b) for a in range(buf.n) for b in range(a + 1, min(a + 3, buf.n))]
            for focal in cal.hypotheses():
                K = camera_matrix(cal.camera(focal))
                cal.record(focal, sum(self.registrar.inliers(buf, a, b, K, TWO_VIEW_PX)
                                       for a, b in pairs),
                           INLIERS)
        else:
            for focal in cal.hypotheses():
                cal.set_focal(focal)
                cal.record(focal, self._warm_up(cal.cfg.search_iters), RESIDUAL)
                buf.restore(state[0])
                g.restore(state[1])
        cal.set_focal(cal.best())

    def _warm_up(self, iters: int | None = None) -> float | None:
        """Neighbourhood edges, BA, proximity edges, BA (``iters`` updates each, default
        ``init_iters``); returns the residual of the edges before all but the newest become
        inactive (:meth:`FactorGraph.residual`)."""
        g, cfg, buf = self.graph, self.cfg, self.buffer
        n = buf.n
        iters = cfg.init_iters if iters is None else iters
        buf.seed_disps(slice(0, n), buf.disps[:n])
        g.add_neighborhood_factors(0, n, r=cfg.init_radius)
        for _ in range(iters):
            g.update(1, inactive_margin=cfg.inactive_margin)
        g.add_proximity_factors(0, 0, rad=cfg.init_proximity_radius, nms=cfg.init_proximity_nms,
                                beta=cfg.beta, thresh=cfg.frontend_thresh,
                                max_flow=cfg.proximity_max_flow, remove=False)
        for _ in range(iters):
            g.update(1, inactive_margin=cfg.inactive_margin)
        residual = g.residual()
        g.remove_factors(g.ii < n - cfg.init_keep, store=True)
        return residual

    def _warm_up_agrees(self) -> bool:
        reg, buf = self.registrar, self.buffer
        for k in range(1, buf.n):
            share, inliers = reg.agreement(buf, k - 1, k)
            if inliers >= reg.options.min_inliers and share < self.cfg.min_agreement:
                LOG.info("warm-up: keyframes %d-%d: the estimate explains %.0f %% of %d verified "
                         "SIFT matches", self._frame(k - 1), self._frame(k), 100 * share, inliers)
                return False
        return True

    def _place_warm_up(self) -> None:
        """Pose and depth of every warm-up slot from features, in order; slots that cannot be
        placed are removed and marked lost."""
        buf, reg = self.buffer, self.registrar
        has_depth = bool((buf.disps_sens[0] > 0).any())
        k = 1
        while k < buf.n:
            if k == 1 and not has_depth:
                placed = reg.bootstrap(buf, 0, 1)
            else:
                placed = reg.register(buf, k, preceding(k, 0, 3))
            if placed is None:
                self._lose(k, "too few verified SIFT matches with the keyframes before it")
                continue
            self.registered[self._frame(k)] = placed.inliers
            k += 1

    def _confirmed(self, k: int, confidence: float, unfollowed: bool = False) -> bool:
        """Whether slot ``k``'s tracked pose, though its confidence is low or the motion
        filter's flow lost track of it (``unfollowed``), explains the SIFT matches with the
        keyframe before it (low overlap, not a wrong pose)."""
        msg = (f"frame {self._frame(k)}: the flow from the last keyframe lost track of it (a cut, a jump?)"
               if unfollowed else
               f"frame {self._frame(k)}: edge confidence {confidence:.3f} against the keyframes' {self._reference():.3f}")
        if self.registrar is None:
            LOG.info("%s", msg)
            return False
        ok, share, inliers = self.registrar.confirms(self.buffer, k - 1, k, self.cfg.min_agreement)
        LOG.info("%s; the pose explains %.0f %% of %d verified SIFT matches%s", msg, 100 * share,
                 inliers, "" if ok else ": placing it by features",
                 extra={"event": ("unfollowed" if unfollowed else "low_confidence") + ("_confirmed" if ok else "")})
        return ok

    def _accept(self, k: int, confidence: float | None) -> None:
        if confidence is not None:
            self.confidences.append(confidence)
            self.frame_confidence[self._frame(k)] = confidence

    def _lose(self, k: int, why: str) -> None:
        """Remove slot ``k`` (which no edge touches) and mark its frame lost."""
        LOG.info("frame %d lost: %s", self._frame(k), why, extra={"event": "keyframe_lost"})
        self.lost.append(self._frame(k))
        self.buffer.remove(k)

    def horizon(self) -> int:
        """The slot before which no later frontend step looks at an inactive edge, so that the
        graph can forget those with an end before it (:meth:`FactorGraph.forget_inactive`).

        Every later update's window starts after the oldest source of its active edges
        (:meth:`FactorGraph.update`), and takes inactive edges down to ``inactive_margin``
        slots before that; new edges join only slots among the newest ``frontend_window`` (and
        the temporal neighbours of the newest ``frontend_sources``), and the edge search
        suppresses candidates at most ``frontend_nms`` slots from an edge already there.
        """
        cfg, g, t1 = self.cfg, self.graph, self.buffer.n
        reach = t1 - max(cfg.frontend_window, cfg.frontend_sources + cfg.frontend_radius + 1)
        oldest = min(reach, int(g.ii.min())) if len(g) else reach
        return min(oldest + 1 - cfg.inactive_margin, reach - cfg.frontend_nms)

    def _track(self) -> float | None:
        """The frontend's first pass for the newest slot; returns its edge confidence."""
        g, cfg, buf = self.graph, self.cfg, self.buffer
        t1 = buf.n
        g.remove_factors(g.age > cfg.max_age, store=True)
        g.add_proximity_factors(max(t1 - cfg.frontend_sources, 0), max(t1 - cfg.frontend_window, 0),
                                rad=cfg.frontend_radius, nms=cfg.frontend_nms, beta=cfg.beta,
                                thresh=cfg.frontend_thresh, max_flow=cfg.proximity_max_flow,
                                remove=True)
        horizon = self.horizon()
        g.forget_inactive(horizon)
        g.matcher.forget_pairs(buf, horizon, self.keep_pairs)
        for _ in range(cfg.iters1):
            g.update(None, None, inactive_margin=cfg.inactive_margin)
        return g.confidence(t1 - 1)

    def _update(self, confirm: bool) -> str:
        g, cfg, buf = self.graph, self.cfg, self.buffer
        k = buf.n - 1
        state = buf.snapshot(), g.snapshot()
        confidence = self._track()
        # without SIFT to confirm, an unfollowed frame is judged by its confidence alone
        unfollowed = confirm and self.registrar is not None
        if (unfollowed or not self.trusted(confidence)) and not self._confirmed(k, confidence, unfollowed):
            buf.restore(state[0])
            g.restore(state[1])
            placed = None
            if self.registrar is not None:
                placed = self.registrar.register(buf, k, preceding(k, 0, 3))
                if placed is None and k > 4:  # relocalise: the camera may be back somewhere seen
                    placed = self.registrar.register(
                        buf, k, preceding(k, 3, self.cfg.relocalise_keyframes))
                    if placed is not None:
                        LOG.info("frame %d relocalised against keyframe %d", self._frame(k),
                                 self._frame(placed.reference), extra={"event": "relocalised"})
            if placed is None:
                self._lose(k, "dense tracking failed and too few SIFT matches verify a pose")
                return "lost"
            confidence = self._track()
            share, inliers = self.registrar.agreement(buf, placed.reference, k)
            if share < self.cfg.min_agreement:
                buf.restore(state[0])
                g.restore(state[1])
                self._lose(k, f"placed by {placed.inliers} SIFT matches, but after dense tracking "
                              f"its pose explains {100 * share:.0f} % of {inliers} verified matches")
                return "lost"
            LOG.info("frame %d placed by %d SIFT matches; after dense tracking (edge confidence "
                     "%.3f) its pose explains %.0f %% of them", self._frame(k), placed.inliers,
                     confidence, 100 * share, extra={"event": "keyframe_placed_by_features"})
            self.registered[self._frame(k)] = placed.inliers
            if placed.reference != k - 1:
                self.jumped.append(self._frame(k))
        self._accept(k, confidence)
        if g.free_focal and len(self.confidences) >= cfg.warmup + self.calibrator.cfg.frontend_keyframes:
            g.free_focal = None  # until global BA: the frontend runs the compiled Schur step again
        t1 = buf.n
        if t1 < 3:
            return "kept"
        ii = torch.tensor([t1 - 3], device=buf.device)
        d = buf.distance(ii, ii + 1, cfg.beta)
        if float(d) < cfg.keyframe_thresh:
            LOG.debug("keyframe %d removed: %.2f grid px from its neighbour", self._frame(t1 - 2),
                      float(d), extra={"event": "keyframe_redundant"})
            g.remove_keyframe(t1 - 2)
            buf.remove(t1 - 2)
            return "redundant"
        for _ in range(cfg.iters2):
            g.update(None, None, inactive_margin=cfg.inactive_margin)
        return "kept"
