"""The backend: global bundle adjustment over all keyframes with proximity (loop) edges."""

from __future__ import annotations

from collections.abc import Callable

from ..config.options import BackendConfig, BAOptions
from ..matchers.base import Matcher
from .buffer import KeyframeBuffer
from ..ops.ba import FocalFit
from .graph import FactorGraph


def global_ba(buffer: KeyframeBuffer, matcher: Matcher, cfg: BackendConfig, beta: float,
              max_flow: float, ba: BAOptions, *, normalize: bool,
              progress: Callable[[int, int], None] | None = None,
              free_focal: str | None = None) -> tuple[int, list[float | None], FocalFit | None]:
    """Optimise every keyframe pose (the first stays fixed) and depth; returns the edge count,
    each keyframe's residual after the last step (:meth:`FactorGraph.residual`) and, with
    ``free_focal`` (the BA moves the focal too, see :class:`FactorGraph`), the focal's fit of the
    last step.

    With ``normalize`` (monocular input) the map is first rescaled to mean inverse depth 1.
    """
    n = buffer.n
    if n < 2:
        return 0, [None] * n, None
    if normalize:
        buffer.normalize()
    graph = FactorGraph(buffer, matcher, max_factors=cfg.factors_per_frame * n, ba=ba)
    graph.free_focal = free_focal
    graph.add_proximity_factors(0, 0, rad=cfg.radius, nms=cfg.nms, beta=beta, thresh=cfg.thresh,
                                max_flow=max_flow, remove=False)
    for step in range(cfg.steps):
        graph.update(1, n, lm=cfg.lm, ep=cfg.ep)
        if progress:
            progress(step + 1, cfg.steps)
    return len(graph), [graph.residual(k) for k in range(n)], graph.focal_fit
