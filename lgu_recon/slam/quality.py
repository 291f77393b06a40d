"""How each frame was placed, and how well: the per-frame record of a run (``report.json``).

Statuses: ``keyframe`` (optimised in the BA), ``filled`` (interpolated between its keyframes and
refined by motion-only BA), ``registered`` (placed by sparse features, then refined) and ``lost``
(it could not be placed; it has no pose in any output).  Each placed frame belongs to one
segment: frames tracked together in one world frame (a cut that cannot be relocalised starts a
new one; segment 0 has the most frames).
"""

from __future__ import annotations

from dataclasses import dataclass

STATUSES = ("keyframe", "filled", "registered", "lost")


def status_counts(quality: list["FrameQuality"]) -> dict[str, int]:
    """How many frames have each of :data:`STATUSES`."""
    return {s: sum(q.status == s for q in quality) for s in STATUSES}


@dataclass(frozen=True)
class FrameQuality:
    status: str
    confidence: float | None  # mean confidence of its edges at its last update (None: no edge)
    inliers: int = 0  # verified SIFT matches that placed it (0: dense tracking alone)
    segment: int = -1  # the segment it was placed in (-1: lost)
    residual: float | None = None  # its edges' weighted BA residual, working px (None: no edge)

    def to_dict(self) -> dict:
        def rounded(v):
            return None if v is None else round(v, 4)
        return {"status": self.status, "segment": self.segment, "confidence": rounded(self.confidence),
                "residual_px": rounded(self.residual), "inliers": self.inliers}
