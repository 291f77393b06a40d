"""FactorGraph's per-slot figures (the residual reported for each frame is the BA's own, in
working pixels, weighted by the edges' confidence), its growth with the buffer, and what the
frontend lets it forget."""

from pathlib import Path

import numpy as np
import torch

from lgu_recon.config import load_config
from lgu_recon.geometry import se3
from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.io.frames import open_sequence
from lgu_recon.matchers.base import Correspondences
from lgu_recon.pipeline import make_matcher
from lgu_recon.slam import system
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.slam.graph import FactorGraph
from lgu_recon.slam.system import Slam

H, W = 64, 96
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "room"


def _graph():
    buf = KeyframeBuffer(4, (H, W), torch.tensor([80.0, 80.0, 47.5, 31.5]), BLOCKS)
    for k in range(3):
        slot = buf.append(k, float(k), {})
        buf.poses[slot] = se3.exp(torch.tensor([-0.05 * k, 0.01 * k, 0, 0, 0.02 * k, 0.0]))
    buf.disps[:3] = 0.5
    graph = FactorGraph(buf, matcher=None)
    graph.ii, graph.jj = torch.tensor([0, 1]), torch.tensor([1, 2])
    graph.target = buf.reproject(graph.ii, graph.jj).coords.clone()
    graph.weight = torch.ones_like(graph.target)
    return graph


def test_residual_is_zero_at_the_reprojection_and_measures_a_shift_in_working_pixels():
    graph = _graph()
    assert graph.residual(0) < 1e-4 and graph.residual(1) < 1e-4
    graph.target[1] += torch.tensor([0.3, 0.4])  # 0.5 grid px on edge 1-2 only
    assert abs(graph.residual(2) - 0.5 * BLOCKS.stride) < 1e-4
    assert abs(graph.residual(1) - 0.25 * BLOCKS.stride) < 1e-4  # one edge of two moved
    graph.weight[0] = 3.0  # the exact edge counts three times as much
    assert abs(graph.residual(1) - 0.125 * BLOCKS.stride) < 1e-4
    assert graph.residual(3) is None


def test_the_buffer_grows_past_its_capacity_keeping_its_slots_and_the_graphs_damping():
    """Slots beyond the initial capacity double it; the slots in use keep their poses, depths
    and timestamps, and a graph made before the growth runs its BA over the new slots (a matcher
    that measures the exact reprojection: the poses stay where they are)."""

    class Exact:
        def match(self, buffer, ii, jj, coords):
            return Correspondences(coords.clone(), torch.ones_like(coords),
                                   torch.full(coords.shape[:-1], 1e-4))

    buf = _graph().buffer
    graph = FactorGraph(buf, Exact())
    graph.add_factors([0, 1], [1, 2])
    before = buf.poses[:3].clone(), buf.disps[:3].clone()
    for k in range(3, 9):
        slot = buf.append(k, float(k), {})
        buf.poses[slot] = se3.exp(torch.tensor([-0.05 * k, 0.01 * k, 0, 0, 0.02 * k, 0.0]))
        buf.disps[slot] = 0.5
    assert buf.capacity == 16 and buf.n == 9
    assert torch.equal(buf.poses[:3], before[0]) and torch.equal(buf.disps[:3], before[1])
    assert buf.frame_ids[:9].tolist() == list(range(9)) and buf.tstamps[8] == 8.0
    graph.add_factors(list(range(2, 8)), list(range(3, 9)))
    poses = buf.poses[:9].clone()
    graph.update(1, 9)
    assert (buf.poses[:9] - poses).abs().max() < 1e-4 and graph.residual(8) < 1e-3
    buf.remove(4)
    graph.remove_keyframe(4)
    assert buf.frame_ids[:8].tolist() == [0, 1, 2, 3, 5, 6, 7, 8]


def test_forgetting_the_edges_behind_the_frontend_changes_no_pose_and_bounds_the_graph(monkeypatch):
    """The frontend drops inactive edges behind its horizon (``Frontend.horizon``): a run that
    forgets them gives bitwise the poses of one that keeps every edge, while it holds only the
    edges of its last keyframes.  A short window and dense keyframes make the horizon pass many
    edges in the example's 30 frames; a horizon two slots later moves the poses (by 5e-4)."""
    seq = open_sequence(EXAMPLE)
    cfg = load_config(None, None, {"backend": {"enabled": False}, "tracking": {
        "frontend_window": 3, "frontend_sources": 2, "frontend_radius": 1, "max_age": 4,
        "filter_thresh": 0.8, "keyframe_thresh": 1.0, "warmup": 6}})
    held, kept = [], []
    forget = FactorGraph.forget_inactive

    def counting(graph, before):
        forget(graph, before)
        held.append(len(graph.ii_inac))

    monkeypatch.setattr(FactorGraph, "forget_inactive", counting)
    forgetting = Slam(cfg, make_matcher(cfg, "video", size=seq.size)).run(seq)[0]
    monkeypatch.setattr(FactorGraph, "forget_inactive",
                        lambda graph, before: kept.append(len(graph.ii_inac)))
    keeping = Slam(cfg, make_matcher(cfg, "video", size=seq.size)).run(seq)[0]
    assert len(forgetting.keyframes) >= 12  # measured 15
    assert np.array_equal(forgetting.keyframes, keeping.keyframes)
    assert np.array_equal(forgetting.poses_c2w, keeping.poses_c2w)
    assert max(held[-5:]) <= 0.5 * kept[-1], (held, kept)  # measured 14 held, 58 kept


