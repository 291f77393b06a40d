"""Self-calibration of the focal length while tracking (issue 16's method).

Where the focal is unknown (guessed, or EXIF's nominal value) a wrong one bends the whole
reconstruction, and neither the warm-up nor a BA with the focal free finds it from far off:
measured on KITTI 07 (true focal 465 working px), the warm-up with a fixed focal converges to a
map explaining the flow (residual 0.56-0.65 px) from 445 to 545 px and fails (1.1-1.3 px) at
425 px and below or 600 px and above, and from a failed warm-up a free focal runs away (to
~160 px).  So the warm-up is tried, each time from the same start, with the given focal and
with focal lengths ``focal_step`` apart across ``fov_range`` (short runs: the two regimes are
far apart), and the best is run in full with its focal fixed.  Only then is the focal a free
unknown of the BA (:func:`lgu_recon.ops.ba.calibrating_ba`): in the frontend for the next
``frontend_keyframes`` keyframes and in global BA; its marginal deviation in the last global
step says whether the motion observed it (pure translation does not).

Video scores a hypothesis by the confidence-weighted flow residual its warm-up's BA leaves.
Photos (wide baselines) cannot: there the dense warm-up often fails at every focal and the SIFT
fallback places the keyframes, so the residual says nothing (Strecha castle: 1.5-4 px at every
hypothesis, the smallest 80 % off).  Instead each hypothesis scores the SIFT matches of the
warm-up's keyframe pairs that an essential matrix of its camera explains within
:data:`TWO_VIEW_PX` (castle: the count peaks at 486 px, true 481 px; on KITTI's forward motion
it falls monotonically with the focal, which is why video keeps the flow residual).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import torch

from ..config.options import CalibrationConfig
from .buffer import KeyframeBuffer

LOG = logging.getLogger("lgu_recon")

TWO_VIEW_PX = 0.5
"""Working pixels within which an essential matrix explains a match, for the photos' criterion
(a tight threshold sharpens the peak: castle's count falls 12 % from the peak 30 % off at 0.5 px,
6 % at 1 px)."""

RESIDUAL, INLIERS = "flow residual (px)", "two-view inliers"
"""The hypotheses' criteria: the warm-up's BA residual (smaller wins), or for photos the SIFT
matches explained by an essential matrix (more wins)."""

NEAR_BEST = 0.01
"""The chosen focal is the geometric mean of the hypotheses scoring within this fraction of the
best: a criterion with a plateau (Strecha fountain: the counts at 401-588 px lie within 0.8 %,
with RANSAC's noise deciding the maximum) gets its centre rather than a random edge (at +11 %
the warm-up lands in a wrong map: ATE 0.45 m against 5 mm)."""


def focal_of_fov(fov_deg: float, long_side: int) -> float:
    """Focal length in pixels whose field of view across ``long_side`` pixels is ``fov_deg``."""
    return 0.5 * long_side / math.tan(math.radians(fov_deg) / 2)


def fov_of_focal(focal: float, long_side: int) -> float:
    """The field of view in degrees across ``long_side`` pixels of a focal length in pixels."""
    return math.degrees(2 * math.atan(0.5 * long_side / focal))


def hypotheses(given: float, long_side: int, fov_range: list[float], step: float) -> list[float]:
    """Focal lengths to try: ``given`` first, then from the widest field of view of ``fov_range``
    (degrees across the long side) to the narrowest, ``step`` (a fraction) apart, leaving out
    those within half a step of ``given``."""
    lo = focal_of_fov(fov_range[1], long_side)
    hi = focal_of_fov(fov_range[0], long_side)
    n = max(int(math.floor(math.log(hi / lo) / math.log1p(step))), 0)
    grid = [lo * (1 + step) ** k for k in range(n + 1)]
    return [float(given)] + [f for f in grid if abs(math.log(f / given)) > 0.5 * math.log1p(step)]


@dataclass
class FocalEstimate:
    """The focal of one segment as tracking estimated it (working-image pixels)."""

    initial: tuple[float, float]  # (fx, fy) given to the run
    fx: float
    fy: float
    log_std: float | None = None  # marginal deviation of log f from the last global BA step
    converged: bool = False  # log_std under calibration.max_log_std
    tried: list[dict] = field(default_factory=list)  # {"focal", "fov_deg", "criterion", "value"}

    @property
    def scale(self) -> tuple[float, float]:
        """``(fx, fy)`` estimated over given."""
        return self.fx / self.initial[0], self.fy / self.initial[1]

    @property
    def relative_std(self) -> float | None:
        """The marginal deviation as a fraction of the focal."""
        return None if self.log_std is None else math.expm1(self.log_std)


class FocalCalibrator:
    """The focal estimation of one segment: which focal the buffer holds and when the BA may
    move it (:meth:`free`), read by the frontend and global BA."""

    def __init__(self, cfg: CalibrationConfig, buffer: KeyframeBuffer, photos: bool = False):
        """``photos``: the input is photos (the two-view criterion, see the module docstring)."""
        self.cfg, self.buffer, self.photos = cfg, buffer, photos
        fx, fy = (float(v) for v in buffer.working_intrinsics()[:2])
        self.initial = (fx, fy)
        self.long_side = max(buffer.image_size)
        self.tried: list[dict] = []
        self.log_std: float | None = None

    def hypotheses(self) -> list[float]:
        return hypotheses(self.initial[0], self.long_side, self.cfg.fov_range, self.cfg.focal_step)

    def camera(self, focal: float) -> torch.Tensor:
        """Working ``[fx, fy, cx, cy]`` (float64) with fx ``focal`` (fy keeps the given aspect)."""
        fx, fy = self.initial
        k = torch.as_tensor(self.buffer.working_intrinsics(), dtype=torch.float64)
        k[0], k[1] = focal, focal * fy / fx
        return k

    def set_focal(self, focal: float) -> None:
        """Give the buffer the focal ``focal`` (see :meth:`camera`)."""
        self.buffer.intrinsics = self.buffer.grid.intrinsics(self.camera(focal)).to(self.buffer.intrinsics)

    def record(self, focal: float, value: float | None, criterion: str) -> None:
        """Hypothesis ``focal`` scored ``value`` by ``criterion`` (:data:`RESIDUAL` or
        :data:`INLIERS`; None: no score, the worst)."""
        if value is None:
            value = math.inf if criterion == RESIDUAL else 0
        self.tried.append({"focal": focal, "fov_deg": fov_of_focal(focal, self.long_side),
                           "criterion": criterion, "value": value})
        LOG.info("focal hypothesis %.1f px (%.0f degrees across): %s %.3f", focal,
                 self.tried[-1]["fov_deg"], criterion, value, extra={"event": "focal_hypothesis"})

    def best(self) -> float:
        """The focal to run with: see :data:`NEAR_BEST`."""
        sign = {RESIDUAL: 1.0, INLIERS: -1.0}
        cost = [sign[t["criterion"]] * t["value"] for t in self.tried]
        lowest = min(cost)
        if not math.isfinite(lowest):
            return self.initial[0]
        near = [t["focal"] for t, c in zip(self.tried, cost) if c <= lowest + NEAR_BEST * abs(lowest)]
        return math.exp(sum(map(math.log, near)) / len(near))

    def estimate(self) -> FocalEstimate:
        fx, fy = (float(v) for v in self.buffer.working_intrinsics()[:2])
        if self.cfg.free == "focal":  # one factor: the buffer's float32 would part fx from fy
            fy = self.initial[1] * fx / self.initial[0]
        converged = self.log_std is not None and self.log_std <= self.cfg.max_log_std
        return FocalEstimate(self.initial, fx, fy, self.log_std, converged, list(self.tried))


def estimates_focal(cfg: CalibrationConfig, nominal: bool) -> bool:
    """Whether the run estimates the focal: ``calibration.intrinsics`` resolved against whether
    the calibration's focal is ``nominal`` (guessed or EXIF's)."""
    return cfg.intrinsics == "refine" or (cfg.intrinsics == "auto" and nominal)
