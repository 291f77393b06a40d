"""The factor graph: which frame pairs constrain each other, and one update of the state.

Active edges get fresh correspondences from the matcher on every update; edges that age out of
the frontend window become inactive and keep their last targets and weights, so they still take
part in the BA as fixed measurements (DROID-SLAM's policy).
"""

from __future__ import annotations

from dataclasses import replace

import torch

from ..config.options import BAOptions
from ..matchers.base import Matcher
from ..ops.ba import FocalFit, calibrating_ba, dense_ba
from .buffer import KeyframeBuffer

Tensor = torch.Tensor

_STATE = ("ii", "jj", "age", "target", "weight", "ii_inac", "jj_inac", "target_inac", "weight_inac",
          "damping")


def _long(x, device) -> Tensor:
    return torch.as_tensor(x, dtype=torch.long, device=device).reshape(-1)


def clear_of_border(valid: Tensor, targets: Tensor) -> Tensor:
    """``(E, h, w) bool``: the correspondences whose source grid pixel and, where it lands
    inside the image, target lie in ``valid (h, w)`` (outside undistortion's black border)."""
    h, w = valid.shape
    u, v = targets[..., 0].round().long(), targets[..., 1].round().long()
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    landed = valid[v.clamp(0, h - 1), u.clamp(0, w - 1)]
    return valid[None] & (~inside | landed)


