"""The matcher contract: what the SLAM loop asks of a correspondence model.

The SLAM state lives on a grid at 1/8 of the working resolution.  For a list of edges
``(i, j)`` and the current reprojection of frame ``i``'s pixels into frame ``j``, a matcher returns
where those pixels really are in ``j`` (flow targets), how much to trust each (weights), and a
per-pixel damping for frame ``i``'s depth.  The learned LGU-SLAM / DROID network implements the
same contract (it refines the reprojection); the classical matcher measures optical flow.

Grid convention: each matcher declares the :class:`~lgu_recon.geometry.grid.Grid` its
correspondences live on (``Matcher.grid``); the SLAM state and the maps of a run take it from there.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Protocol

import torch

from ..geometry.grid import Grid
from ..geometry.projective import Reprojection

Tensor = torch.Tensor


class Keyframes(Protocol):
    """What a matcher reads of the SLAM's keyframe buffer (:class:`lgu_recon.slam.buffer.KeyframeBuffer`)."""

    n: int  # slots in use
    frame_ids: Tensor  # (capacity,) input frame index of each slot

    def features_of(self, k: int) -> dict[str, Tensor]:
        """The matcher's own features of slot ``k``."""

    def reproject(self, ii: Tensor, jj: Tensor) -> Reprojection:
        """The current reprojection of slots ``ii`` into ``jj``."""


@dataclass
class Correspondences:
    """A matcher's answer for ``E`` edges on an ``(h, w)`` grid."""

    targets: Tensor  # (E, h, w, 2) positions in frame j of the pixels of frame i, grid pixels
    weights: Tensor  # (E, h, w, 2) confidences in [0, 1]
    damping: Tensor  # (E, h, w) depth damping for frame i (DROID's eta)


class Matcher(ABC):
    """Interface of a correspondence model used by the SLAM loop."""

    name: str
    grid: Grid  # the grid its correspondences live on

    @abstractmethod
    def features(self, image: Tensor) -> dict[str, Tensor]:
        """Per-frame features stored with a keyframe; ``image`` is ``(3, H, W)`` uint8 RGB."""

    @abstractmethod
    def motion(self, ref: dict[str, Tensor], new: dict[str, Tensor],
               state: Any = None) -> tuple[float, Any]:
        """Mean motion in grid pixels from frame ``ref`` to frame ``new`` (motion filter;
        ``inf`` where the matcher sees that ``new`` moved past what it can follow), and the
        matcher's state for the next frame against the same ``ref``: the motion filter passes it
        back (None for the first frame after ``ref``), so that a matcher may seed each frame's
        measurement with the previous one's."""

    @abstractmethod
    def match(self, buffer: Keyframes, ii: Tensor, jj: Tensor, coords: Tensor) -> Correspondences:
        """Correspondences for edges ``ii -> jj`` (buffer slots) given the current reprojection
        ``coords (E, h, w, 2)``."""

    def forget_pairs(self, buffer: Keyframes, before: int, keep_within: int) -> None:
        """The SLAM will ask for no pair of slots with one before ``before`` again, except pairs
        at most ``keep_within`` slots apart (the global BA's temporal neighbours): a matcher that
        keeps measurements may drop the others (asked again, it measures anew).  Nothing by
        default."""

    def stats(self) -> dict:
        """Figures for report.json (learned matchers: memory per edge and peaks); none by default."""
        return {}

    def weights(self) -> dict:
        """The weights the matcher runs, for report.json (learned matchers: the file, its layout
        and the rules it runs under); none by default."""
        return {}

    def for_filling(self, scale: float) -> Matcher:
        """The matcher that measures a video's frames between keyframes against them (the
        trajectory filler, :mod:`lgu_recon.slam.filler`), its flow at ``scale`` times this
        one's resolution (``filler.flow_scale``); where it is another one, the keyframes'
        features are made again with it.  This one by default (a matcher without that choice)."""
        return self

    def upsample_mask(self, frame_id: int) -> Tensor | None:
        """Convex-upsampling logits ``(576, h, w)`` of a frame's depth, for learned matchers;
        ``None`` (the maps stage then upsamples edge-aware) by default."""
        return None