def test_the_matcher_forgets_the_pairs_behind_the_frontend_but_the_global_bas_neighbours(monkeypatch):
    """When the global BA starts, the classical matcher holds the pairs of the frontend's last
    keyframes and, behind its horizon, only the temporal neighbours the global BA connects
    (``backend.radius``): a fraction of the pairs measured.  The short window of the test above
    makes the horizon pass most of the example's keyframes."""
    seq = open_sequence(EXAMPLE)
    cfg = load_config(None, None, {"backend": {"radius": 1}, "tracking": {
        "frontend_window": 3, "frontend_sources": 2, "frontend_radius": 1, "max_age": 4,
        "filter_thresh": 0.8, "keyframe_thresh": 1.0, "warmup": 6}})
    seen = {}
    run_global_ba = system.global_ba

    def census(buffer, matcher, *args, **kwargs):
        seen["slots"] = {f: k for k, f in enumerate(buffer.frame_ids[:buffer.n].tolist())}
        # a keyframe removed last leaves with its pairs at the next match
        seen["pairs"] = {key for key in matcher._cache if key[0] in seen["slots"] and key[1] in seen["slots"]}
        return run_global_ba(buffer, matcher, *args, **kwargs)

    monkeypatch.setattr(system, "global_ba", census)
    forgetting = make_matcher(cfg, "video", size=seq.size)
    Slam(cfg, forgetting).run(seq)
    slots, held = seen["slots"], seen["pairs"]
    n = len(slots)
    assert n >= 12  # measured 15 keyframes
    apart = [(slots[a], slots[b]) for a, b in held if abs(slots[a] - slots[b]) > 1]
    assert all(min(pair) >= n - 6 for pair in apart), (n, apart)  # the window's: measured n - 5
    assert all((f, g) in held for f, g in zip(list(slots)[:n - 8], list(slots)[1:n - 7]))
    monkeypatch.setattr(type(forgetting), "forget_pairs", lambda *a: None)
    Slam(cfg, make_matcher(cfg, "video", size=seq.size)).run(seq)
    assert len(held) <= 0.7 * len(seen["pairs"]), (len(held), len(seen["pairs"]))  # measured 32 of 56


def test_proximity_edges_take_every_pair_under_the_threshold_that_no_chosen_pair_suppresses():
    """DROID's greedy search: in ascending induced flow, every pair under the threshold is taken
    unless a pair taken before it suppresses it, so that a walk that comes back gets an edge at
    each revisit, not only at the first one."""
    n, rad, nms = 16, 1, 1
    buf = KeyframeBuffer(n, (H, W), torch.tensor([80.0, 80.0, 47.5, 31.5]), BLOCKS)
    for k in range(n):  # out along x and back the same way: frame k sees frame n - 1 - k again
        slot = buf.append(k, float(k), {})
        x = 0.05 * min(k, n - 1 - k)
        buf.poses[slot] = se3.exp(torch.tensor([-x, 0.0, 0.0, 0.0, 0.0, 0.0]))
    buf.disps[:n] = 0.5
    graph = FactorGraph(buf, matcher=None)
    graph.add_proximity_factors(0, 0, rad=rad, nms=nms, beta=0.7, thresh=50.0, max_flow=100.0,
                                remove=False)
    edges = set(zip(graph.ii.tolist(), graph.jj.tolist()))
    chosen = [(i, j) for i, j in edges if j < i - rad - 1]
    # measured 49; 7 when the search stopped at the first suppressed pair
    assert len(chosen) >= 33, len(chosen)

    def suppressed(i, j):
        return any(abs(i - a) + abs(j - b) <= max(min(abs(a - b) - 2, nms), 0) for a, b in chosen)

    ii, jj = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    ii, jj = ii.reshape(-1), jj.reshape(-1)
    d = buf.distance(ii, jj, 0.7)
    left_out = [(i, j) for i, j, dk in zip(ii.tolist(), jj.tolist(), d.tolist())
                if j < i - rad - 1 and dk <= 50.0 and (i, j) not in edges and not suppressed(i, j)]
    assert left_out == []
