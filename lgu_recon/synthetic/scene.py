"""The synthetic room: its geometry and procedural textures, camera paths and pose helpers."""

from __future__ import annotations

import math
import string
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation



ROOM_X = (-3.2, 3.2)
"""Room extent along world x (metres): the left and right walls."""
ROOM_Z = (-2.0, 8.5)
"""Room extent along world z (metres): the back and far walls."""
CEILING_Y = -1.5
"""World y of the ceiling (y points down)."""
FLOOR_Y = 1.3
"""World y of the floor: the camera path runs at y ~ 0, 1.3 m above it."""

BOXES = (
    (-1.6, 4.6, 1.0, 0.8, 1.2),
    (0.4, 5.2, 0.8, 0.8, 0.7),
    (1.8, 6.6, 1.2, 1.0, 2.0),
    (2.3, 3.6, 0.4, 0.4, FLOOR_Y - CEILING_Y),
    (-0.6, 7.3, 1.4, 0.6, 1.6),
)
"""Boxes standing on the floor: ``(centre x, centre z, size x, size z, height)`` in metres.
A box as high as the room (the pillar) has no top face."""

PANELS = (
    ((-0.3, CEILING_Y + 0.25, 4.2), (1.4, 0.0, 0.0), (0.0, 0.75, 0.0)),
    ((ROOM_X[0] + 0.05, FLOOR_Y - 1.6, 1.4), (0.0, 0.0, 1.6), (0.55, 1.6, 0.0)),
)
"""Free rectangles ``(origin, edge_u, edge_v)``: a sign hanging from the ceiling facing the camera
and a board leaning against the left wall."""

TEXEL_SIZE = 0.01
"""Texture resolution: metres per texel at mip level 0."""

WALK_PERIOD = 80
"""Frames per loop of the ``walk`` and ``pan`` paths."""

DEPTH_SCALE = 5000.0
"""TUM depth PNG convention: stored value = depth in metres * DEPTH_SCALE, 0 = invalid."""



@dataclass(frozen=True)
class Scene:
    """Textured planar rectangles ``origins[k] + a * edges_u[k] + b * edges_v[k]``, a, b in [0, 1].

    Texture coordinate ``a`` runs along the columns, ``b`` along the rows of rectangle ``k``'s
    texture.  All mip levels of all textures are stored flattened (row-major) in one atlas.

    Attributes:
        origins: ``(K, 3)`` float64 world corner of each rectangle.
        edges_u: ``(K, 3)`` float64 edge along the texture columns.
        edges_v: ``(K, 3)`` float64 edge along the texture rows (orthogonal to ``edges_u``).
        atlas: ``(T, 3)`` float32 RGB texels in [0, 255].
        mip_offset: ``(K, L)`` int64 atlas index of texel (0, 0) of level ``l`` of rectangle ``k``
            (levels past a texture's coarsest repeat the coarsest).
        mip_shape: ``(K, L, 2)`` int64 ``(rows, cols)`` of each level.
        texel_size: metres per texel at level 0.
    """

    origins: np.ndarray
    edges_u: np.ndarray
    edges_v: np.ndarray
    atlas: np.ndarray
    mip_offset: np.ndarray
    mip_shape: np.ndarray
    texel_size: float



