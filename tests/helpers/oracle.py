"""Ground-truth inputs for the maps stage: a synthetic sequence as if tracking had been perfect.

:func:`ground_truth_inputs` turns a :class:`lgu_recon.synthetic.SyntheticSequence` into the
``(SlamResult, Sequence)`` pair :func:`lgu_recon.recon.maps.build_maps` takes, with exact poses and
the exact depth reduced to the 1/8 grid the way sensor depth enters the SLAM state
(:func:`lgu_recon.slam.system.sensor_disparity`), so the maps stage can be measured on its own.
Monocular runs have an arbitrary scale and frame; ``sim3`` puts the trajectory in one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lgu_recon.geometry import se3
from lgu_recon.geometry.grid import BLOCKS, Grid
from lgu_recon.io.calib import Calibration
from lgu_recon.io.frames import Frame, Sequence, sequence_from_frames
from lgu_recon.slam.quality import FrameQuality
from lgu_recon.slam.system import SlamResult, sensor_disparity


def apply_sim3(sim3: tuple[float, np.ndarray], poses_c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world poses ``(N, 7)`` of a world mapped by ``x -> s * (T x)`` with
    ``sim3 = (s, T)``, ``T (7,)`` an SE(3) pose."""
    s, T = sim3
    moved = se3.compose(torch.as_tensor(T, dtype=torch.float64)[None],
                        torch.as_tensor(poses_c2w, dtype=torch.float64)).numpy()
    moved[:, :3] *= s
    return moved


def undo_sim3(sim3: tuple[float, np.ndarray], points: np.ndarray) -> np.ndarray:
    """World points ``(N, 3)`` mapped back from the frame of :func:`apply_sim3`."""
    s, T = sim3
    inv = se3.inv(torch.as_tensor(T, dtype=torch.float64))
    return se3.act(inv[None], torch.as_tensor(points, dtype=torch.float64) / s).numpy()


def ground_truth_inputs(syn, keyframes: np.ndarray, metric: bool,
                        sim3: tuple[float, np.ndarray] | None = None,
                        name: str = "synthetic", grid: Grid = BLOCKS) -> tuple[SlamResult, Sequence]:
    """``(SlamResult, Sequence)`` of a synthetic sequence with perfect tracking.

    Args:
        syn: a ``SyntheticSequence`` (images ``(N, H, W, 3)``, depths, poses, intrinsics).
        keyframes: ``(K,)`` sorted frame indices.
        metric: True: RGB-D (frames carry sensor depth, metric scale); False: monocular (no sensor
            depth, poses and depth in the frame of ``sim3``).
        sim3: ``(s, T)`` similarity applied to the world for a monocular run, or None.
        grid: the grid the depth is reduced to (the classical matcher's by default).
    """
    n, H, W = syn.depths.shape
    keyframes = np.asarray(keyframes, dtype=np.int64)
    poses = syn.poses_c2w if sim3 is None else apply_sim3(sim3, syn.poses_c2w)
    scale = 1.0 if sim3 is None else float(sim3[0])
    disps = torch.stack([sensor_disparity(syn.depths[k], grid, "cpu", torch.float32)
                         for k in keyframes]) / scale
    intrinsics = np.asarray(syn.intrinsics, dtype=np.float64)
    quality = [FrameQuality("keyframe" if i in set(keyframes.tolist()) else "filled", 1.0, segment=0)
               for i in range(n)]
    result = SlamResult(poses_c2w=poses, keyframes=keyframes, keyframe_poses_c2w=poses[keyframes],
                        keyframe_disps=disps, grid=grid, metric=metric, quality=quality)
    frames = [Frame(i, float(syn.timestamps[i]), syn.images[i], syn.depths[i] if metric else None)
              for i in range(n)]
    seq = sequence_from_frames(frames, name=name, source=Path(name), intrinsics=intrinsics,
                               calibration=Calibration(*intrinsics, source="synthetic"),
                               original_size=(H, W),
                               image_paths=[Path(name) / "rgb" / f"{i:06d}.png" for i in range(n)])
    return result, seq
