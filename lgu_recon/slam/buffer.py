"""The keyframe buffer: the SLAM state (poses, inverse depths, matcher features).

Poses are world-to-camera ``[t, qxyzw]``; inverse depths live on the matcher's 1/8 grid
(:mod:`lgu_recon.geometry.grid`), whose intrinsics the buffer keeps.  Slots
``0 .. n-1`` are in use.  The capacity doubles when the slots run out, so that the state grows
with the keyframes rather than with the input's frames; removing a keyframe shifts the whole
tail, timestamps included (DROID-2022 keeps the removed frame's timestamp in the slot, which skews
the trajectory filler).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from ..geometry import projective, se3
from ..geometry.grid import Grid
from ..ops import projective_ext
from .features import FeatureStore

Tensor = torch.Tensor


SLOT_TENSORS = ("tstamps", "frame_ids", "poses", "disps", "disps_sens")
"""The buffer's tensors with one row per slot."""


def prefer_sensor(sens: Tensor, disp: Tensor) -> Tensor:
    """Inverse depth ``(..., h, w)``: the sensor's ``sens`` where it has one (> 0), ``disp``
    elsewhere."""
    return torch.where(sens > 0, sens, disp)


class KeyframeBuffer:
    """Fixed-capacity store of keyframes and their state; see the module docstring."""

    def __init__(self, capacity: int, image_size: tuple[int, int], intrinsics: Tensor, grid: Grid, *,
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                 valid: np.ndarray | None = None, features: FeatureStore | None = None):
        self.capacity = capacity
        self.image_size = tuple(image_size)
        self.grid = grid
        self.grid_size = grid.size(self.image_size)
        h, w = self.grid_size
        kw = {"device": device, "dtype": dtype}
        self.device, self.dtype = torch.device(device), dtype
        self.intrinsics = grid.intrinsics(torch.as_tensor(intrinsics, **kw))
        self.n = 0
        self.tstamps = torch.zeros(capacity, dtype=torch.float64, device=device)
        self.frame_ids = torch.zeros(capacity, dtype=torch.long, device=device)
        self.poses = se3.identity((capacity,), **kw)
        self.disps = torch.ones(capacity, h, w, **kw)
        self.disps_sens = torch.zeros(capacity, h, w, **kw)
        # by frame id (slots shift when a keyframe goes); most of them on disk (see FeatureStore)
        self.features = FeatureStore() if features is None else features
        # (h, w) bool: grid pixels clear of undistortion's black border (``valid``, working
        # resolution), the only ones whose correspondences count; None: all
        self.valid = None if valid is None else grid.cells_inside(torch.from_numpy(valid), grid.stride).to(device)

    def append(self, frame_id: int, tstamp: float, features: dict[str, Tensor],
               disp_sens: Tensor | None = None) -> int:
        """Add a keyframe (pose and depth are initialised by the caller); returns its slot."""
        if self.n >= self.capacity:
            self._grow(2 * self.capacity)
        k = self.n
        self.tstamps[k] = tstamp
        self.frame_ids[k] = frame_id
        self.poses[k] = se3.identity((), dtype=self.dtype, device=self.device)
        self.disps[k] = 1.0
        self.disps_sens[k] = 0.0 if disp_sens is None else disp_sens
        self.features.put(frame_id, features)
        self.n += 1
        return k

    def _grow(self, capacity: int) -> None:
        """Room for ``capacity`` slots, the slots in use copied (the others are set by
        :meth:`append`)."""
        for name in SLOT_TENSORS:
            old = getattr(self, name)
            new = old.new_empty((capacity, *old.shape[1:]))
            new[:len(old)] = old
            setattr(self, name, new)
        self.capacity = capacity

    def seed_disps(self, k: int | slice, estimate: Tensor) -> None:
        """Set the inverse depth of slots ``k`` to ``estimate``, the sensor's where it has one."""
        self.disps[k] = prefer_sensor(self.disps_sens[k], estimate.to(self.disps))

    def working_intrinsics(self) -> np.ndarray:
        """``(4,) float64``: the current intrinsics for the working images (the focal may have
        been estimated since the buffer was made)."""
        return self.grid.working_intrinsics(self.intrinsics.double()).cpu().numpy()

    def features_of(self, k: int) -> dict[str, Tensor]:
        return self.features.get(int(self.frame_ids[k]))

    def refeature(self, make: Callable[[int], dict[str, Tensor]]) -> None:
        """Replace every slot's features by ``make(frame_id)`` (the filler measures at its own
        resolution), each made when first asked for."""
        self.features = FeatureStore(self.features.resident, make=make)

    def remove(self, k: int) -> None:
        """Delete slot ``k``, shifting slots ``k+1 .. n-1`` down by one."""
        n = self.n
        self.features.drop(int(self.frame_ids[k]))
        for name in SLOT_TENSORS:
            t = getattr(self, name)
            t[k:n - 1] = t[k + 1:n].clone()
        self.n -= 1

    def truncate(self, n: int) -> None:
        """Drop slots ``n .. self.n - 1`` (temporary frames of the trajectory filler)."""
        for f in self.frame_ids[n:self.n].tolist():
            self.features.drop(f)
        self.n = n

    def snapshot(self) -> tuple[Tensor, Tensor]:
        """Copies of the poses and inverse depths of the slots in use, for :meth:`restore`."""
        return self.poses[:self.n].clone(), self.disps[:self.n].clone()

    def restore(self, state: tuple[Tensor, Tensor]) -> None:
        poses, disps = state
        self.poses[:len(poses)], self.disps[:len(disps)] = poses, disps

    def reproject(self, ii: Tensor, jj: Tensor, chunk: int = 256) -> projective.Reprojection:
        """Where the pixels of slots ``ii`` land in slots ``jj`` (no Jacobians), ``chunk`` edges
        at a time: the transform's temporaries are a dozen ``(E, h, w)`` planes, 190 MB for a
        global BA's 3330 edges at 40x30."""
        E = len(ii)
        if E <= chunk:
            return projective.projective_transform(self.poses, self.disps, self.intrinsics, ii, jj)
        h, w = self.grid_size
        coords = self.disps.new_empty(E, h, w, 2)
        valid = self.disps.new_empty(E, h, w)
        for s in range(0, E, chunk):
            part = projective.projective_transform(self.poses, self.disps, self.intrinsics,
                                                   ii[s:s + chunk], jj[s:s + chunk])
            coords[s:s + chunk], valid[s:s + chunk] = part.coords, part.valid
        return projective.Reprojection(coords, valid)

    def distance(self, ii: Tensor, jj: Tensor, beta: float, bidirectional: bool = True,
                 chunk: int = 256) -> Tensor:
        """Mean induced flow ``(E,)`` in grid pixels between slots ``ii`` and ``jj``, computed
        ``chunk`` edges at a time to bound memory."""
        n = self.n
        poses, disps = self.poses[:n], self.disps[:n]
        out = []
        for s in range(0, len(ii), chunk):
            a, b = ii[s:s + chunk], jj[s:s + chunk]
            d = projective_ext.induced_flow(poses, disps, self.intrinsics, a, b, beta=beta)
            if bidirectional:
                d = 0.5 * (d + projective_ext.induced_flow(poses, disps, self.intrinsics, b, a, beta=beta))
            out.append(d)
        return torch.cat(out) if out else torch.zeros(0, dtype=self.dtype, device=self.device)

    def normalize(self) -> float:
        """Scale the map so the mean inverse depth is 1 (monocular gauge); returns the factor."""
        n = self.n
        s = float(self.disps[:n].mean())
        if s > 0:
            self.disps[:n] /= s
            self.poses[:n, :3] *= s
        return s
