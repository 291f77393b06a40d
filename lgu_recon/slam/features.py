"""Where the keyframes' matcher features live: the recently used ones in memory, the others in
a temporary directory on disk.

A keyframe's features (classical matcher at 320x240: 77 KB of grey and 154 KB of texture; the
network's correlation and context maps several times that) are most of what the SLAM holds per
keyframe, and only the frontend's window and the edges of one global-BA frame pair are in use at
a time.  Held all in memory, they grow with the length of the video: 555 keyframes, 128 MB, at
the end of the synthetic room's 4000-frame walk.  The store keeps ``resident`` of them in memory
(least recently used out first) and writes the others once to disk, from where a later use reads
them back; or, given the function that makes them (the filler's, from the frames), forgets them
and makes them again when asked.
"""

from __future__ import annotations

import shutil
import tempfile
import weakref
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path

import torch

Tensor = torch.Tensor

RESIDENT = 64
"""Keyframes whose features stay in memory at least (the SLAM keeps twice the frontend's window
where that is more): the frontend's window (``tracking.frontend_window``, 25 by default), the
filler's chunk of frames (16) and its keyframes, and the global BA's neighbourhood of one frame
with room to spare; 15 MB for the classical matcher at 320x240."""


class FeatureStore:
    """Features by key (the frame's input index), ``resident`` of them in memory; with
    ``make(key)`` every key has features, made when first asked for and made again once they
    have left the memory."""

    def __init__(self, resident: int = RESIDENT,
                 make: Callable[[int], dict[str, Tensor]] | None = None):
        if resident < 1:
            raise ValueError(f"a feature store holds at least one frame in memory, not {resident}")
        self.resident, self.make = resident, make
        self._memory: OrderedDict[int, dict[str, Tensor]] = OrderedDict()
        self._on_disk: set[int] = set()
        self._dir: Path | None = None  # made at the first write

    def put(self, key: int, features: dict[str, Tensor]) -> None:
        """Store ``features`` under ``key``, replacing what it held."""
        self.drop(key)
        self._memory[key] = features
        self._evict()

    def get(self, key: int) -> dict[str, Tensor]:
        """The features under ``key``, read back from disk when they were written out."""
        features = self._memory.get(key)
        if features is not None:
            self._memory.move_to_end(key)
            return features
        if key in self._on_disk:
            features = torch.load(self._path(key), weights_only=True)
        elif self.make is not None:
            features = self.make(key)
        else:
            raise KeyError(f"no features stored for frame {key}")
        self._memory[key] = features
        self._evict()
        return features

    def drop(self, key: int) -> None:
        """Forget ``key`` (nothing when it is not stored)."""
        self._memory.pop(key, None)
        if key in self._on_disk:
            self._on_disk.discard(key)
            self._path(key).unlink(missing_ok=True)

    @property
    def in_memory(self) -> int:
        return len(self._memory)

    def _evict(self) -> None:
        while len(self._memory) > self.resident:
            key, features = self._memory.popitem(last=False)
            if self.make is None and key not in self._on_disk:  # once: they do not change
                torch.save(features, self._path(key))
                self._on_disk.add(key)

    def _path(self, key: int) -> Path:
        if self._dir is None:
            self._dir = Path(tempfile.mkdtemp(prefix="lgu-recon-features-"))
            weakref.finalize(self, shutil.rmtree, self._dir, ignore_errors=True)
        return self._dir / f"{key}.pt"
