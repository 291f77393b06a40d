"""The matcher contract: what the SLAM loop asks of a correspondence model.

The SLAM state lives on a grid at 1/8 of the working resolution.  For a list of edges
``(i, j)`` and the current reprojection of frame ``i``'s pixels into frame ``j``, a matcher returns
where those pixels really are in ``j`` (flow targets), how much to trust each (weights), and a
per-pixel damping for frame ``i``'s depth.  The learned LGU-SLAM / DROID network implements the
same contract (it refines the reprojection); the classical matcher measures optical flow.

Grid convention: grid pixel ``(u, v)`` is the centre of the 8x8 block of working-resolution
pixels ``8u .. 8u+7``, i.e. working pixel ``8u + 3.5``; :func:`grid_intrinsics` gives the
matching intrinsics.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from ..slam.buffer import KeyframeBuffer

Tensor = torch.Tensor

GRID_STRIDE = 8


def grid_intrinsics(intrinsics: Tensor) -> Tensor:
    """Working-resolution ``[fx, fy, cx, cy]`` ``(4,)`` -> the 1/8 grid's intrinsics ``(4,)``."""
    s = float(GRID_STRIDE)
    off = (s - 1) / 2
    return torch.stack([intrinsics[0] / s, intrinsics[1] / s,
                        (intrinsics[2] - off) / s, (intrinsics[3] - off) / s])


@dataclass
class Correspondences:
    """A matcher's answer for ``E`` edges on an ``(h, w)`` grid."""

    targets: Tensor  # (E, h, w, 2) positions in frame j of the pixels of frame i, grid pixels
    weights: Tensor  # (E, h, w, 2) confidences in [0, 1]
    damping: Tensor  # (E, h, w) depth damping for frame i (DROID's eta)


class Matcher(ABC):
    """Interface of a correspondence model used by the SLAM loop."""

    name: str

    @abstractmethod
    def features(self, image: Tensor) -> dict[str, Tensor]:
        """Per-frame features stored with a keyframe; ``image`` is ``(3, H, W)`` uint8 RGB."""

    @abstractmethod
    def motion(self, ref: dict[str, Tensor], new: dict[str, Tensor]) -> float:
        """Mean motion in grid pixels from frame ``ref`` to frame ``new`` (motion filter)."""

    @abstractmethod
    def match(self, buffer: KeyframeBuffer, ii: Tensor, jj: Tensor, coords: Tensor) -> Correspondences:
        """Correspondences for edges ``ii -> jj`` (buffer slots) given the current reprojection
        ``coords (E, h, w, 2)``."""

    def stats(self) -> dict:
        """Figures for report.json (learned matchers: memory per edge and peaks); none by default."""
        return {}

    def upsample_mask(self, frame_id: int) -> Tensor | None:
        """Convex-upsampling logits ``(576, h, w)`` of a frame's depth, for learned matchers;
        ``None`` (the maps stage then upsamples edge-aware) by default."""
        return None
