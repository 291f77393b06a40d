"""Training clips: TartanAir, TUM-style RGB-D folders and the synthetic room, with augmentation.

A *source* holds trajectories (frame counts) and loads the frames ``indices`` of one as a
:class:`Clip` at its own resolution; :func:`sample_clip` picks a clip whose neighbouring frames
move by a useful amount of ground-truth flow, :func:`augment` rescales, crops and colour-jitters
it, :func:`normalize_scale` gives it unit mean inverse depth, and :class:`ClipStream` yields
such clips forever (a ``torch`` ``IterableDataset``, one random stream per worker).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F

from .. import synthetic
from ..config.train import AugmentOptions, StreamOptions
from ..errors import InputError
from ..geometry import projective, se3
from ..geometry.grid import NETWORK
from ..io.decode import decode_depth, decode_image
from ..io.sources import associate_nearest, read_timestamped_list
from ..io.trajectory import read_tum

Tensor = torch.Tensor

TARTAN_INTRINSICS = (320.0, 320.0, 320.0, 240.0)
TARTAN_DEPTH_SCALE = 5.0
"""TartanAir depths and translations are divided by 5 (DROID's training setting)."""
TARTAN_AXES = [1, 2, 0, 4, 5, 3, 6]
"""TartanAir's pose_left.txt is NED camera-to-world; this column order gives the camera
convention (x right, y down, z forward), as DROID reorders it."""
TUM_DEPTH_SCALE = 5000.0
MIN_DISP = 0.01
"""Inverse depths below this (beyond 100 scene units) are left out of the scale normalisation."""


@dataclass
class Clip:
    """``T`` frames with ground truth."""

    images: Tensor  # (T, 3, H, W) uint8 RGB
    poses: Tensor  # (T, 7) float32 world-to-camera [t, q_xyzw]
    disps: Tensor  # (T, H, W) float32 inverse depth, 0 where unknown
    intrinsics: Tensor  # (4,) float32 [fx, fy, cx, cy] of the images

    def to(self, device) -> Clip:
        return Clip(*(x.to(device) for x in (self.images, self.poses, self.disps, self.intrinsics)))


class ClipSource(Protocol):
    """Trajectories of posed RGB-D frames."""

    def lengths(self) -> list[int]:
        """Frame count of each trajectory."""

    def load(self, trajectory: int, indices: list[int]) -> Clip:
        """Frames ``indices`` of ``trajectory`` at the source's resolution."""


def _from_c2w(poses_c2w: np.ndarray) -> Tensor:
    return se3.inv(torch.as_tensor(poses_c2w, dtype=torch.float64)).float()


def _inverse_depth(depth: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.where(depth > 0, 1.0 / np.where(depth > 0, depth, 1.0), 0.0).astype(np.float32)


def _stack(images: list[np.ndarray], depths: list[np.ndarray], poses_c2w: np.ndarray,
           intrinsics) -> Clip:
    return Clip(torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous(),
                _from_c2w(poses_c2w),
                torch.from_numpy(np.stack([_inverse_depth(d) for d in depths])),
                torch.tensor(intrinsics, dtype=torch.float32))


class SyntheticSource:
    """Endless clips of the project's synthetic room (:mod:`lgu_recon.synthetic`).

    Trajectory ``k`` is the ``walk`` path with phases ``seeds[k]`` through the room textured
    with the same seed; it is ``length`` frames long (the path loops every 80 frames).  Use
    disjoint ``seeds`` for training and held-out clips.
    """

    def __init__(self, size: tuple[int, int], seeds: list[int], length: int = 400,
                 hfov_deg: float = 60.0, supersample: int = 1):
        self.size, self.seeds, self.length = tuple(size), list(seeds), length
        self.intrinsics = synthetic.intrinsics_for(self.size, hfov_deg)
        self.supersample = supersample
        self._scenes: dict[int, synthetic.Scene] = {}

    def lengths(self) -> list[int]:
        return [self.length] * len(self.seeds)

    def load(self, trajectory: int, indices: list[int]) -> Clip:
        seed = self.seeds[trajectory]
        if seed not in self._scenes:
            self._scenes[seed] = synthetic.make_scene(seed)
        c2w = synthetic.camera_path(max(indices) + 1, "walk", seed)[indices]
        frames = [synthetic.render(self._scenes[seed], T, self.intrinsics, self.size, self.supersample)
                  for T in c2w]
        return _stack([f[0] for f in frames], [f[1] for f in frames], synthetic.matrix_to_pose(c2w),
                      self.intrinsics)


class TartanAirSource:
    """TartanAir: ``<root>/**/P*/`` folders with ``image_left/*.png``, ``depth_left/*.npy`` and
    ``pose_left.txt`` (640x480, fx = fy = 320).  Depths and translations are divided by 5 and the
    NED poses reordered to the camera convention, as DROID trains."""

    def __init__(self, root: Path):
        root = Path(root)
        self.trajectories = sorted(p.parent for p in root.rglob("pose_left.txt")
                                   if (p.parent / "image_left").is_dir())
        if not self.trajectories:
            raise InputError(f"{root}: no TartanAir trajectories (folders with pose_left.txt and "
                             "image_left/); point --data at the TartanAir root")
        self._frames = {}

    def _lists(self, k: int):
        if k not in self._frames:
            d = self.trajectories[k]
            images = sorted((d / "image_left").glob("*.png"))
            depths = sorted((d / "depth_left").glob("*.npy"))
            poses = np.loadtxt(d / "pose_left.txt", dtype=np.float64).reshape(-1, 7)
            if not (len(images) == len(depths) == len(poses)):
                raise InputError(f"{d}: {len(images)} images, {len(depths)} depth maps and "
                                 f"{len(poses)} poses; the three must match")
            self._frames[k] = (images, depths, poses)
        return self._frames[k]

    def lengths(self) -> list[int]:
        return [len(self._lists(k)[0]) for k in range(len(self.trajectories))]

    def load(self, trajectory: int, indices: list[int]) -> Clip:
        images, depths, poses = self._lists(trajectory)
        ims = [decode_image(images[i]) for i in indices]
        ds = []
        for i in indices:
            d = np.load(depths[i]).astype(np.float32) / TARTAN_DEPTH_SCALE
            ds.append(np.where(np.isfinite(d), d, 1.0))
        p = poses[indices][:, TARTAN_AXES].copy()
        p[:, :3] /= TARTAN_DEPTH_SCALE
        return _stack(ims, ds, p, TARTAN_INTRINSICS)


class TUMSource:
    """TUM-style RGB-D folders (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``, ``calib.txt``
    with ``fx fy cx cy``): ``root`` itself or its sub-folders.  Frames without depth or ground
    truth within 0.02 s are skipped."""

    def __init__(self, root: Path, depth_scale: float = TUM_DEPTH_SCALE):
        root = Path(root)
        folders = [root] if (root / "rgb.txt").is_file() else sorted(
            p.parent for p in root.glob("*/rgb.txt"))
        self.depth_scale = depth_scale
        self.sequences = [self._read(f) for f in folders]
        if not self.sequences:
            raise InputError(f"{root}: no TUM-style folder (rgb.txt, depth.txt, groundtruth.txt, "
                             "calib.txt) here or one level down")

    @staticmethod
    def _read(folder: Path):
        for name in ("depth.txt", "groundtruth.txt", "calib.txt"):
            if not (folder / name).is_file():
                raise InputError(f"{folder}: no {name}; training needs depth, ground-truth poses "
                                 "and calib.txt (fx fy cx cy)")
        rgb = read_timestamped_list(folder / "rgb.txt")
        depth = read_timestamped_list(folder / "depth.txt")
        gt = read_tum(folder / "groundtruth.txt")
        try:
            intr = [float(v) for v in (folder / "calib.txt").read_text().split()[:4]]
        except ValueError:
            intr = []
        if len(intr) != 4:
            raise InputError(f"{folder / 'calib.txt'}: expected 'fx fy cx cy' on the first line")
        times = np.array([t for t, _ in rgb])
        di = associate_nearest(times, np.array([t for t, _ in depth]), 0.02)
        gi = associate_nearest(times, gt.timestamps, 0.02)
        keep = (di >= 0) & (gi >= 0)
        frames = [(folder / rgb[k][1], folder / depth[di[k]][1], gt.poses[gi[k]])
                  for k in np.flatnonzero(keep)]
        return frames, intr

    def lengths(self) -> list[int]:
        return [len(frames) for frames, _ in self.sequences]

    def load(self, trajectory: int, indices: list[int]) -> Clip:
        frames, intr = self.sequences[trajectory]
        picked = [frames[i] for i in indices]
        return _stack([decode_image(f[0]) for f in picked],
                      [decode_depth(f[1], self.depth_scale) for f in picked],
                      np.stack([f[2] for f in picked]), intr)


def open_source(data: str | Path, kind: str = "auto", size: tuple[int, int] = (384, 512),
                seeds: list[int] | None = None) -> ClipSource:
    """The source for ``--data``: ``synthetic`` (the room), a TartanAir root, or TUM folders."""
    if kind == "synthetic" or (kind == "auto" and str(data) == "synthetic"):
        return SyntheticSource(size, seeds if seeds is not None else list(range(8)))
    path = Path(data)
    if not path.is_dir():
        raise InputError(f"{path}: no such data folder; pass a TartanAir root, a TUM-style "
                         "folder, or 'synthetic'")
    if kind == "tartanair" or (kind == "auto" and any(path.rglob("pose_left.txt"))):
        return TartanAirSource(path)
    if kind in ("tum", "auto"):
        return TUMSource(path)
    raise InputError(f"unknown dataset kind {kind!r}; use auto, synthetic, tartanair or tum")


def clip_flow(clip: Clip) -> Tensor:
    """Mean ground-truth flow between neighbouring frames ``(T-1,)``, in image pixels."""
    T = len(clip.poses)
    i = torch.arange(T - 1)
    disps = NETWORK.pick(clip.disps)
    K = NETWORK.intrinsics(clip.intrinsics)
    fwd = projective.induced_flow(clip.poses, disps, K, i, i + 1)
    bwd = projective.induced_flow(clip.poses, disps, K, i + 1, i)
    return NETWORK.stride * 0.5 * (fwd + bwd)


def sample_clip(source: ClipSource, n_frames: int, rng: np.random.Generator, *,
                fmin: float = 8.0, fmax: float = 96.0, max_stride: int = 8, tries: int = 10) -> Clip:
    """A clip of ``n_frames`` with a random trajectory, start and frame stride, redrawn (up to
    ``tries`` times) until every neighbouring pair moves by ``fmin`` to ``fmax`` pixels of
    mean flow; the last draw is kept if none qualifies."""
    lengths = source.lengths()
    usable = [k for k, n in enumerate(lengths) if n >= n_frames]
    if not usable:
        raise InputError(f"no trajectory has {n_frames} frames (longest: {max(lengths, default=0)})")
    clip = None
    for _ in range(max(tries, 1)):
        k = usable[int(rng.integers(len(usable)))]
        stride = int(rng.integers(1, min(max_stride, (lengths[k] - 1) // max(n_frames - 1, 1)) + 1))
        start = int(rng.integers(0, lengths[k] - stride * (n_frames - 1)))
        clip = source.load(k, list(range(start, start + stride * n_frames, stride)))
        flow = clip_flow(clip)
        if bool(((flow >= fmin) & (flow <= fmax)).all()):
            break
    return clip


def _gray(x: Tensor) -> Tensor:
    return (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2])[:, None]


def color_jitter(images: Tensor, brightness: float, contrast: float, saturation: float,
                 hue: float, grayscale: bool) -> Tensor:
    """Float RGB ``(T, 3, H, W)`` in [0, 255] with one set of factors for the whole clip."""
    x = images * brightness
    x = (x - _gray(x).mean()) * contrast + _gray(x).mean()
    x = (x - _gray(x)) * saturation + _gray(x)
    if hue:  # rotate the chroma plane of YIQ
        yiq = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]],
                           dtype=x.dtype)
        c, s = math.cos(2 * math.pi * hue), math.sin(2 * math.pi * hue)
        rot = torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=x.dtype)
        m = torch.linalg.inv(yiq) @ rot @ yiq
        x = torch.einsum("ij,tjhw->tihw", m, x)
    if grayscale:
        x = _gray(x).expand_as(x)
    return x.clamp(0, 255)