def pose_to_matrix(poses: np.ndarray) -> np.ndarray:
    """``[tx ty tz qx qy qz qw]`` poses ``(..., 7)`` -> matrices ``(..., 4, 4)`` float64."""
    poses = np.asarray(poses, dtype=np.float64)
    flat = poses.reshape(-1, 7)
    T = np.tile(np.eye(4), (len(flat), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(flat[:, 3:]).as_matrix()
    T[:, :3, 3] = flat[:, :3]
    return T.reshape(*poses.shape[:-1], 4, 4)


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """Matrices ``(..., 4, 4)`` -> poses ``[tx ty tz qx qy qz qw]`` ``(..., 7)``, ``qw >= 0``."""
    T = np.asarray(T, dtype=np.float64)
    flat = T.reshape(-1, 4, 4)
    quats = Rotation.from_matrix(flat[:, :3, :3]).as_quat()
    quats[quats[:, 3] < 0] *= -1.0
    return np.concatenate([flat[:, :3, 3], quats], axis=1).reshape(*T.shape[:-2], 7)


def intrinsics_for(size: tuple[int, int], hfov_deg: float = 60.0) -> np.ndarray:
    """Square-pixel pinhole intrinsics ``(4,)`` ``[fx fy cx cy]`` for an ``(H, W)`` image.

    ``fx = fy`` gives a horizontal field of view of ``hfov_deg``; the principal point is the image
    centre ``((W - 1) / 2, (H - 1) / 2)`` (pixel centres at integer coordinates).
    """
    h, w = size
    f = 0.5 * w / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([f, f, (w - 1) / 2.0, (h - 1) / 2.0])


def _room_rects() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(origin, edge_u, edge_v)`` of every rectangle of the room, its boxes and panels."""
    (x0, x1), (z0, z1), height = ROOM_X, ROOM_Z, FLOOR_Y - CEILING_Y
    quads = [
        ((x0, FLOOR_Y, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        ((x0, CEILING_Y, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        ((x0, CEILING_Y, z0), (0, 0, z1 - z0), (0, height, 0)),
        ((x1, CEILING_Y, z0), (0, 0, z1 - z0), (0, height, 0)),
        ((x0, CEILING_Y, z1), (x1 - x0, 0, 0), (0, height, 0)),
        ((x0, CEILING_Y, z0), (x1 - x0, 0, 0), (0, height, 0)),
    ]
    for cx, cz, sx, sz, h in BOXES:
        bx0, bx1, bz0, bz1, top = cx - sx / 2, cx + sx / 2, cz - sz / 2, cz + sz / 2, FLOOR_Y - h
        quads += [
            ((bx0, top, bz0), (sx, 0, 0), (0, h, 0)),
            ((bx0, top, bz1), (sx, 0, 0), (0, h, 0)),
            ((bx0, top, bz0), (0, 0, sz), (0, h, 0)),
            ((bx1, top, bz0), (0, 0, sz), (0, h, 0)),
        ]
        if h < height:
            quads.append(((bx0, top, bz0), (sx, 0, 0), (0, 0, sz)))
    quads += list(PANELS)
    return [tuple(np.asarray(q, dtype=np.float64) for q in quad) for quad in quads]


def _fractal_noise(shape: tuple[int, int], channels: int, scales: tuple[int, ...],
                   rng: np.random.Generator) -> np.ndarray:
    """Sum of smooth Gaussian noise octaves, each of unit std: ``(h, w, channels)`` float32, std ~1.

    Octave ``s`` is white noise on a grid of spacing ``s`` texels, upsampled bicubically.
    """
    h, w = shape
    out = np.zeros((h, w, channels), np.float32)
    for s in scales:
        grid = rng.standard_normal((h // s + 4, w // s + 4, channels)).astype(np.float32)
        up = cv2.resize(grid, (grid.shape[1] * s, grid.shape[0] * s), interpolation=cv2.INTER_CUBIC)
        up = up.reshape(up.shape[0], up.shape[1], channels)[s:s + h, s:s + w]
        out += up / up.std()
    return out / math.sqrt(len(scales))


def _marks(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Random blobs, strokes and letters: colour offsets ``(h, w, 3)`` float32 in [-1, 1], 0: none.

    Counts scale with the area, so the density is the same on every surface.
    """
    h, w = shape
    canvas = np.full((h, w, 3), 128, np.uint8)
    area = h * w

    def colour() -> tuple[int, int, int]:
        return tuple(int(c) for c in rng.integers(0, 256, 3))

    def point() -> tuple[int, int]:
        return int(rng.integers(0, w)), int(rng.integers(0, h))

    for _ in range(area // 1200):
        axes = np.exp(rng.uniform(math.log(3), math.log(40), 2)).astype(int)
        cv2.ellipse(canvas, point(), (int(axes[0]), int(axes[1])), float(rng.uniform(0, 180)),
                    0, 360, colour(), -1, cv2.LINE_AA)
    for _ in range(area // 4000):
        steps = rng.normal(0, 25, (int(rng.integers(3, 9)), 2)).cumsum(0) + point()
        cv2.polylines(canvas, [steps.astype(np.int32)], False, colour(), int(rng.integers(1, 5)),
                      cv2.LINE_AA)
    letters = string.ascii_uppercase + string.digits
    for _ in range(area // 5000):
        text = "".join(rng.choice(list(letters), int(rng.integers(2, 7))))
        cv2.putText(canvas, text, point(), int(rng.integers(0, 8)), float(rng.uniform(0.4, 1.6)),
                    colour(), int(rng.integers(1, 4)), cv2.LINE_AA)
    return (canvas.astype(np.float32) - 128.0) / 127.0


def make_texture(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A procedural texture ``(h, w, 3)`` float32 RGB in [0, 255].

    Luminance noise at 2..128 texels, colour noise at 8..128 texels, plus blobs, strokes and
    letters; the noise shows through the marks, so no region is flat.
    """
    lum = _fractal_noise(shape, 1, (2, 4, 8, 16, 32, 64, 128), rng)
    chroma = _fractal_noise(shape, 3, (8, 32, 128), rng)
    tex = 128.0 + 40.0 * lum + 28.0 * chroma + 75.0 * _marks(shape, rng)
    return np.clip(tex, 0.0, 255.0)


def _mipmaps(texture: np.ndarray) -> list[np.ndarray]:
    """Gaussian pyramid of ``(h, w, 3)`` float32, halving until the short side is below 8 texels."""
    levels = [texture]
    while min(levels[-1].shape[:2]) >= 8:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def make_scene(seed: int = 0) -> Scene:
    """The textured room: fixed geometry (module constants), textures drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    rects = _room_rects()
    pyramids = []
    for _, edge_u, edge_v in rects:
        shape = (math.ceil(np.linalg.norm(edge_v) / TEXEL_SIZE),
                 math.ceil(np.linalg.norm(edge_u) / TEXEL_SIZE))
        pyramids.append(_mipmaps(make_texture(shape, rng)))
    shapes = [[tex.shape[:2] for tex in pyramid] for pyramid in pyramids]
    n_levels = max(len(levels) for levels in shapes)
    mip_shape = [levels + levels[-1:] * (n_levels - len(levels)) for levels in shapes]
    mip_offset, start = [], 0
    for levels in shapes:
        level_starts = [start + int(n) for n in np.cumsum([0] + [r * c for r, c in levels[:-1]])]
        mip_offset.append(level_starts + level_starts[-1:] * (n_levels - len(levels)))
        start += sum(r * c for r, c in levels)
    return Scene(
        origins=np.stack([r[0] for r in rects]),
        edges_u=np.stack([r[1] for r in rects]),
        edges_v=np.stack([r[2] for r in rects]),
        atlas=np.concatenate([t.reshape(-1, 3) for p in pyramids for t in p]).astype(np.float32),
        mip_offset=np.array(mip_offset, np.int64),
        mip_shape=np.array(mip_shape, np.int64),
        texel_size=TEXEL_SIZE,
    )


def camera_path(n_frames: int, kind: str = "walk", seed: int = 0) -> np.ndarray:
    """Smooth camera-to-world poses ``(N, 4, 4)`` float64 inside the room.

    Kinds (``theta = 2 pi i / WALK_PERIOD`` for frame ``i``):

    - ``walk``: the centre runs an ellipse ``x = 1.1 sin(theta)``, ``z = 1.3 (1 - cos(theta))``
      (forward and sideways, 8.6-10.2 cm a frame) with a 5 cm vertical bob; yaw 0.2 rad (turning
      with the sideways motion), pitch 0.06 rad (around 0.05 rad down) and roll 0.04 rad oscillate
      at 1, 2 and 3 cycles per loop.  Median image motion at 320 px wide, 60 deg: 2.6-11 px a frame.
    - ``pan``: a fixed centre at the origin, yaw 0.35 rad, pitch and roll as ``walk`` (pure
      rotation).
    - ``static``: frame 0 of ``walk`` repeated (a camera that never moves).
    - ``slide``: the centre as ``walk``, the orientation fixed at ``walk``'s mean (pure
      translation: the focal length is not observable, see :mod:`lgu_recon.slam.calibration`).

    ``seed`` sets the phases of the rotation oscillations.
    """
    if kind not in ("walk", "pan", "static", "slide"):
        raise ValueError(f"unknown camera path kind {kind!r}; use 'walk', 'pan', 'static' or "
                         "'slide'")
    rng = np.random.default_rng(seed)
    phase = np.array([rng.uniform(-0.4, 0.4), *rng.uniform(0.0, 2.0 * math.pi, 2)])
    frames = np.zeros(n_frames) if kind == "static" else np.arange(n_frames)
    theta = 2.0 * math.pi * frames / WALK_PERIOD
    pitch = -0.05 + 0.06 * np.sin(2.0 * theta + phase[1])
    roll = 0.04 * np.sin(3.0 * theta + phase[2])
    if kind == "pan":
        centres = np.zeros((n_frames, 3))
        yaw = 0.35 * np.sin(theta + phase[0])
    else:
        centres = np.stack(
            [1.1 * np.sin(theta), 0.05 * np.sin(2.0 * theta), 1.3 * (1.0 - np.cos(theta))], 1)
        yaw = 0.2 * np.sin(theta + phase[0])
    if kind == "slide":
        yaw, pitch, roll = np.zeros(n_frames), np.full(n_frames, -0.05), np.zeros(n_frames)
    T = np.tile(np.eye(4), (n_frames, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("YXZ", np.stack([yaw, pitch, roll], 1)).as_matrix()
    T[:, :3, 3] = centres
    return T