class FactorGraph:
    """Edges over the slots of a :class:`KeyframeBuffer`, and the update that uses them."""

    def __init__(self, buffer: KeyframeBuffer, matcher: Matcher, *, max_factors: int = -1,
                 ba: BAOptions = BAOptions()):
        self.buffer, self.matcher = buffer, matcher
        self.max_factors = max_factors
        self.ba = ba
        # a key of FOCAL_PARAMS: the BA also moves the focal (buffer.intrinsics); None: fixed
        self.free_focal: str | None = None
        self.focal_fit: FocalFit | None = None  # of the last update with the focal free
        dev = buffer.device
        h, w = buffer.grid_size
        empty = torch.zeros(0, dtype=torch.long, device=dev)
        self.ii, self.jj, self.age = empty, empty.clone(), empty.clone()
        self.ii_inac, self.jj_inac = empty.clone(), empty.clone()
        z = torch.zeros(0, h, w, 2, dtype=buffer.dtype, device=dev)
        self.target, self.weight = z, z.clone()
        self.target_inac, self.weight_inac = z.clone(), z.clone()
        self.damping = torch.zeros(buffer.capacity, h, w, dtype=buffer.dtype, device=dev)

    def __len__(self) -> int:
        return len(self.ii)

    def _damping(self) -> Tensor:
        """The damping per slot ``(capacity, h, w)``, grown with the buffer."""
        grow = self.buffer.capacity - len(self.damping)
        if grow > 0:
            self.damping = torch.cat([self.damping, self.damping.new_zeros(grow, *self.damping.shape[1:])])
        return self.damping

    def snapshot(self) -> dict[str, Tensor]:
        """A copy of the edges and their measurements, for :meth:`restore`."""
        return {name: getattr(self, name).clone() for name in _STATE}

    def restore(self, state: dict[str, Tensor]) -> None:
        for name in _STATE:
            setattr(self, name, state[name].clone())

    def confidence(self, k: int) -> float | None:
        """Mean weight of the active edges touching slot ``k`` (their latest measurement); None
        when it has none."""
        touching = (self.ii == k) | (self.jj == k)
        if not bool(touching.any()):
            return None
        return float(self.weight[touching].mean())

    def residual(self, k: int | None = None) -> float | None:
        """Confidence-weighted mean distance, in working pixels, between the flow targets of the
        active edges touching slot ``k`` (None: all active edges) and where the current poses and
        depths reproject their pixels (the BA's own residual); None when there is no edge."""
        touching = torch.ones_like(self.ii, dtype=torch.bool) if k is None else (
            (self.ii == k) | (self.jj == k))
        if not bool(touching.any()):
            return None
        coords = self.buffer.reproject(self.ii[touching], self.jj[touching]).coords
        w = self.weight[touching].mean(-1)
        d = self.target[touching] - coords
        r = torch.hypot(d[..., 0], d[..., 1])  # norm(dim=-1) over planar coordinates is slow
        return float((w * r).sum() / w.sum().clamp(min=1e-12)) * self.buffer.grid.stride

    def _existing(self) -> set[tuple[int, int]]:
        pairs = zip(torch.cat([self.ii, self.ii_inac]).tolist(), torch.cat([self.jj, self.jj_inac]).tolist())
        return set(pairs)

    def add_factors(self, ii, jj, remove: bool = False) -> None:
        """Add edges ``ii -> jj`` that do not exist yet; with ``remove``, retire the oldest
        active edges to stay within ``max_factors``."""
        dev = self.buffer.device
        ii, jj = _long(ii, dev), _long(jj, dev)
        seen = self._existing()
        keep, fresh = [], set()
        for k, (i, j) in enumerate(zip(ii.tolist(), jj.tolist())):
            if i != j and (i, j) not in seen and (i, j) not in fresh:
                keep.append(k)
                fresh.add((i, j))
        ii, jj = ii[keep], jj[keep]
        if len(ii) == 0:
            return
        if self.max_factors > 0 and remove and len(self.ii) + len(ii) > self.max_factors:
            n_drop = len(self.ii) + len(ii) - self.max_factors
            oldest = torch.argsort(self.age, descending=True, stable=True)[:n_drop]
            mask = torch.zeros(len(self.ii), dtype=torch.bool, device=dev)
            mask[oldest] = True
            self.remove_factors(mask, store=True)
        h, w = self.buffer.grid_size
        coords = self.buffer.reproject(ii, jj).coords
        self.ii, self.jj = torch.cat([self.ii, ii]), torch.cat([self.jj, jj])
        self.age = torch.cat([self.age, torch.zeros_like(ii)])
        self.target = torch.cat([self.target, coords])
        self.weight = torch.cat([self.weight, torch.zeros_like(coords)])

    def remove_factors(self, mask: Tensor, store: bool) -> None:
        """Drop the active edges in ``mask``; with ``store`` keep them as inactive measurements."""
        if store:
            self.ii_inac = torch.cat([self.ii_inac, self.ii[mask]])
            self.jj_inac = torch.cat([self.jj_inac, self.jj[mask]])
            self.target_inac = torch.cat([self.target_inac, self.target[mask]])
            self.weight_inac = torch.cat([self.weight_inac, self.weight[mask]])
        keep = ~mask
        self.ii, self.jj, self.age = self.ii[keep], self.jj[keep], self.age[keep]
        self.target, self.weight = self.target[keep], self.weight[keep]

    def forget_inactive(self, before: int) -> None:
        """Drop the inactive edges with an end before slot ``before``: the caller guarantees
        that no later update's window and no later edge search reaches them (the frontend: see
        :meth:`~lgu_recon.slam.frontend.Frontend.horizon`), so the map's old measurements are not
        held and copied at every retirement."""
        keep = (self.ii_inac >= before) & (self.jj_inac >= before)
        if bool(keep.all()):
            return
        for name in ("ii_inac", "jj_inac", "target_inac", "weight_inac"):
            setattr(self, name, getattr(self, name)[keep])

    def remove_keyframe(self, k: int) -> None:
        """Drop every edge touching slot ``k`` and renumber the slots above it (the buffer is
        shifted by the caller)."""
        for suffix in ("", "_inac"):
            ii, jj = getattr(self, "ii" + suffix), getattr(self, "jj" + suffix)
            keep = (ii != k) & (jj != k)
            for name in ("ii", "jj", "target", "weight") + (("age",) if suffix == "" else ()):
                attr = name + suffix
                setattr(self, attr, getattr(self, attr)[keep])
            for name in ("ii", "jj"):
                idx = getattr(self, name + suffix)
                setattr(self, name + suffix, idx - (idx > k).long())
        n = self.buffer.n
        damping = self._damping()
        damping[k:n - 1] = damping[k + 1:n].clone()

    def add_neighborhood_factors(self, t0: int, t1: int, r: int) -> None:
        """All pairs ``0 < |i - j| <= r`` of slots in ``[t0, t1)``."""
        ii, jj = torch.meshgrid(torch.arange(t0, t1), torch.arange(t0, t1), indexing="ij")
        d = (ii - jj).abs()
        keep = (d > 0) & (d <= r)
        self.add_factors(ii[keep], jj[keep])

    def add_proximity_factors(self, t0: int, t1: int, *, rad: int, nms: int, beta: float,
                              thresh: float, max_flow: float, remove: bool) -> None:
        """DROID's proximity edges between sources ``[t0, n)`` and targets ``[t1, n)``.

        Temporal neighbours within ``rad`` are always added (both directions); then pairs
        further apart, in ascending induced flow up to ``thresh``, with non-maximum suppression
        of radius ``nms`` around every chosen and existing edge; pairs over ``max_flow`` are
        never candidates.
        """
        n = self.buffer.n
        if n - t0 < 1 or n - t1 < 1:
            return
        dev = self.buffer.device
        ii, jj = torch.meshgrid(torch.arange(t0, n, device=dev), torch.arange(t1, n, device=dev),
                                indexing="ij")
        ii, jj = ii.reshape(-1), jj.reshape(-1)
        d = self.buffer.distance(ii, jj, beta).cpu()
        d[(ii - rad < jj).cpu()] = float("inf")
        d[d > max_flow] = float("inf")
        width = n - t1

        def index(i: int, j: int) -> int | None:  # of pair (i, j) in ii, jj
            return (i - t0) * width + (j - t1) if t0 <= i < n and t1 <= j < n else None

        def suppress(i: int, j: int) -> None:
            r = max(min(abs(i - j) - 2, nms), 0)
            for di in range(-r, r + 1):
                for dj in range(-r, r + 1):
                    if abs(di) + abs(dj) <= r:
                        k = index(i + di, j + dj)
                        if k is not None:
                            d[k] = float("inf")

        for i, j in self._existing():
            suppress(i, j)
        edges: list[tuple[int, int]] = []
        for i in range(t0, n):
            for j in range(max(i - rad - 1, 0), i):
                edges += [(i, j), (j, i)]
                k = index(i, j)
                if k is not None:
                    d[k] = float("inf")
        order = torch.argsort(d).tolist()
        for k in order:
            if d[k] > thresh:  # suppressed by a pair chosen before it, or too far
                continue
            if self.max_factors > 0 and len(edges) > self.max_factors:
                break
            i, j = ii[k].item(), jj[k].item()
            edges += [(i, j), (j, i)]
            suppress(i, j)
        if edges:
            e = torch.tensor(edges, device=dev)
            self.add_factors(e[:, 0], e[:, 1], remove=remove)

    def update(self, t0: int | None = None, t1: int | None = None, *, inactive_margin: int | None = None,
               lm: float | None = None, ep: float | None = None, iters: int | None = None,
               motion_only: bool = False) -> None:
        """Refresh correspondences of the active edges, then run BA on the window ``[t0, t1)``;
        with ``inactive_margin``, the inactive edges whose ends both lie at most that many slots
        before ``t0`` join the BA as fixed measurements."""
        if len(self.ii) == 0:
            return
        buf = self.buffer
        # the reprojection lives only through the match (E x h x w x 2 floats: a global BA's
        # thousands of edges hold it through the BA otherwise), and the last update's targets
        # and weights go before it makes the new ones (two more such tensors)
        self.target = self.weight = None
        corr = self.matcher.match(buf, self.ii, self.jj, buf.reproject(self.ii, self.jj).coords)
        self.target, self.weight = corr.targets, corr.weights
        if buf.valid is not None:
            self.weight = self.weight * clear_of_border(buf.valid, corr.targets)[..., None]
        kx, kidx = torch.unique(self.ii, return_inverse=True)
        sums = torch.zeros(len(kx), *corr.damping.shape[1:], dtype=buf.dtype, device=buf.device)
        sums.index_add_(0, kidx, corr.damping)
        counts = torch.bincount(kidx, minlength=len(kx)).to(buf.dtype)
        self._damping()[kx] = sums / counts[:, None, None]

        if t0 is None:
            t0 = max(1, int(self.ii.min()) + 1)
        if t1 is None:
            t1 = max(int(self.ii.max()), int(self.jj.max())) + 1
        ii, jj, target, weight = self.ii, self.jj, self.target, self.weight
        if inactive_margin is not None and len(self.ii_inac):
            m = (self.ii_inac >= t0 - inactive_margin) & (self.jj_inac >= t0 - inactive_margin)
            ii, jj = torch.cat([self.ii_inac[m], ii]), torch.cat([self.jj_inac[m], jj])
            target = torch.cat([self.target_inac[m], target])
            weight = torch.cat([self.weight_inac[m], weight])
        opts = replace(self.ba, lm=self.ba.lm if lm is None else lm, ep=self.ba.ep if ep is None else ep,
                       iters=self.ba.iters if iters is None else iters, motion_only=motion_only)
        n = buf.n
        sens = buf.disps_sens[:n] if bool((buf.disps_sens[:n] > 0).any()) else None
        if self.free_focal and not motion_only:
            poses, disps, buf.intrinsics, self.focal_fit = calibrating_ba(
                buf.poses[:n], buf.disps[:n], buf.intrinsics, target, weight, self.damping[:n],
                ii, jj, t0, t1, opts, disps_sens=sens, free=self.free_focal)
        else:
            poses, disps = dense_ba(buf.poses[:n], buf.disps[:n], buf.intrinsics, target, weight,
                                    self.damping[:n], ii, jj, t0, t1, opts, disps_sens=sens)
        buf.poses[:n], buf.disps[:n] = poses, disps
        self.age += 1