def augment(clip: Clip, options: AugmentOptions, rng: np.random.Generator) -> Clip:
    """Rescale (images bilinear, depth nearest), centre-crop to ``options.size`` and
    colour-jitter a clip; intrinsics follow."""
    H, W = clip.images.shape[-2:]
    oh, ow = options.size
    s = max(oh / H, ow / W) * 2.0 ** rng.uniform(*options.log2_scale)
    nh, nw = max(oh, math.ceil(H * s)), max(ow, math.ceil(W * s))
    sx, sy = nw / W, nh / H
    images = clip.images.float()
    if (nh, nw) != (H, W):
        images = F.interpolate(images, size=(nh, nw), mode="bilinear", align_corners=False,
                               antialias=nh < H)
    disps = F.interpolate(clip.disps[:, None], size=(nh, nw), mode="nearest")[:, 0]
    y0, x0 = (nh - oh) // 2, (nw - ow) // 2
    images, disps = images[..., y0:y0 + oh, x0:x0 + ow], disps[..., y0:y0 + oh, x0:x0 + ow]
    fx, fy, cx, cy = clip.intrinsics.tolist()
    intr = torch.tensor([fx * sx, fy * sy, (cx + 0.5) * sx - 0.5 - x0, (cy + 0.5) * sy - 0.5 - y0])
    j = options.jitter
    images = color_jitter(images, *rng.uniform(1 - j, 1 + j, 3), rng.uniform(-options.hue, options.hue),
                          bool(rng.random() < options.grayscale_prob))
    return Clip(images.round().to(torch.uint8), clip.poses, disps.contiguous(), intr)


def normalize_scale(clip: Clip) -> Clip:
    """Scale the scene so that the clip's mean inverse depth (over depths closer than 100) is 1."""
    d = clip.disps[clip.disps > MIN_DISP]
    if len(d) == 0:
        return clip
    s = float(d.mean())
    poses = clip.poses.clone()
    poses[:, :3] *= s
    return replace(clip, poses=poses, disps=clip.disps / s)


class ClipStream(torch.utils.data.IterableDataset):
    """Endless augmented, scale-normalised clips of a source; worker ``k`` uses seed ``seed + k``."""

    def __init__(self, source: ClipSource, options: StreamOptions = StreamOptions(), seed: int = 0):
        super().__init__()
        self.source, self.options, self.seed = source, options, seed

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        rng = np.random.default_rng(self.seed + (info.id if info is not None else 0))
        o = self.options
        while True:
            clip = sample_clip(self.source, o.n_frames, rng, fmin=o.fmin, fmax=o.fmax,
                               max_stride=o.max_stride)
            yield normalize_scale(augment(clip, o.augment, rng))
