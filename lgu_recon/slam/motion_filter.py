"""The motion filter: a frame becomes a keyframe once it has moved enough from the last one."""

from __future__ import annotations

import math
from typing import Any, Literal

import torch

from ..matchers.base import Matcher

Tensor = torch.Tensor


class MotionFilter:
    """Accepts a frame when the matcher's mean motion (grid pixels) from the last accepted
    frame exceeds ``thresh``; the first frame is always accepted.  The matcher's state of each
    frame's measurement is handed to the next one's (:meth:`Matcher.motion`).

    Called with a frame's features it answers ``None`` (not a keyframe candidate), ``"moved"``
    or ``"unfollowed"``: the matcher lost track of the frame (motion ``inf``: a cut, a jump), so
    that its tracked pose needs a check that dense tracking, free to fit the new frame's depth
    to any flow, cannot give."""

    def __init__(self, matcher: Matcher, thresh: float):
        self.matcher, self.thresh = matcher, thresh
        self._last: dict[str, Tensor] | None = None
        self._state: Any = None

    def reset(self, features: dict[str, Tensor]) -> None:
        """Measure the next frames' motion from ``features`` (after the last accepted frame was
        dropped)."""
        self._last, self._state = features, None

    def __call__(self, features: dict[str, Tensor]) -> Literal["moved", "unfollowed"] | None:
        moved = 0.0
        if self._last is not None:
            moved, self._state = self.matcher.motion(self._last, features, self._state)
            if moved <= self.thresh:
                return None
        self._last, self._state = features, None
        return "unfollowed" if math.isinf(moved) else "moved"
