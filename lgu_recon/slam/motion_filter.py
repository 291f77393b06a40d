"""The motion filter: a frame becomes a keyframe once it has moved enough from the last one."""

from __future__ import annotations

import torch

from ..matchers.base import Matcher

Tensor = torch.Tensor


class MotionFilter:
    """Accepts a frame when the matcher's mean motion (grid pixels) from the last accepted
    frame exceeds ``thresh``; the first frame is always accepted."""

    def __init__(self, matcher: Matcher, thresh: float):
        self.matcher, self.thresh = matcher, thresh
        self._last: dict[str, Tensor] | None = None

    def reset(self, features: dict[str, Tensor]) -> None:
        """Measure the next frames' motion from ``features`` (after the last accepted frame was
        dropped)."""
        self._last = features

    def __call__(self, features: dict[str, Tensor]) -> bool:
        if self._last is None or self.matcher.motion(self._last, features) > self.thresh:
            self._last = features
            return True
        return False
