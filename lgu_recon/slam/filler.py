"""The trajectory filler: poses of the frames that did not become keyframes.

Each such frame starts from the se(3) interpolation between its two bracketing keyframes (by
timestamp) and is refined by motion-only BA against those keyframes, whose poses and depths
stay fixed; a frame with sensor depth is measured both ways, so that its own depth places it
too (the keyframes' depth is an estimate, its own a measurement: on the room's 250-frame walk,
RGB-D, trajectory only, ATE 11.1 -> 5.5 mm).  Frames are processed in chunks appended
temporarily to the keyframe buffer, each updated until an update moves nothing, the next
chunk's frames read on a thread meanwhile.
Interpolation in time is only valid for a video at a steady rate, so each filled frame is
checked by its edges' confidence and, where that is low, by its SIFT matches with the keyframe
before it; photos and frames that fail both are placed by sparse features against their
keyframes, or marked lost.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import torch

from ..config.options import BAOptions
from ..geometry import se3
from ..matchers.base import Matcher
from .buffer import KeyframeBuffer, prefer_sensor
from .graph import FactorGraph
from .quality import FrameQuality
from .registration import SparseRegistrar

LOG = logging.getLogger("lgu_recon")

Tensor = torch.Tensor


def interpolate_pose(p0: Tensor, p1: Tensor, t0: float, t1: float, t: float) -> Tensor:
    """``Exp(a * Log(p1 p0^-1)) p0`` with ``a = (t - t0) / (t1 - t0)`` for poses ``(7,)``."""
    a = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
    return se3.retr(a * se3.log(se3.compose(p1, se3.inv(p0))), p0)


def bracket(kf_times: Tensor, t: float) -> tuple[int, int]:
    """Slots of the last keyframe at or before ``t`` and the first after it (equal at the end)."""
    k1 = int(torch.searchsorted(kf_times, torch.tensor(t, dtype=kf_times.dtype), right=True))
    k0 = max(k1 - 1, 0)
    return k0, min(k1, len(kf_times) - 1)


def initial_disparity(buffer: KeyframeBuffer, k0: int, k1: int, t: float, sens: Tensor | None) -> Tensor:
    """Inverse depth ``(h, w)`` of a frame filled at time ``t`` between keyframe slots ``k0`` and
    ``k1``: its sensor's where it has one (``sens``, 0 = none), elsewhere the map of the keyframe
    nearer in time.  The motion-only BA never changes it, but a matcher that measures an edge
    both ways (the classical one) seeds the flow from the filled frame back to its keyframe with
    it: the buffer's default of 1 is several times off in metric scenes, and the backward flow
    then fails the forward-backward check of the forward one."""
    near = k0 if abs(t - float(buffer.tstamps[k0])) <= abs(float(buffer.tstamps[k1]) - t) else k1
    disp = buffer.disps[near].clone()
    return disp if sens is None else prefer_sensor(sens, disp)


def _confirmed(registrar: SparseRegistrar, buffer: KeyframeBuffer, i: int, k: int,
               confidence: float | None, fid: int, min_agreement: float) -> bool:
    """Whether filled slot ``k``, whose edge confidence failed its check, explains the SIFT
    matches with keyframe slot ``i`` all the same."""
    ok, share, inliers = registrar.confirms(buffer, i, k, min_agreement)
    LOG.info("frame %d: filled with edge confidence %s; the pose explains %.0f %% of %d verified "
             "SIFT matches%s", fid, "none" if confidence is None else f"{confidence:.3f}",
             100 * share, inliers, "" if ok else ": placing it by features",
             extra={"event": "filled_low_confidence_confirmed" if ok else "filled_low_confidence"})
    return ok


def converge(graph: FactorGraph, t0: int, t1: int, iters: int, tolerance: float) -> int:
    """Motion-only updates of slots ``[t0, t1)`` until one moves no edge's reprojection by
    ``tolerance`` grid px (mean over its cells), at most ``iters``; returns how many ran."""
    coords = graph.buffer.reproject(graph.ii, graph.jj).coords
    for k in range(iters):
        graph.update(t0, t1, motion_only=True)
        moved, coords = coords, graph.buffer.reproject(graph.ii, graph.jj).coords
        d = coords - moved  # planar: hypot, not the slow strided norm(dim=-1)
        if float(torch.hypot(d[..., 0], d[..., 1]).mean(dim=(1, 2)).max()) < tolerance:
            return k + 1
    return iters


def fill_trajectory(buffer: KeyframeBuffer, matcher: Matcher,
                    frames: Sequence[tuple[int, float]],
                    load: Callable[[int], tuple[Tensor, Tensor | None]],
                    *, iters: int, ba: BAOptions, chunk: int, tolerance: float = 0.0,
                    skip: set[int] = frozenset(),
                    trusted: Callable[[float | None], bool] = lambda c: True,
                    registrar: SparseRegistrar | None = None, min_agreement: float = 0.8,
                    progress: Callable[[int, int], None] | None = None) -> tuple[Tensor, dict[int, FrameQuality]]:
    """World-to-camera poses ``(len(frames), 7)`` for ``frames`` = (frame_id, timestamp), and the
    quality of each frame by its index in ``frames``.  ``load(frame_id)`` gives a frame's image
    ``(3, H, W) uint8`` and sensor inverse depth on the grid (or None), read only for the frames
    it places, a chunk at a time; each chunk gets at most ``iters`` updates (:func:`converge`
    with ``tolerance``; 0: all of them).

    Keyframes take their optimised pose directly; frames in ``skip`` (already lost) get NaN.  A
    filled frame whose edge confidence is not ``trusted`` is kept if its pose explains
    ``min_agreement`` of its verified SIFT matches with the keyframe before it (low overlap, not a
    wrong pose); otherwise it is placed again by the ``registrar``'s
    sparse features against its two keyframes and refined again; unless the refined pose then
    explains ``min_agreement`` of its verified SIFT matches, it is marked lost and its pose is NaN.
    """
    n = buffer.n
    kf_times = buffer.tstamps[:n].clone()
    by_id = {int(f): k for k, f in enumerate(buffer.frame_ids[:n].tolist())}
    out = torch.zeros(len(frames), 7, dtype=buffer.dtype, device=buffer.device)
    quality: dict[int, FrameQuality] = {}
    todo = []
    for idx, (fid, t) in enumerate(frames):
        if fid in by_id:
            out[idx] = buffer.poses[by_id[fid]]
        elif fid in skip:
            out[idx] = float("nan")
        else:
            todo.append(idx)
    parts = [todo[s:s + chunk] for s in range(0, len(todo), chunk)]
    with ThreadPoolExecutor(max_workers=1) as reader:  # the next chunk read while this one runs
        ahead = reader.submit(_load_all, load, frames, parts[0]) if parts else None
        for c, part in enumerate(parts):
            loaded, ahead = ahead.result(), (reader.submit(_load_all, load, frames, parts[c + 1])
                                             if c + 1 < len(parts) else None)
            _fill_chunk(buffer, matcher, frames, part, loaded, kf_times, out, quality, iters=iters,
                        ba=ba, tolerance=tolerance, trusted=trusted, registrar=registrar,
                        min_agreement=min_agreement)
            if progress:
                progress(min((c + 1) * chunk, len(todo)), len(todo))
    return out, quality


def _load_all(load: Callable[[int], tuple[Tensor, Tensor | None]],
              frames: Sequence[tuple[int, float]], part: list[int]) -> list[tuple[Tensor, Tensor | None]]:
    """``load`` of the frames ``part`` (indices into ``frames``)."""
    return [load(frames[idx][0]) for idx in part]


def _fill_chunk(buffer, matcher, frames, part, loaded, kf_times, out, quality, *, iters, ba,
                tolerance, trusted, registrar, min_agreement) -> None:
    """Place the frames ``part`` (indices into ``frames``, their image and sensor depth
    ``loaded``) into ``out`` and ``quality``, as :func:`fill_trajectory` describes."""
    n = buffer.n
    ii, jj, refs = [], [], []
    for m, idx in enumerate(part):
        fid, t = frames[idx]
        image, sens = loaded[m]
        k0, k1 = bracket(kf_times, t)
        slot = buffer.append(fid, t, matcher.features(image), sens)
        buffer.poses[slot] = interpolate_pose(buffer.poses[k0], buffer.poses[k1],
                                              float(kf_times[k0]), float(kf_times[k1]), t)
        buffer.disps[slot] = initial_disparity(buffer, k0, k1, t, sens)
        refs.append(sorted({k0, k1}))
        for k in refs[-1]:
            ii.append(k)
            jj.append(slot)
            if sens is not None:  # its own depth against the keyframe too
                ii.append(slot)
                jj.append(k)
    graph = FactorGraph(buffer, matcher, ba=ba)
    graph.add_factors(ii, jj)
    converge(graph, n, n + len(part), iters, tolerance)
    conf = [graph.confidence(n + m) for m in range(len(part))]
    failed = [m for m, c in enumerate(conf) if not trusted(c)]
    if registrar is not None:  # low overlap rather than a wrong pose: it explains its matches
        failed = [m for m in failed if not _confirmed(registrar, buffer, refs[m][0], n + m,
                                                       conf[m], frames[part[m]][0], min_agreement)]
    placed = {}
    if failed and registrar is not None:
        for m in failed:
            found = registrar.register(buffer, n + m, refs[m])
            if found is not None:
                placed[m] = found
        if placed:
            converge(graph, n, n + len(part), iters, tolerance)
            conf = [graph.confidence(n + m) for m in range(len(part))]
    for m, idx in enumerate(part):
        found = placed.get(m)
        inliers = found.inliers if found else 0
        if m in failed and (found is None or registrar.agreement(buffer, found.reference, n + m)[0]
                            < min_agreement):
            LOG.info("frame %d lost: its filled pose fails its check (edge confidence %s) and "
                     "features do not place it", frames[idx][0],
                     "none" if conf[m] is None else f"{conf[m]:.3f}", extra={"event": "filled_lost"})
            quality[idx] = FrameQuality("lost", conf[m], inliers)
            out[idx] = float("nan")
        else:
            if found:
                LOG.info("frame %d placed by %d SIFT matches (its filled pose failed its check)",
                         frames[idx][0], inliers, extra={"event": "filled_placed_by_features"})
            quality[idx] = FrameQuality("registered" if found else "filled", conf[m], inliers,
                                        residual=graph.residual(n + m))
            out[idx] = buffer.poses[n + m]
    buffer.truncate(n)
